"""Study: tuning methods over seeds and budgets, with intervals."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxmobman.eval.metrics import wilson_interval
from jaxmobman.model.robot import Robot
from jaxmobman.runtime.argtypes import int_list, positive_int
from jaxmobman.sim.scenario import GeneratorConfig
from jaxmobman.studies.common import (
    check_distinct,
    first_reached,
    held_out_curves,
    release_programs,
    slug,
    t_interval,
    write_record,
)
from jaxmobman.studies.tuning_methods import compare_methods
from jaxmobman.tune.params import DEFAULT_PARAMETERS
from jaxmobman.tune.problem import Problem, all_parameters
from jaxmobman.tune.runner import held_out_set

STUDY_RUNS = ("grad", "grad_clip", "grad_switch", "smoothed", "cmaes", "random")
#: The study's gradient runs: the plain one, (``clip_scenarios`` > 0) the clipped one and
#: (``switch_correction`` > 0) the switch-corrected one.
GRADIENT_RUNS = ("grad", "grad_clip", "grad_switch")


def run_study(
    out: str | Path,
    seeds: tuple[int, ...] = (0, 1, 2),
    iterations: tuple[int, ...] = (60, 150),
    parameter_sets: dict[str, tuple[str, ...]] | None = None,
    problem: Problem | None = None,
    budget_ratio: float = 5.0,
    batch_size: int = 32,
    n_train: int = 512,
    n_val: int = 256,
    n_test: int = 2048,
    horizon: int = 2000,
    validate_every: int = 10,
    progress: bool = True,
    log: Callable[[str], None] = print,
    clip_scenarios: float = 0.0,
    switch_correction: float = 0.0,
) -> dict:
    """Run (or resume) the study and write ``out/study.json`` and ``out/study_curves.png``.

    ``parameter_sets`` maps a label to tuned fields (default: ``{"W,K,alpha_max":
    DEFAULT_PARAMETERS, "all": every continuous gain the controller reads}``). CMA-ES and random
    search use CMA-ES's default population for the number of tuned scalars. ``clip_scenarios``
    > 0 adds the clipped gradient run ``grad_clip``, ``switch_correction`` > 0 the switch-corrected
    one ``grad_switch`` (:func:`~jaxmobman.studies.tuning_methods.compare_methods`). Returns the study.
    """
    from jaxmobman.viz.plots import study_curves_figure

    check_study(seeds, iterations, parameter_sets)
    out = Path(out)
    problem = Problem() if problem is None else problem
    robot = Robot()
    if parameter_sets is None:
        parameter_sets = {"W,K,alpha_max": DEFAULT_PARAMETERS, "all": all_parameters(problem, robot)}
    runs = []
    for label, parameters in parameter_sets.items():
        for its in iterations:
            for seed in seeds:
                folder = out / slug(label) / f"it{its}" / f"seed{seed}"
                log(f"=== {label}, {its} gradient iterations, seed {seed} -> {folder}")
                release_programs()
                result = compare_methods(
                    folder,
                    iterations=its,
                    batch_size=batch_size,
                    popsize=None,
                    budget_ratio=budget_ratio,
                    n_train=n_train,
                    n_val=n_val,
                    n_test=n_test,
                    horizon=horizon,
                    seed=seed,
                    validate_every=validate_every,
                    progress=progress,
                    log=log,
                    parameters=parameters,
                    problem=problem,
                    clip_scenarios=clip_scenarios,
                    switch_correction=switch_correction,
                )
                test = held_out_set(seed, n_train, n_val, n_test, GeneratorConfig(horizon=horizon), robot)
                curves = held_out_curves(folder, result["histories"], problem, robot, test)
                runs.append({"set": label, "iterations": its, "seed": seed, "result": result, "curves": curves})
    study = summarize_study(runs, parameter_sets, n_test)
    study.update(
        seeds=list(seeds),
        iterations=list(iterations),
        budget_ratio=budget_ratio,
        batch_size=batch_size,
        n_train=n_train,
        n_val=n_val,
        horizon=horizon,
        clip_scenarios=clip_scenarios,
        switch_correction=switch_correction,
    )
    write_record(out / "study.json", study)
    study_curves_figure(runs, out / "study_curves.png")
    return study


def check_study(seeds, iterations, parameter_sets: dict | None = None) -> None:
    """Refuse a study whose intervals would be wrong or empty: ``seeds`` distinct integers >= 0
    (a seed given twice would count its runs twice), ``iterations`` distinct integers >= 1, and
    ``parameter_sets`` (None for the default two) at least one set, each of at least one field,
    whose labels name distinct folders. Raises ValueError naming the field, the value and what
    was expected."""

    check_distinct("seeds", seeds, 0)
    check_distinct("iterations", iterations, 1)
    if parameter_sets is None:
        return
    if not parameter_sets:
        raise ValueError("parameter_sets = {}: expected at least one parameter set")
    folders: dict[str, str] = {}
    for label, fields in parameter_sets.items():
        if not fields:
            raise ValueError(f"parameter_sets[{label!r}] = {tuple(fields)!r}: expected at least one field of Gains")
        other = folders.setdefault(slug(label), label)
        if other != label:
            raise ValueError(
                f"parameter_sets: labels {other!r} and {label!r} share the folder {slug(label)!r}: "
                "expected labels of distinct folders"
            )


def summarize_study(runs: list[dict], parameter_sets: dict, n_test: int) -> dict:
    """The aggregate of the module docstring, from :func:`run_study`'s runs."""
    groups: dict = {}
    for run in runs:
        groups.setdefault((run["set"], run["iterations"]), []).append(run)
    rows = []
    for (label, its), members in groups.items():
        row = {"set": label, "parameters": list(parameter_sets[label]), "iterations": its, "methods": {}}
        for method in (m for m in ("defaults", *STUDY_RUNS) if all(m in r["result"]["table"] for r in members)):
            cells = [m["result"]["table"][method] for m in members]
            mean, lo, hi = t_interval([c["loss"] for c in cells])
            wins = sum(round(c["success_rate"] * n_test) for c in cells)
            total = n_test * len(cells)
            row["methods"][method] = {
                "rollouts": [c["rollouts"] for c in cells],
                "test_loss": [c["loss"] for c in cells],
                "test_loss_mean": mean,
                "test_loss_ci95": [lo, hi],
                "success_rate": wins / total,
                "success_ci95": list(wilson_interval(wins, total)),
            }
        for run in (r for r in GRADIENT_RUNS if all(r in m["result"]["table"] for m in members)):
            per_seed = [_against_cmaes(m, run) for m in members]
            # Paired by seed (same training, validation and held-out sets): the seeds' sets differ,
            # so this interval is the one that compares the methods.
            mean, lo, hi = t_interval([s["grad_test_loss"] - s["cmaes_test_loss"] for s in per_seed])
            row[f"{run}_vs_cmaes"] = per_seed
            row[f"{run}_minus_cmaes_test_loss"] = {"mean": mean, "ci95": [lo, hi]}
        rows.append(row)
    return {"rows": rows, "n_test": n_test}


def _against_cmaes(member: dict, run: str) -> dict:
    """One seed's gradient run ``run`` against its CMA-ES run: both final held-out losses, and
    the rollouts the gradient's held-out learning curve took to reach CMA-ES's."""
    table = member["result"]["table"]
    target, cmaes_rollouts = table["cmaes"]["loss"], table["cmaes"]["rollouts"]
    reached = first_reached(member["curves"][run], target)
    return {
        "seed": member["seed"],
        "cmaes_test_loss": target,
        "grad_test_loss": table[run]["loss"],
        "grad_rollouts_to_reach_cmaes": reached,
        "fraction_of_cmaes_rollouts": None if reached is None else reached / cmaes_rollouts,
    }


def format_study(study: dict) -> str:
    """The aggregate as a text table."""
    lines = [f"held-out sets of {study['n_test']} scenarios; loss: mean over seeds [95 % t interval]"]
    lines.append(f"{'set':<16}{'iters':>6}{'method':>12}{'rollouts':>10}{'held-out loss':>30}{'success [95 %]':>28}")
    for row in study["rows"]:
        for method, cell in row["methods"].items():
            lo, hi = cell["test_loss_ci95"]
            slo, shi = cell["success_ci95"]
            rollouts = int(np.mean(cell["rollouts"]))
            lines.append(
                f"{row['set']:<16}{row['iterations']:>6}{method:>12}{rollouts:>10,}"
                f"{cell['test_loss_mean']:>12.4f} [{lo:.4f}, {hi:.4f}]"
                f"{cell['success_rate']:>10.4f} [{slo:.4f}, {shi:.4f}]"
            )
        for run in (r for r in GRADIENT_RUNS if f"{r}_vs_cmaes" in row):
            parts = []
            for s in row[f"{run}_vs_cmaes"]:
                f = s["fraction_of_cmaes_rollouts"]
                if f is None:
                    parts.append(f"seed {s['seed']}: not reached")
                elif s["grad_rollouts_to_reach_cmaes"] == 0:
                    parts.append(f"seed {s['seed']}: 0 (CMA-ES no better than the defaults)")
                else:
                    parts.append(f"seed {s['seed']}: {f:.3f}")
            d = row[f"{run}_minus_cmaes_test_loss"]
            lines.append(
                f"{'':<16}{run} - CMA-ES held-out loss, paired by seed: {d['mean']:+.4f} "
                f"[{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}]; fraction of CMA-ES's rollouts {run} needed "
                "to reach its final held-out loss: " + "; ".join(parts)
            )
    return "\n".join(lines)


#: What ``jaxmobman study tune_compare`` does (its ``--help``).
COMMAND = """Gradient tuning against CMA-ES and random search: seeds, budgets and parameter sets, with intervals.

    jaxmobman study tune_compare --out runs/tune_compare
    jaxmobman study tune_compare --seeds 0 --iterations 120 --sets W,K,alpha_max   # one run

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


def main(argv: list[str] | None = None, prog: str = "jaxmobman study tune_compare") -> int:
    """The command line of this study (``jaxmobman study tune_compare``, ``python -m jaxmobman.studies.tuning_seeds``,
    ``python experiments/tune_compare.py``): :data:`COMMAND` says what it does."""
    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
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

    try:
        check_study(args.seeds, args.iterations)
    except ValueError as exc:
        parser.error(f"--{exc}")

    from jaxmobman.runtime.devices import configure_runtime

    configure_runtime()
    from jaxmobman.controllers import make_controller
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
    sys.exit(main(prog="python -m jaxmobman.studies.tuning_seeds"))
