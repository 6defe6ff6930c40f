"""Study: tuning methods over seeds and budgets, with intervals."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxmobman.eval.metrics import wilson_interval
from jaxmobman.model.robot import Robot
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
