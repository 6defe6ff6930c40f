"""Study: safety against speed, a Pareto front over loss weights."""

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
from jaxmobman.studies.common import HARD, evaluate_tier, write_record
from jaxmobman.studies.transfer import tune_one
from jaxmobman.tune.loss import LossConfig
from jaxmobman.tune.problem import Problem
from jaxmobman.tune.runner import consecutive_sets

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
    from jaxmobman.viz.plots import pareto_figure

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
            _, tuned = tune_one(folder, problem, robot, parameters, train, val, progress, log, **run)
            point = _point(*evaluate_tier(problem, robot, tuned, test, "kinematic"))
            rows.append(dict(point, label=folder.name, w_speed=w))
        points[name] = rows
    result = {"n_test": n_test, "speed_weights": list(speed_weights), "iterations": iterations, "points": points}
    write_record(out / "pareto.json", result)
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
