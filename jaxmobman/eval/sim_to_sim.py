"""Sim-to-sim: the same scenarios and gains on two plants (the kinematic tier and a dynamics tier).

:func:`run_tier` runs a batch on one tier and keeps, besides the metrics, what a comparison needs
of each trajectory (end-effector path, configuration, commanded and realised inputs).
:func:`compare_tiers` runs several tiers on the same scenarios and reports, against a reference
tier:

- the **end-effector path deviation** ``|xi_tier(t) - xi_ref(t)|`` per scenario (mean, max) and
  over time (median and 95th percentile across scenarios), and by the constraint active in the
  reference run;
- **success and failure rates side by side**, with how many scenarios change outcome;
- **lag**: for each input, the delay (in control steps) that best aligns the realised input with
  the command, over every scenario;
- **slip**: the platform speed the wheel angles imply (odometry) minus the platform's actual
  speed, overall and against the commanded turning rate (cylinder wheels scrub when turning);
- **torque saturation**: the share of steps where an actuator hit its torque limit.

``experiments/sim_to_sim.py`` and ``notebooks/dynamics_gap.ipynb`` are thin users of this module;
:func:`jaxmobman.viz.plots.dynamics_gap_figure` draws its report.
"""

from __future__ import annotations

import itertools
import time
from typing import NamedTuple

import numpy as np

from jaxmobman.constraints.names import CONSTRAINTS
from jaxmobman.controllers import constraint_names
from jaxmobman.controllers.paper import PaperController
from jaxmobman.eval.metrics import scenario_metrics, summarize
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.runtime import programs
from jaxmobman.sim.batching import map_chunks, plant_chunking
from jaxmobman.sim.rollout import traced_rollout
from jaxmobman.sim.scenario import Scenario


class Record(NamedTuple):
    """The part of a trajectory a tier comparison reads (one row per control step)."""

    xi: np.ndarray  # (T, 2) [m] end-effector position
    q: np.ndarray  # (T, 7) configuration
    u_cmd: np.ndarray  # (T, 4) command sent
    u_applied: np.ndarray  # (T, 4) realised inputs at the end of each step
    active: np.ndarray  # (T,) active constraint


@programs.kept(maxsize=8)
def record_function(plant, controller, dt: float):
    """``(scenario, robot, gains) -> (Metrics, Record)``, one function object per plant (compiles once)."""

    def fn(scenario: Scenario, robot: Robot, gains: Gains):
        traj = traced_rollout(plant, controller, robot, gains, scenario)
        record = Record(traj.xi, traj.q, traj.u_cmd, traj.u_applied, traj.active)
        return scenario_metrics(robot, traj, dt), record

    return fn


def run_tier(
    tier: str,
    scenarios: Scenario,
    robot: Robot | None = None,
    gains: Gains | None = None,
    chunk_size: int = 256,
    plant=None,
    controller=None,
) -> tuple[dict, Record, float]:
    """Run ``scenarios`` on ``tier``: ``(metrics as NumPy arrays, Record, wall seconds)``.

    ``plant`` overrides the tier's default plant (e.g. an :class:`~jaxmobman.plants.mjx.MJXPlant`
    with other settings); ``controller`` any :class:`~jaxmobman.controllers.Controller` (default
    ``PaperController()``). Chunking follows the sweep: MJX at most 512 scenarios per device, the C
    MuJoCo tier on one JAX device.
    """
    from jaxmobman.plants import check_robot, make_plant

    robot = Robot() if robot is None else robot
    gains = Gains() if gains is None else gains
    plant = make_plant(tier, robot) if plant is None else plant
    check_robot(plant, robot)
    chunk_size, devices = plant_chunking(plant, chunk_size)
    fn = record_function(plant, PaperController() if controller is None else controller, scenarios.dt)
    t0 = time.perf_counter()
    metrics, record = map_chunks(fn, scenarios, chunk_size, shared=(robot, gains), devices=devices)
    wall = time.perf_counter() - t0
    return {k: np.asarray(v) for k, v in metrics._asdict().items()}, Record(*map(np.asarray, record)), wall


def best_lag(command: np.ndarray, applied: np.ndarray, max_lag: int = 30) -> int:
    """The shift s (control steps) minimising the mean of ``(applied[t + s] - command[t])**2``.

    ``command`` and ``applied`` are (N, T) arrays of one input; ``applied[t]`` is measured at the
    end of step t, so a plant that follows at once has lag 0.
    """
    errors = [np.mean((applied[:, s:] - command[:, : command.shape[1] - s]) ** 2) for s in range(max_lag + 1)]
    return int(np.argmin(errors))


def platform_slip(record: Record, robot: Robot, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step odometry error ``(v_wheels - v_true, omega_wheels - omega_true)``, each (N, T-1).

    ``v_wheels = r (dphi_r + dphi_l) / (2 dt)`` and ``omega_wheels = r (dphi_r - dphi_l) / (2 b dt)``
    from the wheel angles; the true values from the platform pose over the same step.
    """
    r, b = float(robot.wheel_radius), float(robot.half_track)
    q = np.asarray(record.q, np.float64)
    d = np.diff(q, axis=1)
    theta = q[:, :-1, 4] + 0.5 * d[..., 4]
    v_true = (d[..., 2] * np.cos(theta) + d[..., 3] * np.sin(theta)) / dt
    omega_true = d[..., 4] / dt
    v_odo = r * (d[..., 5] + d[..., 6]) / (2 * dt)
    omega_odo = r * (d[..., 5] - d[..., 6]) / (2 * b * dt)
    return v_odo - v_true, omega_odo - omega_true


def compare_tiers(
    scenarios: Scenario,
    tiers: tuple[str, ...] = ("kinematic", "mujoco"),
    reference: str = "kinematic",
    robot: Robot | None = None,
    gains: Gains | None = None,
    chunk_size: int = 256,
    log=print,
    controller=None,
) -> tuple[dict, dict]:
    """Run every tier on the same scenarios under ``controller`` (default ``PaperController()``) and
    compare each with ``reference``.

    Returns ``(report, arrays)``: ``report`` is JSON-ready (summaries, deviations, lags, slip,
    timings); ``arrays`` holds per-tier metrics and records and per-tier deviation arrays, for
    plots and notebooks.
    """
    robot = Robot() if robot is None else robot
    gains = Gains() if gains is None else gains
    if reference not in tiers:
        tiers = (reference, *tiers)
    dt = scenarios.dt
    n, horizon = scenarios.batch_size, scenarios.horizon
    results = {}
    for tier in tiers:
        log(f"sim-to-sim: {n} scenarios x {horizon} steps on tier {tier} ...")
        results[tier] = run_tier(tier, scenarios, robot, gains, chunk_size, controller=controller)
        log(f"  {tier}: {results[tier][2]:.1f} s")
    ref_metrics, ref_record, _ = results[reference]
    report: dict = {"n": n, "horizon": horizon, "dt": dt, "reference": reference, "tiers": {}}
    arrays: dict = {"time": np.arange(horizon) * dt}
    names = constraint_names(PaperController() if controller is None else controller)
    for tier, (metrics, record, wall) in results.items():
        summary = summarize(metrics, names)
        entry = {
            "wall_s": wall,
            "control_steps_per_s": n * horizon / wall,
            "summary": {k: summary[k] for k in _SUMMARY_KEYS},
            "lag_steps": {
                name: best_lag(record.u_cmd[..., i], record.u_applied[..., i])
                for i, name in enumerate(("qb1_dot", "qb2_dot", "v", "omega"))
            },
        }
        slip_v, slip_w = platform_slip(record, robot, dt)
        omega_cmd = np.abs(record.u_cmd[:, :-1, 3])
        edges = np.array([0.0, 0.1, 0.3, 0.6, np.inf])
        which = np.digitize(omega_cmd, edges) - 1
        entry["slip"] = {
            "v_abs_mean": float(np.mean(np.abs(slip_v))),
            "omega_abs_mean": float(np.mean(np.abs(slip_w))),
            "omega_bins": [f"{a:g}-{b:g}" for a, b in itertools.pairwise(edges)],
            "omega_abs_mean_by_bin": [
                float(np.mean(np.abs(slip_w[which == k]))) if np.any(which == k) else None
                for k in range(len(edges) - 1)
            ],
        }
        arrays[tier] = {"metrics": metrics, "record": record, "slip_omega": slip_w}
        if tier != reference:
            dev = np.linalg.norm(record.xi - ref_record.xi, axis=-1)  # (N, T)
            arrays[tier]["deviation"] = dev
            by_constraint = {
                name: float(np.mean(dev[ref_record.active == c])) if np.any(ref_record.active == c) else None
                for c, name in enumerate(CONSTRAINTS)
            }
            ref_ok, ok = ref_metrics["success"].astype(bool), metrics["success"].astype(bool)
            entry["deviation"] = {
                "mean_m": float(np.mean(dev)),
                "scenario_max_median_m": float(np.median(dev.max(axis=1))),
                "scenario_max_p95_m": float(np.percentile(dev.max(axis=1), 95)),
                "max_m": float(dev.max()),
                "final_median_m": float(np.median(dev[:, -1])),
                "mean_by_active_constraint_m": by_constraint,
            }
            entry["outcome_vs_reference"] = {
                "both_succeed": int(np.sum(ref_ok & ok)),
                "only_reference_succeeds": int(np.sum(ref_ok & ~ok)),
                "only_this_succeeds": int(np.sum(~ref_ok & ok)),
                "both_fail": int(np.sum(~ref_ok & ~ok)),
            }
        report["tiers"][tier] = entry
    return report, arrays


_SUMMARY_KEYS = (
    "success_rate",
    "success_ci95",
    "collision_rate",
    "collision_ci95",
    "joint_limit_violation_rate",
    "joint_limit_violation_ci95",
    "actuator_limit_violation_rate",
    "tracking_failure_rate",
    "tracking_failure_ci95",
    "tracking_rmse_mean",
    "tracking_max_p95",
    "min_clearance_p05",
    "torque_saturation_fraction_mean",
    "speed_ratio_mean",
    "accel_violation_rate",
    "accel_violation_ci95",
    "max_accel_ratio_p95",
    "max_applied_accel_ratio_p95",
    "accel_guard_fraction_mean",
)


def _max_cell(deviation: dict | None) -> str:
    if deviation is None:
        return "-"
    return f"{1e3 * deviation['scenario_max_median_m']:.1f} / {1e3 * deviation['scenario_max_p95_m']:.1f}"


def format_report(report: dict) -> str:
    """A short table of a :func:`compare_tiers` report."""
    tiers = list(report["tiers"])
    rows = [
        ("success rate", lambda e: f"{e['summary']['success_rate']:.4f}"),
        ("success 95% CI", lambda e: "[{:.3f}, {:.3f}]".format(*e["summary"]["success_ci95"])),
        ("collision rate", lambda e: f"{e['summary']['collision_rate']:.4f}"),
        ("joint-limit violation rate", lambda e: f"{e['summary']['joint_limit_violation_rate']:.4f}"),
        ("tracking failure rate", lambda e: f"{e['summary']['tracking_failure_rate']:.4f}"),
        ("tracking RMSE mean [mm]", lambda e: f"{1e3 * e['summary']['tracking_rmse_mean']:.2f}"),
        ("torque saturation (share)", lambda e: f"{e['summary']['torque_saturation_fraction_mean']:.4f}"),
        ("accel violation rate (from rest)", lambda e: f"{e['summary']['accel_violation_rate']:.4f}"),
        ("max accel ratio p95, sent", lambda e: f"{e['summary']['max_accel_ratio_p95']:.2f}"),
        ("max accel ratio p95, realised", lambda e: f"{e['summary']['max_applied_accel_ratio_p95']:.2f}"),
        ("lag v / omega [steps]", lambda e: f"{e['lag_steps']['v']} / {e['lag_steps']['omega']}"),
        ("slip |omega| mean [rad/s]", lambda e: f"{e['slip']['omega_abs_mean']:.4f}"),
        ("EE deviation mean [mm]", lambda e: f"{1e3 * e['deviation']['mean_m']:.1f}" if "deviation" in e else "-"),
        (
            "EE deviation max, median/p95 [mm]",
            lambda e: _max_cell(e.get("deviation")),
        ),
        ("control steps/s", lambda e: f"{e['control_steps_per_s']:,.0f}"),
    ]
    width = max(len(r[0]) for r in rows) + 2
    lines = [f"{'':<{width}}" + "".join(f"{t:>18}" for t in tiers)]
    for name, cell in rows:
        lines.append(f"{name:<{width}}" + "".join(f"{cell(report['tiers'][t]):>18}" for t in tiers))
    return "\n".join(lines)
