"""Gradient tuning against black-box search over seeds, budgets and parameter sets, with intervals.

:func:`run_study` repeats :func:`jaxmobman.tuning.compare_methods` (gradient, CMA-ES, random
search; the gradient-free methods given ``budget_ratio`` times the gradient's rollouts) for every
seed, every gradient budget and every parameter set, each in its own folder (every run resumes).
(and the randomised-smoothing gradient, ``method="smoothed"``, with the gradient-free budget).
For each run it also draws the **held-out learning curve** of each method: the held-out loss of
the gains the method would hand over at that point (the best so far on the validation set)
against the training rollouts spent. The held-out set is the one :func:`~jaxmobman.tuning.held_out`
uses (the seed's scenarios after the training and validation sets); it never takes part in the
choice of gains.

The aggregate, per parameter set, budget and method (``study.json``):

- held-out loss: mean over seeds with its 95 % Student-t interval;
- held-out success: pooled over the seeds' held-out sets, with its 95 % Wilson interval;
- per seed, the rollouts the gradient run needed to reach CMA-ES's final held-out loss on its
  held-out learning curve, and that as a fraction of CMA-ES's rollouts (None: never reached);
- the held-out loss of the gradient's gains minus CMA-ES's, paired by seed, with its t interval
  (the seeds' scenario sets differ, so this, not the two intervals side by side, compares them).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from jaxmobman.control import Gains
from jaxmobman.metrics import wilson_interval
from jaxmobman.robot import Robot
from jaxmobman.scenario import GeneratorConfig, random_scenarios
from jaxmobman.tuning import (
    DEFAULT_PARAMETERS,
    Problem,
    _write_json,
    all_parameters,
    compare_methods,
    evaluate,
)

METHODS = ("grad", "smoothed", "cmaes", "random")


def t_interval(values) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: the mean of ``values`` and its 95 % Student-t interval (the mean alone
    for one value)."""
    from scipy import stats

    x = np.asarray(values, float)
    mean = float(np.mean(x))
    if x.size < 2:
        return mean, mean, mean
    half = float(stats.t.ppf(0.975, x.size - 1) * np.std(x, ddof=1) / math.sqrt(x.size))
    return mean, mean - half, mean + half


def held_out_curve(history: dict, problem: Problem, robot: Robot, test) -> list[dict]:
    """The held-out loss and success of the best-so-far (by validation loss) gains at every
    validation record of a tuning ``history``: ``[{rollouts, val_loss, test_loss, test_success_rate}]``.
    Each distinct set of gains is evaluated once."""
    curve, best, best_loss, cache = [], None, math.inf, {}
    for record in history["records"]:
        if math.isfinite(record["val_loss"]) and record["val_loss"] < best_loss:
            best, best_loss = record, record["val_loss"]
        if best is None:
            continue
        key = best["iteration"]
        if key not in cache:
            summary = evaluate(problem, robot, Gains.from_dict(best["gains"]), test)
            cache[key] = (summary["loss"], summary["success_rate"])
        curve.append(
            {
                "rollouts": record["rollouts"],
                "val_loss": best_loss,
                "test_loss": cache[key][0],
                "test_success_rate": cache[key][1],
            }
        )
    return curve


def _reached(curve: list[dict], target: float) -> int | None:
    for point in curve:
        if point["test_loss"] <= target:
            return point["rollouts"]
    return None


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
) -> dict:
    """Run (or resume) the study and write ``out/study.json`` and ``out/study_curves.png``.

    ``parameter_sets`` maps a label to tuned fields (default: ``{"W,K,alpha_max":
    DEFAULT_PARAMETERS, "all": every continuous gain the controller reads}``). CMA-ES and random
    search use CMA-ES's default population for the number of tuned scalars. Returns the study.
    """
    from jaxmobman.plots import study_curves_figure

    out = Path(out)
    problem = Problem() if problem is None else problem
    robot = Robot()
    if parameter_sets is None:
        parameter_sets = {"W,K,alpha_max": DEFAULT_PARAMETERS, "all": all_parameters(problem, robot)}
    runs = []
    for label, parameters in parameter_sets.items():
        for its in iterations:
            for seed in seeds:
                folder = out / _slug(label) / f"it{its}" / f"seed{seed}"
                log(f"=== {label}, {its} gradient iterations, seed {seed} -> {folder}")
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
                )
                test = random_scenarios(
                    jax.random.key(seed), n_test, GeneratorConfig(horizon=horizon), robot, start=n_train + n_val
                )
                curves = {m: held_out_curve(h, problem, robot, test) for m, h in result["histories"].items()}
                _write_json(folder / "held_out_curves.json", curves)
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
    )
    _write_json(out / "study.json", study)
    study_curves_figure(runs, out / "study_curves.png")
    return study


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def summarize_study(runs: list[dict], parameter_sets: dict, n_test: int) -> dict:
    """The aggregate of the module docstring, from :func:`run_study`'s runs."""
    groups: dict = {}
    for run in runs:
        groups.setdefault((run["set"], run["iterations"]), []).append(run)
    rows = []
    for (label, its), members in groups.items():
        row = {"set": label, "parameters": list(parameter_sets[label]), "iterations": its, "methods": {}}
        for method in (m for m in ("defaults", *METHODS) if all(m in r["result"]["table"] for r in members)):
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
        per_seed = []
        for m in members:
            target = m["result"]["table"]["cmaes"]["loss"]
            cmaes_rollouts = m["result"]["table"]["cmaes"]["rollouts"]
            reached = _reached(m["curves"]["grad"], target)
            per_seed.append(
                {
                    "seed": m["seed"],
                    "cmaes_test_loss": target,
                    "grad_test_loss": m["result"]["table"]["grad"]["loss"],
                    "grad_rollouts_to_reach_cmaes": reached,
                    "fraction_of_cmaes_rollouts": None if reached is None else reached / cmaes_rollouts,
                }
            )
        row["grad_vs_cmaes"] = per_seed
        # Paired by seed (same training, validation and held-out sets): the seeds' sets differ,
        # so this interval is the one that compares the methods.
        mean, lo, hi = t_interval([s["grad_test_loss"] - s["cmaes_test_loss"] for s in per_seed])
        row["grad_minus_cmaes_test_loss"] = {"mean": mean, "ci95": [lo, hi]}
        rows.append(row)
    return {"rows": rows, "n_test": n_test}


def format_study(study: dict) -> str:
    """The aggregate as a text table."""
    lines = [f"held-out sets of {study['n_test']} scenarios; loss: mean over seeds [95 % t interval]"]
    lines.append(f"{'set':<16}{'iters':>6}{'method':>9}{'rollouts':>10}{'held-out loss':>30}{'success [95 %]':>28}")
    for row in study["rows"]:
        for method, cell in row["methods"].items():
            lo, hi = cell["test_loss_ci95"]
            slo, shi = cell["success_ci95"]
            rollouts = int(np.mean(cell["rollouts"]))
            lines.append(
                f"{row['set']:<16}{row['iterations']:>6}{method:>9}{rollouts:>10,}"
                f"{cell['test_loss_mean']:>12.4f} [{lo:.4f}, {hi:.4f}]"
                f"{cell['success_rate']:>10.4f} [{slo:.4f}, {shi:.4f}]"
            )
        parts = []
        for s in row["grad_vs_cmaes"]:
            f = s["fraction_of_cmaes_rollouts"]
            parts.append(f"seed {s['seed']}: " + ("not reached" if f is None else f"{f:.3f}"))
        d = row["grad_minus_cmaes_test_loss"]
        lines.append(
            f"{'':<16}grad - CMA-ES held-out loss, paired by seed: {d['mean']:+.4f} "
            f"[{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}]; fraction of CMA-ES's rollouts the gradient needed "
            "to reach its final held-out loss: " + "; ".join(parts)
        )
    return "\n".join(lines)
