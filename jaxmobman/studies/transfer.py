"""Study: tuned gains on every controller and their transfer to the physical robot."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxmobman.controllers import CONTROLLERS, make_controller
from jaxmobman.eval.metrics import wilson_interval
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.sim.scenario import GeneratorConfig
from jaxmobman.studies.common import (
    HARD,
    check_distinct,
    evaluate_tier,
    paired_difference,
    release_programs,
    t_interval,
    write_record,
)
from jaxmobman.tune.loss import LossConfig
from jaxmobman.tune.methods import cma_popsize
from jaxmobman.tune.params import DEFAULT_PARAMETERS
from jaxmobman.tune.problem import Problem, all_parameters
from jaxmobman.tune.runner import consecutive_sets


def tune_one(
    folder, problem, robot, parameters, train, val, progress, log, method="grad", base=None, **config
) -> tuple[tuple, Gains]:
    """One resumable tuning run into ``folder`` (from ``base``, default the defaults):
    ``(tuned fields, best gains)``. ``popsize=None``: CMA-ES's own default for the count of tuned
    numbers."""
    from jaxmobman.tune.runner import TuneConfig, tune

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
    from jaxmobman.viz.plots import controllers_transfer_figure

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
        names, tuned = tune_one(out / name, problem, robot, parameters, train, val, progress, log, **run)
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
            entry[f"{tier}_paired"] = paired_difference(success["defaults"], success["tuned"])
        if mujoco_iterations:
            from jaxmobman.plants import make_plant

            physical_problem = dataclasses.replace(
                problem,
                plant=make_plant("mujoco", robot),
                loss=dataclasses.replace(loss, w_saturation=mujoco_w_saturation),
            )
            fine_names, fine = tune_one(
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
            entry["mujoco_fine_paired"] = paired_difference(successes["mujoco"]["defaults"], fine_success)
            entry["mujoco_fine_vs_tuned"] = paired_difference(successes["mujoco"]["tuned"], fine_success)
            lo, hi = summary["success_ci95"]
            log(f"  mujoco    fine     success {summary['success_rate']:.4f} [{lo:.4f}, {hi:.4f}]")
        write_record(out / name / "transfer.json", entry)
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
    write_record(out / "controllers.json", result)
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
    from jaxmobman.viz.plots import controllers_transfer_figure

    check_distinct("seeds", seeds, 0)
    out = Path(out)
    results = []
    for seed in seeds:
        log(f"##### seed {seed} -> {out / f'seed{seed}'}")
        results.append(tune_controllers(out / f"seed{seed}", seed=seed, log=log, **kwargs))
    pooled = pool_controllers(results)
    write_record(out / "controllers_seeds.json", pooled)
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
