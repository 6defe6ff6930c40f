"""How the scenarios' gradients of the tuning loss spread, and what a minibatch of them sees.

    python experiments/scenario_gradients.py --out runs/scenario_gradients [--n 256] [--horizon 1000]
        [--parameters all] [--batch-size 32] [--quantiles 0.5,0.9] [--gains FILE] [--float64]

Computes, for ``--n`` training scenarios of ``--seed`` (the ``jaxmobman tune`` training set of that
seed), each scenario's loss and its gradient with respect to the tuned log-gains, and reports
(:func:`jaxmobman.studies.gradient_spread.gradient_spread`) how heavy-tailed their norms are, and how well a
minibatch of ``--batch-size`` points where the whole set does: for the gradient of the minibatch's
mean loss and for the clipped mean (``jaxmobman tune --clip-scenarios Q``) at each quantile.
``--float64`` recomputes the same scenarios in float64 and reports how far the float32 gradients
are from them (:func:`~jaxmobman.studies.gradient_spread.precision_gap`). Writes ``report.json`` and
``scenario_gradients.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxmobman.apps.argtypes import positive_int


def _quantiles(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values or not all(0 < v <= 1 for v in values):
        raise argparse.ArgumentTypeError(f"--quantiles = {text!r}: expected comma-separated numbers in (0, 1]")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/scenario_gradients")
    parser.add_argument("--n", type=positive_int("--n"), default=256, help="scenarios (default 256)")
    parser.add_argument("--horizon", type=positive_int("--horizon"), default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parameters", default="all", help="as jaxmobman tune --parameters (default all)")
    parser.add_argument("--batch-size", type=positive_int("--batch-size"), default=32)
    parser.add_argument("--quantiles", type=_quantiles, default=(0.5, 0.9), help="clip quantiles (0.5,0.9)")
    parser.add_argument("--gains", default=None, help="gains.json to differentiate at (default: the defaults)")
    parser.add_argument("--float64", action="store_true", help="also compute them in float64 and compare")
    args = parser.parse_args(argv)
    if args.batch_size > args.n:
        parser.error(f"--batch-size = {args.batch_size}: expected <= --n = {args.n}")

    from jaxmobman.runtime.devices import configure_runtime

    configure_runtime()
    import jax
    import jax.numpy as jnp
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxmobman.model.gains import Gains
    from jaxmobman.model.robot import Robot
    from jaxmobman.runtime.files import write_json
    from jaxmobman.sim.scenario import GeneratorConfig
    from jaxmobman.studies.gradient_spread import format_spread, gradient_spread, precision_gap, scenario_gradients
    from jaxmobman.tune.params import check_parameters, gains_to_theta
    from jaxmobman.tune.problem import Problem, all_parameters
    from jaxmobman.tune.runner import consecutive_sets

    robot, problem = Robot(), Problem()
    base = Gains() if args.gains is None else Gains.load(args.gains)
    names = tuple(p.strip() for p in args.parameters.split(",") if p.strip())
    try:
        names = all_parameters(problem, robot) if names == ("all",) else check_parameters(names)
    except ValueError as exc:
        parser.error(f"--parameters: {exc}")
    theta = gains_to_theta(base, names)
    (scenarios,) = consecutive_sets(args.seed, (args.n,), GeneratorConfig(horizon=args.horizon), robot)
    losses, grads = scenario_gradients(problem, robot, base, theta, scenarios)
    report = {
        "n": args.n,
        "horizon": args.horizon,
        "seed": args.seed,
        "parameters": list(names),
        "gains": base.to_dict(),
        "spread": gradient_spread(grads, args.batch_size, args.quantiles),
    }
    if args.float64:
        with jax.enable_x64(True):

            def wide(tree):
                return jax.tree.map(
                    lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
                )

            losses64, grads64 = scenario_gradients(problem, wide(robot), wide(base), wide(theta), wide(scenarios))
        report["precision"] = precision_gap(losses, grads, losses64, grads64)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "report.json", report, indent=1)

    norms = np.linalg.norm(grads, axis=1)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.hist(np.log10(np.maximum(norms, 1e-12)), bins=40, color="tab:blue")
    ax1.set_xlabel("log10 |gradient| of a scenario")
    ax1.set_ylabel("scenarios")
    ax1.set_title(f"{args.n} scenarios, {len(names)} gains ({grads.shape[1]} numbers), T = {args.horizon}", fontsize=9)
    estimators = report["spread"]["estimators"]
    for i, e in enumerate(estimators.values()):
        lo, mid, hi = e["minibatch_cosine"]
        ax2.errorbar([i], [mid], yerr=[[mid - lo], [hi - mid]], fmt="o", capsize=4)
    ax2.set_xticks(range(len(estimators)), list(estimators))
    ax2.set_ylim(min(0.0, min(e["minibatch_cosine"][0] for e in estimators.values())), 1.02)
    ax2.set_ylabel(f"cosine, minibatch of {args.batch_size} vs whole set")
    ax2.set_title("median and 10-90 % over random minibatches", fontsize=9)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "scenario_gradients.png", dpi=110)
    print(format_spread(report))
    print(f"wrote {out / 'report.json'}, {out / 'scenario_gradients.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
