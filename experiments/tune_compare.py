"""Gradient tuning against CMA-ES and random search on the same scenarios and budget.

    python experiments/tune_compare.py --out runs/tune_compare

Runs ``jaxmobman.tuning.tune`` three times (methods grad, cmaes, random) on one training set and
one validation set, evaluates the defaults and each method's best gains with the exact metrics on
a held-out set of ``--n-test`` scenarios, and writes ``results.json``, ``tuning_curves.png``
(validation loss and success rate against training rollouts) and one folder per method
(``gains.json``, ``history.json``, held-out ``summary.json``). Gradient-free methods get
``--budget-ratio`` times the gradient run's rollouts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/tune_compare")
    parser.add_argument("--iterations", type=int, default=120, help="gradient steps")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--popsize", type=int, default=8)
    parser.add_argument("--budget-ratio", type=float, default=5.0, help="gradient-free rollouts / gradient rollouts")
    parser.add_argument("--n-train", type=int, default=512)
    parser.add_argument("--n-val", type=int, default=256)
    parser.add_argument("--n-test", type=int, default=2048)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--validate-every", type=int, default=10)
    args = parser.parse_args(argv)

    from jaxmobman.cli import configure_host_devices

    configure_host_devices()
    from jaxmobman import tuning as tu
    from jaxmobman._util import atomic_write
    from jaxmobman.plots import tuning_curves_figure

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    grad_rollouts = args.iterations * args.batch_size
    generations = max(1, round(args.budget_ratio * grad_rollouts / (args.batch_size * args.popsize)))
    common = dict(
        batch_size=args.batch_size,
        n_train=args.n_train,
        n_val=args.n_val,
        horizon=args.horizon,
        seed=args.seed,
        popsize=args.popsize,
    )
    configs = {
        "grad": tu.TuneConfig(method="grad", iterations=args.iterations, validate_every=args.validate_every, **common),
        "cmaes": tu.TuneConfig(
            method="cmaes", iterations=generations, validate_every=max(1, args.validate_every // 2), **common
        ),
        "random": tu.TuneConfig(
            method="random", iterations=generations, validate_every=max(1, args.validate_every // 2), **common
        ),
    }
    histories, held = {}, {}
    for name, config in configs.items():
        print(f"== {name}: {config.iterations} iterations")
        histories[name] = tu.tune(config, out / name)
        held[name] = tu.held_out(config, out / name, n_test=args.n_test)

    defaults = held["grad"]["defaults"]
    table = {"defaults": _row(defaults, 0)}
    for name in configs:
        table[name] = _row(held[name]["tuned"], histories[name]["rollouts"])
    # Rollouts the gradient run needed to reach CMA-ES's best validation loss.
    target = min(r["val_loss"] for r in histories["cmaes"]["records"])
    reached = [r["rollouts"] for r in histories["grad"]["records"] if r["val_loss"] <= target]
    cmaes_total = histories["cmaes"]["rollouts"]
    comparison = {
        "cmaes_best_val_loss": target,
        "grad_rollouts_to_reach_it": reached[0] if reached else None,
        "cmaes_rollouts": cmaes_total,
        "fraction_of_cmaes_rollouts": (reached[0] / cmaes_total) if reached else None,
        "held_out_loss": {name: table[name]["loss"] for name in table},
        "grad_held_out_loss_at_most_cmaes": table["grad"]["loss"] <= table["cmaes"]["loss"],
        "grad_rollouts_over_cmaes_rollouts": histories["grad"]["rollouts"] / cmaes_total,
    }
    results = {"table": table, "comparison": comparison, "args": vars(args)}
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=2).encode()))
    tuning_curves_figure({n: histories[n] for n in configs}, out / "tuning_curves.png")

    print(f"\nheld-out set: {args.n_test} scenarios x {args.horizon} steps")
    print(
        f"{'gains':<10}{'rollouts':>10}{'success [95% CI]':>28}{'collision':>11}{'RMSE mm':>9}{'speed':>7}{'loss':>8}"
    )
    for name, row in table.items():
        lo, hi = row["success_ci95"]
        print(
            f"{name:<10}{row['rollouts']:>10,}{row['success_rate']:>10.4f} [{lo:.4f}, {hi:.4f}]"
            f"{row['collision_rate']:>11.4f}{1000 * row['tracking_rmse_mean']:>9.2f}"
            f"{row['speed_ratio_mean']:>7.3f}{row['loss']:>8.4f}"
        )
    if reached:
        print(
            f"gradient tuning reached CMA-ES's best validation loss ({target:.4f}) after {reached[0]:,} rollouts, "
            f"{reached[0] / cmaes_total:.3f} of CMA-ES's {cmaes_total:,}"
        )
    else:
        best_grad = min(r["val_loss"] for r in histories["grad"]["records"])
        print(f"gradient tuning did not reach CMA-ES's best validation loss {target:.4f} (its best: {best_grad:.4f})")
    print(
        f"held-out loss: grad {table['grad']['loss']:.4f} with {histories['grad']['rollouts']:,} rollouts, "
        f"CMA-ES {table['cmaes']['loss']:.4f} with {cmaes_total:,}"
    )
    print(f"wrote {out / 'results.json'} and {out / 'tuning_curves.png'}")
    return 0


def _row(summary: dict, rollouts: int) -> dict:
    keys = ("success_rate", "success_ci95", "collision_rate", "tracking_rmse_mean", "speed_ratio_mean", "loss")
    return {"rollouts": rollouts, **{k: summary[k] for k in keys}}


if __name__ == "__main__":
    sys.exit(main())
