"""Gradient tuning against CMA-ES and random search: seeds, budgets and parameter sets, with intervals.

    python experiments/tune_compare.py --out runs/tune_compare
    python experiments/tune_compare.py --seeds 0 --iterations 120 --sets W,K,alpha_max   # one run

A thin wrapper of :func:`jaxmobman.studies.tuning_seeds.run_study`: for every seed, every gradient budget
(``--iterations``) and every parameter set (``--sets``: ``W,K,alpha_max`` and ``all``, every
continuous gain the controller reads), runs the methods (the gradient, with ``--clip-scenarios``
its clipped form and with ``--switch-correction`` its switch-corrected form; the smoothed gradient,
CMA-ES and random search) on the seed's training and validation sets, the gradient-free ones with
``--budget-ratio`` times the gradient's rollouts; evaluates each method's gains on the seed's
held-out set along the way (learning curves) and at the end; writes ``study.json`` (held-out loss
with 95 % t intervals over seeds, pooled success with Wilson intervals, the rollouts the gradient
needed to reach CMA-ES's final held-out loss), ``study_curves.png`` and one folder per run. An
interrupted study resumes where it stopped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from jaxmobman.apps.argtypes import int_list, positive_int


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/tune_compare")
    parser.add_argument("--seeds", type=int_list("--seeds"), default=(0, 1, 2), help="default 0,1,2")
    parser.add_argument("--iterations", type=int_list("--iterations"), default=(60, 150), help="gradient budgets")
    parser.add_argument(
        "--sets", default="W,K,alpha_max;all", help="parameter sets separated by ';' (default 'W,K,alpha_max;all')"
    )
    parser.add_argument("--controller", default="paper", help="the controller tuned (default paper)")
    parser.add_argument("--batch-size", type=positive_int("--batch-size"), default=32)
    parser.add_argument("--budget-ratio", type=float, default=5.0, help="gradient-free rollouts / gradient rollouts")
    parser.add_argument("--n-train", type=positive_int("--n-train"), default=512)
    parser.add_argument("--n-val", type=positive_int("--n-val"), default=256)
    parser.add_argument("--n-test", type=positive_int("--n-test"), default=2048)
    parser.add_argument("--horizon", type=positive_int("--horizon"), default=2000)
    parser.add_argument("--validate-every", type=positive_int("--validate-every"), default=10)
    parser.add_argument(
        "--clip-scenarios",
        type=float,
        default=0.0,
        metavar="Q",
        help="also run the gradient with each scenario's gradient clipped at the Q-quantile of its minibatch's "
        "(grad_clip; default 0: not run)",
    )
    parser.add_argument(
        "--switch-correction",
        type=float,
        default=0.0,
        metavar="Q",
        help="also run the gradient with the switch correction, its missed slopes clipped at the Q-quantile "
        "(grad_switch, 3x the gradient's rollouts; default 0: not run)",
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if not args.budget_ratio > 0:
        parser.error(f"--budget-ratio = {args.budget_ratio}: expected > 0")
    for flag in ("clip_scenarios", "switch_correction"):
        value = getattr(args, flag)
        if not 0 <= value <= 1:
            parser.error(f"--{flag.replace('_', '-')} = {value}: expected 0 (off) or a quantile in (0, 1]")

    from jaxmobman.studies.tuning_seeds import check_study

    try:
        check_study(args.seeds, args.iterations)
    except ValueError as exc:
        parser.error(f"--{exc}")

    from jaxmobman.runtime.devices import configure_runtime

    configure_runtime()
    from jaxmobman.controllers import make_controller
    from jaxmobman.studies.tuning_seeds import format_study, run_study
    from jaxmobman.tune.params import check_parameters
    from jaxmobman.tune.problem import Problem, all_parameters

    try:
        problem = Problem(exact=make_controller(args.controller))
    except ValueError as exc:
        parser.error(f"--controller: {exc}")
    sets = {}
    for text in (t.strip() for t in args.sets.split(";") if t.strip()):
        names = all_parameters(problem) if text == "all" else tuple(p.strip() for p in text.split(","))
        try:
            sets[text] = check_parameters(names)
        except ValueError as exc:
            parser.error(f"--sets: {exc}")
    try:
        check_study(args.seeds, args.iterations, sets)
    except ValueError as exc:
        parser.error(f"--sets = {args.sets!r}: {exc}")
    study = run_study(
        args.out,
        seeds=args.seeds,
        iterations=args.iterations,
        parameter_sets=sets,
        problem=problem,
        budget_ratio=args.budget_ratio,
        batch_size=args.batch_size,
        n_train=args.n_train,
        n_val=args.n_val,
        n_test=args.n_test,
        horizon=args.horizon,
        validate_every=args.validate_every,
        progress=not args.no_progress,
        clip_scenarios=args.clip_scenarios,
        switch_correction=args.switch_correction,
    )
    print(format_study(study))
    print(f"wrote {Path(args.out) / 'study.json'} and {Path(args.out) / 'study_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
