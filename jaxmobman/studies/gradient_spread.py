"""Study: how the scenarios' gradients spread, and float32 against float64."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.runtime.argtypes import positive_int
from jaxmobman.tune.problem import Problem

# --------------------------------------------------------------------------------------------------
# How the scenarios' gradients spread (experiments/scenario_gradients.py)
# --------------------------------------------------------------------------------------------------


def scenario_gradients(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios, chunk: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """``(losses (N,), gradients (N, P))``: each scenario's loss and its gradient with respect to
    ``theta`` flattened, its fields in sorted order, as JAX orders a dict's leaves
    (:func:`~jaxmobman.tune.problem.loss_and_scenario_grads`, ``chunk`` at a time)."""
    from jaxmobman.tune.problem import loss_and_scenario_grads

    parameters = sorted(theta)
    losses, grads = [], []
    for start in range(0, scenarios.batch_size, chunk):
        part = scenarios[start : start + chunk]
        loss, grad = jax.device_get(loss_and_scenario_grads(problem, robot, base, theta, part))
        losses.append(np.asarray(loss, np.float64))
        grads.append(np.concatenate([np.asarray(grad[k], np.float64).reshape(len(loss), -1) for k in parameters], 1))
    return np.concatenate(losses), np.concatenate(grads)


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    den = np.linalg.norm(a) * np.linalg.norm(b)
    return float(a @ b / den) if den > 0 else float("nan")


def gradient_spread(
    grads: np.ndarray, batch_size: int, quantiles: tuple[float, ...] = (0.5, 0.9), draws: int = 200, seed: int = 0
) -> dict:
    """How a set's scenario gradients (N, P) spread, and what a minibatch of ``batch_size`` sees.

    - ``norm_quantiles``: of the scenarios' gradient norms (0, 10, 50, 90, 99, 100 %);
    - ``top_share``: the share of the sum of squared norms held by the 1, 3 and 10 largest;
    - per estimator (``mean``: the gradient of the minibatch's mean loss; ``clip Q``: the mean of
      its scenarios' gradients clipped at their Q-quantile, :func:`~jaxmobman.tune.problem.clipped_mean`):
      ``minibatch_cosine``, quantiles (10, 50, 90 %) over ``draws`` random minibatches of the
      cosine between the minibatch's estimate and the same estimator on the whole set; and
      ``cosine_with_mean``, between the estimator on the whole set and the gradient of the set's
      mean loss (1 for ``mean``: how far clipping turns the direction).
    """
    from jaxmobman.tune.problem import clipped_mean

    n = grads.shape[0]
    if not 1 <= batch_size <= n:
        raise ValueError(f"batch_size = {batch_size}: expected 1 .. {n}, the scenarios given")
    norms = np.linalg.norm(grads, axis=1)
    order = np.argsort(-norms)
    total = float(np.sum(norms**2))
    rng = np.random.default_rng(seed)
    picks = [np.sort(rng.choice(n, size=batch_size, replace=False)) for _ in range(draws)]
    full_mean = grads.mean(0)

    def estimate(g: np.ndarray, q: float | None) -> np.ndarray:
        return g.mean(0) if q is None else clipped_mean({"g": g}, q)[0]["g"]

    estimators = {}
    for name, q in (("mean", None), *((f"clip {q:g}", q) for q in quantiles)):
        whole = estimate(grads, q)
        cosines = [_cosine(estimate(grads[i], q), whole) for i in picks]
        estimators[name] = {
            "minibatch_cosine": np.quantile(cosines, [0.1, 0.5, 0.9]).tolist(),
            "cosine_with_mean": _cosine(whole, full_mean),
        }
    return {
        "n": n,
        "batch_size": batch_size,
        "norm_quantiles": dict(
            zip(("0", "10", "50", "90", "99", "100"), np.quantile(norms, [0, 0.1, 0.5, 0.9, 0.99, 1]).tolist())
        ),
        "top_share": {str(k): float(np.sum(norms[order[:k]] ** 2) / total) if total > 0 else 0.0 for k in (1, 3, 10)},
        "estimators": estimators,
    }


def precision_gap(losses32, grads32, losses64, grads64, flip: float = 1e-5) -> dict:
    """How the float32 scenario gradients differ from the float64 ones of the same scenarios:
    ``flipped``, the scenarios whose losses differ by more than ``flip`` (a switch of the
    arbitration moved: another trajectory); quantiles (50, 90, 99, 100 %) of the scenarios'
    relative gradient errors, on the others and on the flipped ones; and the relative error of
    the set's mean gradient."""
    norms = np.linalg.norm(grads64, axis=1)
    err = np.linalg.norm(grads32 - grads64, axis=1) / np.maximum(norms, np.finfo(np.float64).tiny)
    flipped = np.abs(np.asarray(losses32) - np.asarray(losses64)) > flip

    def q(x):
        return np.quantile(x, [0.5, 0.9, 0.99, 1]).tolist() if x.size else None

    mean64 = grads64.mean(0)
    return {
        "flipped": int(flipped.sum()),
        "relative_error_same_trajectory": q(err[~flipped]),
        "relative_error_flipped": q(err[flipped]),
        "mean_gradient_relative_error": float(np.linalg.norm(grads32.mean(0) - mean64) / np.linalg.norm(mean64)),
    }


def format_spread(report: dict) -> str:
    """:func:`gradient_spread` (and :func:`precision_gap`, where there is one) as text."""
    s = report["spread"]
    q = s["norm_quantiles"]
    lines = [
        f"{s['n']} scenarios; gradient norms: median {q['50']:.3g}, 90 % {q['90']:.3g}, 99 % {q['99']:.3g}, "
        f"max {q['100']:.3g}",
        "share of the squared norms in the largest 1 / 3 / 10: "
        + " / ".join(f"{s['top_share'][k]:.2f}" for k in ("1", "3", "10")),
        f"cosine of a minibatch of {s['batch_size']}'s estimate with the whole set's [10 %, median, 90 %], "
        "and of the whole set's with the gradient of its mean:",
    ]
    for name, e in s["estimators"].items():
        lo, mid, hi = e["minibatch_cosine"]
        lines.append(f"  {name:<10} {mid:.3f} [{lo:.3f}, {hi:.3f}]   {e['cosine_with_mean']:.3f}")
    gap = report.get("precision")
    if gap:
        same, other = gap["relative_error_same_trajectory"], gap["relative_error_flipped"]
        text = f"float32 against float64: {gap['flipped']} of {s['n']} scenarios on another trajectory"
        if same:
            text += f"; relative gradient error on the same one: median {same[0]:.2g}, 99 % {same[2]:.2g}"
        if other:
            text += f", on another: median {other[0]:.2g}, max {other[3]:.2g}"
        lines.append(text + f"; the set's mean gradient: {gap['mean_gradient_relative_error']:.2g}")
    return "\n".join(lines)


#: What ``jaxmobman study scenario_gradients`` does (its ``--help``).
COMMAND = """How the scenarios' gradients of the tuning loss spread, and what a minibatch of them sees.

    jaxmobman study scenario_gradients --out runs/scenario_gradients [--n 256] [--horizon 1000]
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


def _quantiles(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values or not all(0 < v <= 1 for v in values):
        raise argparse.ArgumentTypeError(f"--quantiles = {text!r}: expected comma-separated numbers in (0, 1]")
    return values


def main(argv: list[str] | None = None, prog: str = "jaxmobman study scenario_gradients") -> int:
    """The command line of this study (``jaxmobman study scenario_gradients``, ``python -m
    jaxmobman.studies.gradient_spread``, ``python experiments/scenario_gradients.py``): :data:`COMMAND`
    says what it does."""
    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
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
    sys.exit(main(prog="python -m jaxmobman.studies.gradient_spread"))
