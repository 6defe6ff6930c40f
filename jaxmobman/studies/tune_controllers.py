"""The transfer and Pareto studies' command line: every controller tuned, its gains carried to
C MuJoCo (:mod:`jaxmobman.studies.transfer`), or placed by safety against speed
(:mod:`jaxmobman.studies.pareto`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxmobman.runtime.argtypes import checked, int_list, non_negative_float, positive_int

#: What ``jaxmobman study tune_controllers`` does (its ``--help``).
COMMAND = """Every controller of the testbed tuned by gradients, and its gains carried over to C MuJoCo.

    jaxmobman study tune_controllers --out runs/tune_controllers

A thin wrapper of :func:`jaxmobman.studies.transfer.tune_controllers`: on one scenario distribution
(default: corridors, aggressiveness 1.0, 10 s, where the defaults fail now and then), tunes each
controller's gains (``--parameters all``: every continuous gain it reads) on a training set by
gradients through whole rollouts (the QP controllers through their unrolled interior-point
iterations), keeps the best on a validation set, and evaluates defaults and tuned gains on held-out
scenarios of the kinematic tier (``--n-test``) and of the C MuJoCo tier (the first ``--n-mujoco``
of them). Writes ``controllers.json`` (success with 95 % Wilson intervals, the scenarios only one
of the two gains succeeds in, the surrogate loss), ``controllers.png`` and one folder per
controller. An interrupted run resumes where it stopped.

With ``--mujoco-iterations G``, each controller is then tuned through the dynamics tier: G CMA-ES
generations on C MuJoCo rollouts of the same training scenarios, from its kinematic-tuned gains
(``--mujoco-parameters``, default W, K, alpha_max), and the result is evaluated on the same C MuJoCo
held-out scenarios beside the defaults and the kinematic-tuned gains.

With ``--seeds 0,1,2``, each seed (its own training, validation and held-out scenarios) runs into
``OUT/seed<s>/``, and the seeds are pooled into ``controllers_seeds.json`` and ``.png``: success over
every seed's held-out scenarios (95 % Wilson), the loss averaged over seeds, and the tuned loss
minus the defaults' paired by seed (95 % t interval).

With ``--pareto``, instead: each controller tuned once per weighting of the loss's speed term
(``--speed-weights``), and every tuned set and the defaults placed by held-out unsafe rate,
5th-percentile clearance and speed ratio (``pareto.json``, ``pareto.png``).
"""


def main(argv: list[str] | None = None, prog: str = "jaxmobman study tune_controllers") -> int:
    """The command line of this study (``jaxmobman study tune_controllers``, ``python -m
    jaxmobman.studies.tune_controllers``, ``python experiments/tune_controllers.py``): :data:`COMMAND`
    says what it does."""
    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
    parser.add_argument("--out", default="runs/tune_controllers")
    parser.add_argument("--controllers", default="paper,paper-2006,qp,paper-qp")
    parser.add_argument("--parameters", default="all", help="fields of Gains, comma-separated, or 'all'")
    parser.add_argument("--iterations", type=positive_int("--iterations"), default=60)
    parser.add_argument("--batch-size", type=positive_int("--batch-size"), default=32)
    parser.add_argument("--n-train", type=positive_int("--n-train"), default=256)
    parser.add_argument("--n-val", type=positive_int("--n-val"), default=128)
    parser.add_argument("--n-test", type=positive_int("--n-test"), default=1024)
    parser.add_argument("--n-mujoco", type=positive_int("--n-mujoco"), default=256)
    parser.add_argument("--horizon", type=positive_int("--horizon"), default=1000)
    parser.add_argument("--layout", default="corridor")
    parser.add_argument("--aggressiveness", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=None, help="default 0")
    parser.add_argument(
        "--seeds",
        type=int_list("--seeds"),
        default=None,
        help="several seeds instead of --seed: each into OUT/seed<s>/, pooled into OUT/controllers_seeds.json",
    )
    parser.add_argument("--validate-every", type=positive_int("--validate-every"), default=10)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--w-tolerance",
        type=non_negative_float("--w-tolerance"),
        default=0.0,
        help="weight of the loss's 5 cm tracking-tolerance hinge (default 0)",
    )
    parser.add_argument(
        "--mujoco-iterations",
        type=checked("--mujoco-iterations", int, lambda v: v >= 0, "an integer >= 0"),
        default=0,
        help="then CMA-ES generations on C MuJoCo rollouts from the kinematic-tuned gains (default 0: none)",
    )
    parser.add_argument(
        "--mujoco-parameters", default="W,K,alpha_max", help="fields tuned on C MuJoCo (default W,K,alpha_max)"
    )
    parser.add_argument(
        "--mujoco-sigma",
        type=checked("--mujoco-sigma", float, lambda v: 0 < v < 10, "a step in (0, 10) on the log-gains"),
        default=0.1,
        help="CMA-ES's initial step on the log-gains there (default 0.1)",
    )
    parser.add_argument(
        "--mujoco-w-saturation",
        type=non_negative_float("--mujoco-w-saturation"),
        default=20.0,
        help="weight of the torque-saturated fraction of steps in the loss there (default 20)",
    )
    parser.add_argument("--pareto", action="store_true", help="safety against speed over --speed-weights")
    parser.add_argument("--speed-weights", default="0.25,1,4", help="w_speed of the loss, one tuning each")
    args = parser.parse_args(argv)
    if args.batch_size > args.n_train:
        parser.error(f"--batch-size = {args.batch_size}: expected <= --n-train = {args.n_train}")
    seed = 0 if args.seed is None else args.seed
    if args.seeds is not None:
        from jaxmobman.studies.common import check_distinct

        if args.pareto:
            parser.error("--seeds: expected a single --seed with --pareto")
        if args.seed is not None:
            parser.error("--seeds: expected either --seed or --seeds, not both")
        try:
            check_distinct("seeds", args.seeds, 0)
        except ValueError as exc:
            parser.error(f"--{exc}")

    from jaxmobman.runtime.devices import configure_runtime

    configure_runtime()
    from jaxmobman.controllers import CONTROLLERS
    from jaxmobman.sim.scenario import GeneratorConfig
    from jaxmobman.studies.pareto import format_pareto, pareto_fronts
    from jaxmobman.studies.transfer import (
        format_controllers,
        format_controllers_seeds,
        tune_controllers,
        tune_controllers_seeds,
    )
    from jaxmobman.tune.loss import LossConfig
    from jaxmobman.tune.params import check_parameters

    names = tuple(n.strip() for n in args.controllers.split(",") if n.strip())
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown or not names:
        parser.error(f"--controllers = {args.controllers!r}: expected names among {CONTROLLERS}")

    def fields(flag: str, text: str) -> tuple[str, ...]:
        try:
            return check_parameters(tuple(p.strip() for p in text.split(",") if p.strip()))
        except ValueError as exc:
            parser.error(f"{flag}: {exc}")

    parameters = args.parameters if args.parameters == "all" else fields("--parameters", args.parameters)
    mujoco_parameters = fields("--mujoco-parameters", args.mujoco_parameters)
    try:
        generator = GeneratorConfig(horizon=args.horizon, layout=args.layout, aggressiveness=args.aggressiveness)
    except ValueError as exc:
        parser.error(str(exc))
    loss = LossConfig(w_tolerance=args.w_tolerance)  # checked by its argparse type
    common = dict(
        controllers=names,
        generator=generator,
        parameters=parameters,
        iterations=args.iterations,
        batch_size=args.batch_size,
        n_train=args.n_train,
        n_val=args.n_val,
        n_test=args.n_test,
        validate_every=args.validate_every,
        progress=not args.no_progress,
        loss=loss,
    )
    if args.pareto:
        try:
            weights = tuple(float(w) for w in args.speed_weights.split(",") if w.strip())
        except ValueError:
            parser.error(f"--speed-weights = {args.speed_weights!r}: expected comma-separated numbers")
        if not weights or any(not w >= 0 for w in weights):
            parser.error(f"--speed-weights = {args.speed_weights!r}: expected numbers >= 0")
        result = pareto_fronts(args.out, speed_weights=weights, seed=seed, **common)
        print(format_pareto(result))
        print(f"wrote {Path(args.out) / 'pareto.json'} and {Path(args.out) / 'pareto.png'}")
        return 0
    common.update(
        n_mujoco=args.n_mujoco,
        mujoco_iterations=args.mujoco_iterations,
        mujoco_parameters=mujoco_parameters,
        mujoco_sigma0=args.mujoco_sigma,
        mujoco_w_saturation=args.mujoco_w_saturation,
    )
    if args.seeds is not None:
        pooled = tune_controllers_seeds(args.out, seeds=args.seeds, **common)
        print(format_controllers_seeds(pooled))
        print(f"wrote {Path(args.out) / 'controllers_seeds.json'} and {Path(args.out) / 'controllers_seeds.png'}")
        return 0
    result = tune_controllers(args.out, seed=seed, **common)
    print(format_controllers(result))
    print(f"wrote {Path(args.out) / 'controllers.json'} and {Path(args.out) / 'controllers.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m jaxmobman.studies.tune_controllers"))
