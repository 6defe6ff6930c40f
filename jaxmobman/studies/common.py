"""What the tuning studies share: records, intervals, held-out curves, tiers."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.runtime import programs
from jaxmobman.runtime.files import write_json
from jaxmobman.runtime.safe_files import read_json
from jaxmobman.sim.scenario import GeneratorConfig
from jaxmobman.tune.problem import Problem, evaluate, evaluate_with_metrics


def write_record(path: Path, data) -> None:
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


def held_out_curves(folder: Path, histories: dict, problem: Problem, robot: Robot, test) -> dict:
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
    write_record(path, {m: saved[m] for m in histories})
    return curves


def first_reached(curve: list[dict], target: float) -> int | None:
    for point in curve:
        if point["test_loss"] <= target:
            return point["rollouts"]
    return None


def check_distinct(name: str, values, low: int) -> None:
    """Refuse ``values`` unless they are distinct integers >= ``low``, at least one (ValueError
    naming ``name``, the values and what was expected)."""
    values = tuple(values)
    ok = bool(values) and all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in values)
    if not ok or len(set(values)) != len(values):
        raise ValueError(f"{name} = {values!r}: expected distinct integers >= {low}, at least one")


def slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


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


def paired_difference(a: np.ndarray, b: np.ndarray) -> dict:
    """How many scenarios each of two runs alone succeeds in (``a`` the defaults, ``b`` tuned)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return {"only_defaults": int(np.sum(a & ~b)), "only_tuned": int(np.sum(~a & b)), "both": int(np.sum(a & b))}


#: The scenario distribution the controllers are tuned on: corridors, full aggressiveness, 10 s
#: (the defaults fail now and then there; on the default distribution almost never).
HARD = GeneratorConfig(horizon=1000, layout="corridor", aggressiveness=1.0)


def release_programs() -> None:
    """Drop every compiled program held in memory (:func:`jaxmobman.runtime.programs.clear`).

    A study compiles new programs for every controller and loss; kept, their machine code
    exhausted this machine's memory maps (LLVM's "Unable to allocate section memory") after a
    dozen tuning runs in one process. The persistent compilation cache makes the recompilations
    that follow cheap.
    """
    programs.clear()
