"""Gradient tuning against black-box search over seeds, budgets and parameter sets, with intervals.

:func:`run_study` repeats :func:`jaxmobman.tuning.compare_methods` (the gradient; CMA-ES, random
search and the randomised-smoothing gradient ``method="smoothed"``, given ``budget_ratio`` times
the gradient's rollouts) for every seed, every gradient budget and every parameter set, each in its
own folder (every run resumes).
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

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxmobman._util import write_json
from jaxmobman.control import Gains
from jaxmobman.controllers import CONTROLLERS, make_controller
from jaxmobman.metrics import wilson_interval
from jaxmobman.robot import Robot
from jaxmobman.safe_files import read_json
from jaxmobman.scenario import GeneratorConfig
from jaxmobman.tuning import (
    DEFAULT_PARAMETERS,
    LossConfig,
    Problem,
    all_parameters,
    cma_popsize,
    compare_methods,
    consecutive_sets,
    evaluate,
    evaluate_with_metrics,
    held_out_set,
)

METHODS = ("grad", "grad_clip", "grad_switch", "smoothed", "cmaes", "random")
#: The study's gradient runs: the plain one, (``clip_scenarios`` > 0) the clipped one and
#: (``switch_correction`` > 0) the switch-corrected one.
GRADIENT_RUNS = ("grad", "grad_clip", "grad_switch")


def _write(path: Path, data) -> None:
    write_json(path, data, indent=1)  # the tuning runs' own files' layout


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


def _curves(folder: Path, histories: dict, problem: Problem, robot: Robot, test) -> dict:
    """Every method's :func:`held_out_curve`, read back from ``folder/held_out_curves.json`` for
    the methods whose history has not changed since it was written."""
    path = folder / "held_out_curves.json"
    saved = read_json(path, 256 << 20, "a study's held-out curves", allow_constants=True) if path.exists() else {}
    saved = saved if isinstance(saved, dict) else {}
    curves = {}
    for method, history in histories.items():
        # What identifies the run's gains: a rerun on the same budget has the same rollouts.
        stamp = [[r["rollouts"], r["val_loss"]] for r in history["records"]]
        old = saved.get(method)
        if isinstance(old, dict) and old.get("stamp") == stamp:
            curves[method] = old["curve"]
        else:
            curves[method] = held_out_curve(history, problem, robot, test)
        saved[method] = {"stamp": stamp, "curve": curves[method]}
    _write(path, {m: saved[m] for m in histories})
    return curves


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
    clip_scenarios: float = 0.0,
    switch_correction: float = 0.0,
) -> dict:
    """Run (or resume) the study and write ``out/study.json`` and ``out/study_curves.png``.

    ``parameter_sets`` maps a label to tuned fields (default: ``{"W,K,alpha_max":
    DEFAULT_PARAMETERS, "all": every continuous gain the controller reads}``). CMA-ES and random
    search use CMA-ES's default population for the number of tuned scalars. ``clip_scenarios``
    > 0 adds the clipped gradient run ``grad_clip``, ``switch_correction`` > 0 the switch-corrected
    one ``grad_switch`` (:func:`~jaxmobman.tuning.compare_methods`). Returns the study.
    """
    from jaxmobman.plots import study_curves_figure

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
                folder = out / _slug(label) / f"it{its}" / f"seed{seed}"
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
                curves = _curves(folder, result["histories"], problem, robot, test)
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
    _write(out / "study.json", study)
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
        other = folders.setdefault(_slug(label), label)
        if other != label:
            raise ValueError(
                f"parameter_sets: labels {other!r} and {label!r} share the folder {_slug(label)!r}: "
                "expected labels of distinct folders"
            )


def check_distinct(name: str, values, low: int) -> None:
    """Refuse ``values`` unless they are distinct integers >= ``low``, at least one (ValueError
    naming ``name``, the values and what was expected)."""
    values = tuple(values)
    ok = bool(values) and all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in values)
    if not ok or len(set(values)) != len(values):
        raise ValueError(f"{name} = {values!r}: expected distinct integers >= {low}, at least one")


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
    reached = _reached(member["curves"][run], target)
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


# --------------------------------------------------------------------------------------------------
# Every controller tuned, and its gains carried over to the C MuJoCo tier
# --------------------------------------------------------------------------------------------------


def evaluate_tier(problem: Problem, robot: Robot, gains: Gains, scenarios, tier: str) -> tuple[dict, Any]:
    """``(summary, metrics)``: the exact metrics summary and surrogate loss of ``gains`` on
    ``scenarios`` with ``problem``'s controller on a tier (``"mujoco"`` on one JAX device, as the
    sweep runs it), and each scenario's metrics (NumPy)."""
    from jaxmobman.plants import make_plant

    if tier != problem.tier:
        problem = dataclasses.replace(problem, plant=make_plant(tier, robot))
    return evaluate_with_metrics(problem, robot, gains, scenarios)


def _paired(a: np.ndarray, b: np.ndarray) -> dict:
    """How many scenarios each of two runs alone succeeds in (``a`` the defaults, ``b`` tuned)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return {"only_defaults": int(np.sum(a & ~b)), "only_tuned": int(np.sum(~a & b)), "both": int(np.sum(a & b))}


#: The scenario distribution the controllers are tuned on: corridors, full aggressiveness, 10 s
#: (the defaults fail now and then there; on the default distribution almost never).
HARD = GeneratorConfig(horizon=1000, layout="corridor", aggressiveness=1.0)


def release_programs() -> None:
    """Drop every compiled program held in memory (JAX's caches and the validation programs).

    A study compiles new programs for every controller and loss; kept, their machine code
    exhausted this machine's memory maps (LLVM's "Unable to allocate section memory") after a
    dozen tuning runs in one process. The persistent compilation cache makes the recompilations
    that follow cheap.
    """
    from jaxmobman.tuning import _validation_fn

    _validation_fn.cache_clear()
    jax.clear_caches()


def _tune_one(
    folder, problem, robot, parameters, train, val, progress, log, method="grad", base=None, **config
) -> tuple[tuple, Gains]:
    """One resumable tuning run into ``folder`` (from ``base``, default the defaults):
    ``(tuned fields, best gains)``. ``popsize=None``: CMA-ES's own default for the count of tuned
    numbers."""
    from jaxmobman.tuning import TuneConfig, tune

    release_programs()

    names = all_parameters(problem, robot) if parameters == "all" else tuple(parameters)
    if config.get("popsize", 8) is None:
        config["popsize"] = cma_popsize(names)
    config = TuneConfig(
        method=method, n_train=train.batch_size, n_val=val.batch_size, horizon=train.horizon, parameters=names, **config
    )
    log(f"=== {len(names)} gains, {config.iterations} {method} iterations on the {problem.tier} tier -> {folder}")
    tune(config, folder, problem=problem, base=base, train=train, val=val, progress=progress, log=log, resume=True)
    return names, Gains.load(Path(folder) / "gains.json")


def tune_controllers(
    out: str | Path,
    controllers: tuple[str, ...] = CONTROLLERS,
    generator: GeneratorConfig | None = None,
    parameters: str | tuple[str, ...] = "all",
    iterations: int = 60,
    batch_size: int = 32,
    n_train: int = 256,
    n_val: int = 128,
    n_test: int = 1024,
    n_mujoco: int = 256,
    seed: int = 0,
    validate_every: int = 10,
    progress: bool = True,
    log: Callable[[str], None] = print,
    loss: LossConfig | None = None,
    mujoco_iterations: int = 0,
    mujoco_parameters: str | tuple[str, ...] = DEFAULT_PARAMETERS,
    mujoco_sigma0: float = 0.1,
    mujoco_w_saturation: float = 20.0,
) -> dict:
    """Tune every controller of the testbed by gradients on one scenario distribution and compare
    defaults and tuned gains on held-out scenarios of the kinematic tier (``n_test``) and of the
    C MuJoCo tier (the first ``n_mujoco`` of them).

    ``parameters``: tuned fields, or ``"all"`` (each controller's own :func:`all_parameters`).
    Each controller's run goes to ``out/<name>/`` (resumable: gains.json, history.json,
    checkpoint.npz, then transfer.json); writes ``out/controllers.json`` and
    ``out/controllers.png``. Returns the table.

    ``mujoco_iterations`` > 0 also tunes through the dynamics tier: CMA-ES on C MuJoCo rollouts
    (its default population for the ``mujoco_parameters``, initial step ``mujoco_sigma0`` on the
    log-gains; the loss with ``w_saturation = mujoco_w_saturation``), from the kinematic-tuned
    gains, on the
    same training and validation scenarios, into ``out/<name>/mujoco/``; its gains are evaluated
    on the same C MuJoCo held-out scenarios (``mujoco_fine_tuned``, paired against the defaults
    and against the kinematic-tuned gains).
    """
    from jaxmobman.plots import controllers_transfer_figure

    out = Path(out)
    robot = Robot()
    generator = HARD if generator is None else generator
    loss = LossConfig() if loss is None else loss
    train, val, test = consecutive_sets(seed, (n_train, n_val, n_test), generator, robot)
    physical = test[: min(n_mujoco, n_test)]
    run = dict(iterations=iterations, batch_size=batch_size, seed=seed, validate_every=validate_every)
    table = {}
    for name in controllers:
        problem = Problem(exact=make_controller(name), loss=loss)
        names, tuned = _tune_one(out / name, problem, robot, parameters, train, val, progress, log, **run)
        entry = {"parameters": list(names)}
        keys = ("n", "success_rate", "success_ci95", "collision_rate", "tracking_failure_rate", "loss")
        successes = {}
        for tier, scenarios in (("kinematic", test), ("mujoco", physical)):
            success = successes[tier] = {}
            for label, gains in (("defaults", Gains()), ("tuned", tuned)):
                summary, metrics = evaluate_tier(problem, robot, gains, scenarios, tier)
                success[label] = np.asarray(metrics.success, bool)
                entry[f"{tier}_{label}"] = {k: summary[k] for k in keys if k in summary}
                lo, hi = summary["success_ci95"]
                log(f"  {tier:<9} {label:<8} success {summary['success_rate']:.4f} [{lo:.4f}, {hi:.4f}]")
            entry[f"{tier}_paired"] = _paired(success["defaults"], success["tuned"])
        if mujoco_iterations:
            from jaxmobman.plants import make_plant

            physical_problem = dataclasses.replace(
                problem,
                plant=make_plant("mujoco", robot),
                loss=dataclasses.replace(loss, w_saturation=mujoco_w_saturation),
            )
            fine_names, fine = _tune_one(
                out / name / "mujoco", physical_problem, robot, mujoco_parameters, train, val, progress, log,
                method="cmaes", base=tuned, popsize=None, iterations=mujoco_iterations, batch_size=batch_size,
                seed=seed, validate_every=max(1, validate_every // 2), sigma0=mujoco_sigma0,
            )  # fmt: skip
            summary, metrics = evaluate_tier(problem, robot, fine, physical, "mujoco")
            fine_success = np.asarray(metrics.success, bool)
            entry["mujoco_fine_tuned"] = {k: summary[k] for k in keys if k in summary}
            entry["mujoco_fine_tuned"]["parameters"] = list(fine_names)
            entry["mujoco_fine_tuned"]["iterations"] = mujoco_iterations
            entry["mujoco_fine_tuned"]["sigma0"] = mujoco_sigma0
            entry["mujoco_fine_tuned"]["w_saturation"] = mujoco_w_saturation
            entry["mujoco_fine_paired"] = _paired(successes["mujoco"]["defaults"], fine_success)
            entry["mujoco_fine_vs_tuned"] = _paired(successes["mujoco"]["tuned"], fine_success)
            lo, hi = summary["success_ci95"]
            log(f"  mujoco    fine     success {summary['success_rate']:.4f} [{lo:.4f}, {hi:.4f}]")
        _write(out / name / "transfer.json", entry)
        table[name] = entry
    result = {
        "generator": {k: getattr(generator, k) for k in ("horizon", "layout", "aggressiveness", "n_obstacles")},
        "seed": seed,
        "iterations": iterations,
        "n_test": n_test,
        "n_mujoco": len(physical.q0),
        "loss": dataclasses.asdict(loss),
        "mujoco_iterations": mujoco_iterations,
        "controllers": table,
    }
    _write(out / "controllers.json", result)
    controllers_transfer_figure(result, out / "controllers.png")
    return result


def format_controllers(result: dict) -> str:
    """The table of :func:`tune_controllers` (or :func:`pool_controllers`) as text."""
    k = len(result.get("seeds", [None]))  # pooled over k seeds: each seed's first n_mujoco / k
    each = "" if k == 1 else f" over {k} seeds"
    first = f"the first {result['n_mujoco'] // k}" + ("" if k == 1 else " of each seed's")
    lines = [
        f"held-out: {result['n_test']} kinematic scenarios{each}, {first} on C MuJoCo; success [95 % Wilson interval]"
    ]
    lines.append(f"{'controller':<12}{'tier':<11}{'defaults':>28}{'tuned':>28}{'loss defaults -> tuned':>26}")
    for name, e in result["controllers"].items():
        for tier in ("kinematic", "mujoco"):
            d, t, p = e[f"{tier}_defaults"], e[f"{tier}_tuned"], e[f"{tier}_paired"]
            loss = f"{d['loss']:.4f} -> {t['loss']:.4f}" if "loss" in d and "loss" in t else ""
            lines.append(
                f"{name:<12}{tier:<11}"
                f"{d['success_rate']:>10.4f} [{d['success_ci95'][0]:.4f}, {d['success_ci95'][1]:.4f}]"
                f"{t['success_rate']:>10.4f} [{t['success_ci95'][0]:.4f}, {t['success_ci95'][1]:.4f}]{loss:>26}"
                f"   only defaults {p['only_defaults']}, only tuned {p['only_tuned']}"
            )
        if "mujoco_fine_tuned" in e:
            f, p, q = e["mujoco_fine_tuned"], e["mujoco_fine_paired"], e["mujoco_fine_vs_tuned"]
            loss = f"{e['mujoco_defaults']['loss']:.4f} -> {f['loss']:.4f}" if "loss" in e["mujoco_defaults"] else ""
            lines.append(
                f"{'':<12}{'mujoco':<11}{'fine-tuned on C MuJoCo':>28}"
                f"{f['success_rate']:>10.4f} [{f['success_ci95'][0]:.4f}, {f['success_ci95'][1]:.4f}]{loss:>26}"
                f"   only defaults {p['only_defaults']}, only fine-tuned {p['only_tuned']}; "
                f"vs kinematic-tuned: only kinematic-tuned {q['only_defaults']}, only fine-tuned {q['only_tuned']}"
            )
    return "\n".join(lines)


#: The cells of a :func:`tune_controllers` entry that :func:`pool_controllers` pools over seeds,
#: with the paired counts that compare each cell's gains with the first's.
POOLED_CELLS = {
    "kinematic": ("kinematic_defaults", "kinematic_tuned", "kinematic_paired"),
    "mujoco": ("mujoco_defaults", "mujoco_tuned", "mujoco_paired"),
    "mujoco_fine": ("mujoco_defaults", "mujoco_fine_tuned", "mujoco_fine_paired"),
    "mujoco_fine_vs_tuned": ("mujoco_tuned", "mujoco_fine_tuned", "mujoco_fine_vs_tuned"),
}


def tune_controllers_seeds(out: str | Path, seeds: tuple[int, ...] = (0, 1, 2), log=print, **kwargs) -> dict:
    """:func:`tune_controllers` once per seed (its own training, validation and held-out sets),
    into ``out/seed<s>/`` (each resumable), and the seeds pooled (:func:`pool_controllers`) into
    ``out/controllers_seeds.json`` and ``out/controllers_seeds.png``. ``kwargs`` go to
    :func:`tune_controllers`. Returns the pooled table."""
    from jaxmobman.plots import controllers_transfer_figure

    check_distinct("seeds", seeds, 0)
    out = Path(out)
    results = []
    for seed in seeds:
        log(f"##### seed {seed} -> {out / f'seed{seed}'}")
        results.append(tune_controllers(out / f"seed{seed}", seed=seed, log=log, **kwargs))
    pooled = pool_controllers(results)
    _write(out / "controllers_seeds.json", pooled)
    controllers_transfer_figure(pooled, out / "controllers_seeds.png")
    return pooled


def pool_controllers(results: list[dict]) -> dict:
    """Several seeds' :func:`tune_controllers` tables pooled, in the same layout (so
    :func:`format_controllers` and the transfer figure read it), for the controllers every seed
    ran. Each success cell pools its scenarios over the seeds (the count and its 95 % Wilson
    interval); its ``loss`` is the mean over seeds, with ``loss_per_seed`` and ``loss_ci95`` (95 %
    Student t). The paired counts are summed over seeds, and ``<tier>_loss_change`` is the tuned
    loss minus the defaults', paired by seed (``per_seed``, ``mean``, ``ci95``): the seeds'
    scenario sets differ, so this interval, not the two losses' side by side, compares the gains.
    A cell missing from any seed (the fine-tuned one of a run without ``mujoco_iterations``) is
    left out."""
    if not results:
        raise ValueError("results = []: expected at least one tune_controllers table")
    names = [n for n in results[0]["controllers"] if all(n in r["controllers"] for r in results)]
    table = {}
    for name in names:
        entries = [r["controllers"][name] for r in results]
        pooled: dict = {"parameters": entries[0]["parameters"]}
        for tier, (base, other, paired) in POOLED_CELLS.items():
            if not all(base in e and other in e and paired in e for e in entries):
                continue
            for key in (base, other):
                if key not in pooled:  # the defaults' and tuned cells serve two comparisons each
                    pooled[key] = _pool_cell([e[key] for e in entries])
            pooled[paired] = {k: sum(e[paired][k] for e in entries) for k in entries[0][paired]}
            if all("loss" in e[base] and "loss" in e[other] for e in entries):
                change = [e[other]["loss"] - e[base]["loss"] for e in entries]
                mean, lo, hi = t_interval(change)
                pooled[f"{tier}_loss_change"] = {"per_seed": change, "mean": mean, "ci95": [lo, hi]}
        table[name] = pooled
    return {
        "seeds": [r["seed"] for r in results],
        "n_test": sum(r["n_test"] for r in results),
        "n_mujoco": sum(r["n_mujoco"] for r in results),
        "generator": results[0]["generator"],
        "iterations": results[0]["iterations"],
        "mujoco_iterations": results[0]["mujoco_iterations"],
        "controllers": table,
    }


def _pool_cell(cells: list[dict]) -> dict:
    """One success cell pooled over seeds: the scenarios' count and its Wilson interval; the rates
    of the other outcomes weighted by each seed's scenarios; the loss averaged over seeds."""
    n = sum(c["n"] for c in cells)
    wins = sum(round(c["success_rate"] * c["n"]) for c in cells)
    cell = {"n": n, "success_rate": wins / n, "success_ci95": list(wilson_interval(wins, n))}
    for key in ("collision_rate", "tracking_failure_rate"):
        if all(key in c for c in cells):
            cell[key] = sum(c[key] * c["n"] for c in cells) / n
    if all("loss" in c for c in cells):
        mean, lo, hi = t_interval([c["loss"] for c in cells])
        cell.update(loss=mean, loss_ci95=[lo, hi], loss_per_seed=[c["loss"] for c in cells])
    return cell


def format_controllers_seeds(pooled: dict) -> str:
    """The pooled table of :func:`pool_controllers` as text: :func:`format_controllers`, then each
    loss change paired by seed."""
    lines = [f"seeds {', '.join(map(str, pooled['seeds']))} pooled; loss: mean over seeds", format_controllers(pooled)]
    lines.append("tuned minus default loss, paired by seed: mean [95 % t interval] (per seed)")
    for name, entry in pooled["controllers"].items():
        for tier in POOLED_CELLS:
            change = entry.get(f"{tier}_loss_change")
            if change is not None:
                per_seed = ", ".join(f"{c:+.4f}" for c in change["per_seed"])
                lo, hi = change["ci95"]
                lines.append(f"{name:<12}{tier:<13}{change['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}]  ({per_seed})")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Safety against speed: Pareto fronts from several weightings of the loss
# --------------------------------------------------------------------------------------------------

#: The weightings of the front: ``LossConfig.w_speed`` (how much slowing the operator costs
#: against the safety and tracking terms).
SPEED_WEIGHTS = (0.25, 1.0, 4.0)


def pareto_fronts(
    out: str | Path,
    controllers: tuple[str, ...] = CONTROLLERS,
    speed_weights: tuple[float, ...] = SPEED_WEIGHTS,
    generator: GeneratorConfig | None = None,
    parameters: str | tuple[str, ...] = "all",
    iterations: int = 40,
    batch_size: int = 32,
    n_train: int = 256,
    n_val: int = 128,
    n_test: int = 1024,
    seed: int = 0,
    validate_every: int = 10,
    progress: bool = True,
    log: Callable[[str], None] = print,
    loss: LossConfig | None = None,
) -> dict:
    """Tune every controller once per weighting of the speed term of the loss and place each tuned
    set of gains (and the defaults) by its held-out unsafe rate (a collision or a joint-limit
    violation, with its Wilson interval), its 5th-percentile clearance and its speed ratio.

    Runs go to ``out/<controller>/w_speed=<w>/`` (resumable); writes ``out/pareto.json`` and
    ``out/pareto.png``. Returns the points.
    """
    from jaxmobman.plots import pareto_figure

    out = Path(out)
    robot = Robot()
    generator = HARD if generator is None else generator
    loss = LossConfig() if loss is None else loss
    train, val, test = consecutive_sets(seed, (n_train, n_val, n_test), generator, robot)
    run = dict(iterations=iterations, batch_size=batch_size, seed=seed, validate_every=validate_every)
    points: dict = {}
    for name in controllers:
        base_problem = Problem(exact=make_controller(name))
        rows = [dict(_point(*evaluate_tier(base_problem, robot, Gains(), test, "kinematic")), label="defaults")]
        for w in speed_weights:
            problem = dataclasses.replace(base_problem, loss=dataclasses.replace(loss, w_speed=w))
            folder = out / name / f"w_speed={w:g}"
            _, tuned = _tune_one(folder, problem, robot, parameters, train, val, progress, log, **run)
            point = _point(*evaluate_tier(problem, robot, tuned, test, "kinematic"))
            rows.append(dict(point, label=folder.name, w_speed=w))
        points[name] = rows
    result = {"n_test": n_test, "speed_weights": list(speed_weights), "iterations": iterations, "points": points}
    _write(out / "pareto.json", result)
    pareto_figure(result, out / "pareto.png")
    return result


def _point(summary: dict, metrics) -> dict:
    unsafe_each = np.asarray(metrics.collision, bool) | np.asarray(metrics.joint_limit_violation, bool)
    n, unsafe = int(unsafe_each.size), int(np.sum(unsafe_each))
    return {
        "unsafe_rate": unsafe / n,
        "unsafe_ci95": list(wilson_interval(unsafe, n)),
        "collision_rate": summary["collision_rate"],
        "joint_limit_violation_rate": summary["joint_limit_violation_rate"],
        "min_clearance_p05": summary["min_clearance_p05"],
        "speed_ratio": summary["speed_ratio_mean"],
        "success_rate": summary["success_rate"],
    }


def format_pareto(result: dict) -> str:
    """The points of :func:`pareto_fronts` as text."""
    lines = [f"{result['n_test']} held-out scenarios; unsafe: a collision or a joint-limit violation [95 %]"]
    lines.append(
        f"{'controller':<12}{'gains':<15}{'speed ratio':>12}{'unsafe rate':>28}{'clearance p05':>15}{'success':>9}"
    )
    for name, rows in result["points"].items():
        for r in rows:
            lo, hi = r["unsafe_ci95"]
            lines.append(
                f"{name:<12}{r['label']:<15}{r['speed_ratio']:>12.4f}{r['unsafe_rate']:>10.4f} [{lo:.4f}, {hi:.4f}]"
                f"{r['min_clearance_p05']:>15.3f}{r['success_rate']:>9.4f}"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# How the scenarios' gradients spread (experiments/scenario_gradients.py)
# --------------------------------------------------------------------------------------------------


def scenario_gradients(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios, chunk: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """``(losses (N,), gradients (N, P))``: each scenario's loss and its gradient with respect to
    ``theta`` flattened, its fields in sorted order, as JAX orders a dict's leaves
    (:func:`~jaxmobman.tuning.loss_and_scenario_grads`, ``chunk`` at a time)."""
    from jaxmobman.tuning import loss_and_scenario_grads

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
      its scenarios' gradients clipped at their Q-quantile, :func:`~jaxmobman.tuning.clipped_mean`):
      ``minibatch_cosine``, quantiles (10, 50, 90 %) over ``draws`` random minibatches of the
      cosine between the minibatch's estimate and the same estimator on the whole set; and
      ``cosine_with_mean``, between the estimator on the whole set and the gradient of the set's
      mean loss (1 for ``mean``: how far clipping turns the direction).
    """
    from jaxmobman.tuning import clipped_mean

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
