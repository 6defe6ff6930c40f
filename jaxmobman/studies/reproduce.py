"""The paper's teleoperation result (section 5, Figs. 4 and 5) on the scripted mission."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxmobman.controllers import constraint_names, controller_record
from jaxmobman.controllers.paper import PaperController
from jaxmobman.eval.metrics import scenario_metrics
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.plants import KinematicPlant
from jaxmobman.runtime.files import atomic_write
from jaxmobman.sim.rollout import rollout
from jaxmobman.sim.scenario import paper_scenario


def count_cusps(v: np.ndarray, threshold: float = 0.01) -> int:
    """Cusps of the platform path: reversals of the platform's forward speed v [m/s].

    A cusp is counted each time v changes sign between two moments where ``|v| > threshold``.
    """
    moving = np.asarray(v)[np.abs(v) > threshold]
    return int(np.sum(np.diff(np.sign(moving)) != 0))


def reproduce(out: str | Path, gains: Gains | None = None, controller=None) -> dict:
    """Run the scripted mission with ``controller`` (default ``PaperController()``), and again with
    the paper's 2006 form (every fix off, in ``out/2006``); write the figures, the trajectories and
    ``report.json`` to ``out``."""
    out = Path(out)
    gains = Gains() if gains is None else gains
    report = mission(out, PaperController() if controller is None else controller, gains)
    report["2006_form"] = mission(out / "2006", PaperController.original(), gains)
    atomic_write(out / "report.json", lambda f: f.write(json.dumps(report, indent=2).encode()))
    return report


def mission(out: Path, controller, gains: Gains) -> dict:
    """One run of the scripted mission under ``controller``: figures, ``trajectory.npz`` and
    ``report.json`` in ``out``; returns the report."""
    from jaxmobman.viz import plots

    out.mkdir(parents=True, exist_ok=True)
    robot = Robot()
    scenario = paper_scenario()
    traj = rollout(KinematicPlant(), controller, robot, gains, scenario)
    metrics = {k: np.asarray(v).tolist() for k, v in scenario_metrics(robot, traj, scenario.dt)._asdict().items()}
    traj = type(traj)(*(np.asarray(x) for x in traj))
    arrays = {k: v for k, v in traj._asdict().items()}
    arrays.update(
        obstacles=np.asarray(scenario.obstacles),
        obstacle_mask=np.asarray(scenario.obstacle_mask),
        dt=np.asarray(scenario.dt),
        joystick=np.asarray(scenario.joystick),
    )
    atomic_write(out / "trajectory.npz", lambda f: np.savez(f, **arrays))
    names = constraint_names(controller)
    plots.speed_setpoint_figure(traj, scenario.dt, out / "speed_setpoint.png", names)
    plots.planar_view_figure(
        traj, scenario.obstacles, scenario.obstacle_mask, robot=robot, path=out / "planar_view.png"
    )
    plots.constraint_timeline_figure(traj, scenario.dt, out / "constraints.png", names)

    spans = plots.active_spans(traj.active, plots.constraint_index(names, "obstacle"))
    raw = np.linalg.norm(traj.xi_dot_raw, axis=1)
    filt = np.linalg.norm(traj.xi_dot_f, axis=1)
    drops = [float(np.mean(raw[a:b] - filt[a:b])) for a, b in spans]
    report = {
        "controller": {
            **controller_record(controller),
            **({"fixes": controller.fixes()} if isinstance(controller, PaperController) else {}),
        },
        "duration_s": traj.active.shape[0] * scenario.dt,
        "obstacles": int(np.sum(np.asarray(scenario.obstacle_mask))),
        "obstacle_avoidance_spans": len(spans),
        "spans_s": [[round(a * scenario.dt, 2), round(b * scenario.dt, 2)] for a, b in spans],
        "mean_speed_drop_per_span_m_s": [round(d, 4) for d in drops],
        "spans_with_filtered_speed_below_commanded": int(sum(d > 0.01 for d in drops)),
        "min_clearance_m": float(np.min(traj.clearance)),
        "collision": bool(metrics["collision"]),
        "platform_cusps": count_cusps(traj.u_applied[:, 2]),
        "max_abs_u_ratio": float(metrics["max_abs_u_ratio"]),
        "max_accel_ratio": float(metrics["max_accel_ratio"]),
        "guard_fraction": float(metrics["guard_fraction"]),
        "accel_guard_fraction": float(metrics["accel_guard_fraction"]),
        "tracking_max_m": float(metrics["tracking_max"]),
        "speed_ratio": float(metrics["speed_ratio"]),
        "active_fraction": dict(zip(names, (float(x) for x in metrics["active_fraction"]))),
        "success": bool(metrics["success"]),
        "files": ["speed_setpoint.png", "planar_view.png", "constraints.png", "trajectory.npz", "report.json"],
    }
    atomic_write(out / "report.json", lambda f: f.write(json.dumps(report, indent=2).encode()))
    return report
