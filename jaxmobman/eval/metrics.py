"""From trajectories to numbers: per-scenario metrics and batch summaries with 95 % intervals.

A scenario **succeeds** when, over the whole run:

- the platform never touches an obstacle (clearance > 0 at every step);
- no arm joint leaves its limits;
- no command sent to an actuator exceeds its rated speed (``max |u_i| / u_max_i <= 1``, with a
  relative slack of 1e-5 for float rounding);
- the end-effector tracking error ``|xi*_f - xi|`` against the filtered set-point stays below
  :data:`TRACKING_TOLERANCE` (5 cm).

Acceleration-limit violations (commands changing faster than ``u_dot_max``) are measured and
reported, but are not part of success: the paper bounds them through the set-point filter and
the beta^3 transitions, not by a hard guarantee.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.constraints.names import CONSTRAINTS
from jaxmobman.core.numerics import ordered_sum
from jaxmobman.model.robot import Robot
from jaxmobman.sim.rollout import Trajectory, closed_loop_step, init_carry

#: Largest tolerated end-effector tracking error [m] for a scenario to succeed.
TRACKING_TOLERANCE = 0.05
#: Relative slack on rated limits, for float rounding.
LIMIT_SLACK = 1e-5


class Metrics(NamedTuple):
    """Per-scenario metrics (scalars; (C,) for ``active_fraction``)."""

    success: jax.Array  # bool
    collision: jax.Array  # bool, clearance <= 0 at some step
    min_clearance: jax.Array  # [m] smallest platform clearance over the run
    joint_limit_violation: jax.Array  # bool
    max_joint_excess: jax.Array  # [rad] largest excursion beyond a joint limit (0 if none)
    actuator_limit_violation: jax.Array  # bool, a sent command above its rated speed
    max_abs_u_ratio: jax.Array  # max over steps and inputs of |u_i| / u_max_i (sent commands)
    max_u_ratio_raw: jax.Array  # the same before the controller's last guard
    guard_fraction: jax.Array  # share of steps where the last guard had to scale u down
    accel_guard_fraction: jax.Array  # share of steps whose command change broke a rated acceleration before the guard
    accel_violation: jax.Array  # bool, a command changed faster than u_dot_max (from rest: u = 0 before step 0)
    max_accel_ratio: jax.Array  # max |du_i/dt| / u_dot_max_i of the sent commands, from rest
    accel_violation_fraction: jax.Array  # share of steps whose command change broke a rated acceleration
    max_applied_accel_ratio: jax.Array  # the same ratio for the inputs the plant realised, from rest
    torque_saturation_fraction: jax.Array  # share of steps where an actuator hit its torque limit
    infeasible_fraction: jax.Array  # share of steps the controller could not meet all its constraints
    tracking_rmse: jax.Array  # [m] RMS of |xi*_f - xi|
    tracking_max: jax.Array  # [m] max of |xi*_f - xi|
    tracking_failure: jax.Array  # bool, tracking_max >= TRACKING_TOLERANCE
    active_fraction: jax.Array  # (C,) share of steps each constraint was active
    alpha_mean: jax.Array  # mean redundancy scaling alpha
    speed_ratio: jax.Array  # sum |xi_dot*_f| / sum |xi_dot*| (1 when the operator never moves)


#: Control steps per block of a streamed rollout (:func:`rollout_metrics`); a power of two, so
#: that the blocks' pairwise sums combine into exactly the pairwise sum of the whole run.
BLOCK_STEPS = 32


class PartialMetrics(NamedTuple):
    """The reductions of a run of consecutive steps from which :func:`finish_metrics` makes the metrics:
    extremes, step counts and pairwise sums (``ordered_sum``). Each field combines over steps by
    its reduction in :data:`_REDUCTIONS`."""

    min_clearance: jax.Array
    max_excess: jax.Array  # [rad] largest excursion beyond a joint limit (0 if none)
    max_u_ratio: jax.Array
    max_u_ratio_raw: jax.Array
    max_accel: jax.Array
    max_applied: jax.Array
    tracking_max: jax.Array
    guard: jax.Array  # steps counted (float: exact below 2**24 steps)
    accel_guard: jax.Array
    accel_violation: jax.Array
    saturated: jax.Array
    infeasible: jax.Array
    active: jax.Array  # (C,) steps each constraint was active
    err2: jax.Array  # pairwise sums
    raw_speed: jax.Array
    filt_speed: jax.Array
    alpha: jax.Array


#: How each field of :class:`PartialMetrics` combines over steps (a leading axis, in order): the lowest
#: value, the highest, a count of steps (exact in any order), a pairwise sum (``ordered_sum``).
_REDUCTIONS = {
    **dict.fromkeys(("min_clearance",), lambda x: jnp.min(x, axis=0)),
    **dict.fromkeys(
        ("max_excess", "max_u_ratio", "max_u_ratio_raw", "max_accel", "max_applied", "tracking_max"),
        lambda x: jnp.max(x, axis=0),
    ),
    **dict.fromkeys(
        ("guard", "accel_guard", "accel_violation", "saturated", "infeasible", "active"), lambda x: jnp.sum(x, axis=0)
    ),
    **dict.fromkeys(("err2", "raw_speed", "filt_speed", "alpha"), ordered_sum),
}
assert set(_REDUCTIONS) == set(PartialMetrics._fields)


def _step_terms(robot: Robot, row: Trajectory, u_prev: jax.Array, applied_prev: jax.Array, dt: float) -> PartialMetrics:
    """One step's terms (``row``: one row of a :class:`Trajectory`; ``u_prev`` (4,) the command
    the step before sent and ``applied_prev`` (4,) what it realised, zeros before the first step:
    from rest): the extremes' values, a count's 0 or 1, a sum's term."""
    dtype = row.clearance.dtype

    def counted(mask):
        return mask.astype(dtype)

    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]  # (2,)
    qb = row.q[0:2]
    accel = jnp.abs(row.u_cmd - u_prev) / dt / robot.u_dot_max
    applied = jnp.abs(row.u_applied - applied_prev) / dt / robot.u_dot_max
    err = jnp.linalg.norm(row.xi_ref - row.xi)
    return PartialMetrics(
        min_clearance=row.clearance,
        max_excess=jnp.max(jnp.maximum(jnp.maximum(lo - qb, qb - hi), 0.0)),
        max_u_ratio=jnp.max(jnp.abs(row.u_cmd) / robot.u_max),
        max_u_ratio_raw=row.u_ratio_raw,
        max_accel=jnp.max(accel),
        max_applied=jnp.max(applied),
        tracking_max=err,
        guard=counted(row.u_ratio_raw > 1.0 + LIMIT_SLACK),
        accel_guard=counted(row.accel_ratio_raw > 1.0 + LIMIT_SLACK),
        accel_violation=counted(jnp.max(accel) > 1.0 + LIMIT_SLACK),
        saturated=counted(row.saturated),
        infeasible=counted(row.infeasible),
        active=jax.nn.one_hot(row.active, row.indicators.shape[-1], dtype=dtype),
        err2=err**2,
        raw_speed=jnp.linalg.norm(row.xi_dot_raw),
        filt_speed=jnp.linalg.norm(row.xi_dot_f),
        alpha=row.alpha,
    )


def _reduce(terms: PartialMetrics) -> PartialMetrics:
    """The reductions of consecutive steps' terms (stacked along a leading axis, in order)."""
    return PartialMetrics(**{name: _REDUCTIONS[name](getattr(terms, name)) for name in PartialMetrics._fields})


def partial_metrics(
    robot: Robot, traj: Trajectory, u_prev: jax.Array, applied_prev: jax.Array, dt: float
) -> PartialMetrics:
    """The reductions of the rows ``traj`` (T', ...) of a run, whose step before them sent
    ``u_prev`` (4,) and realised ``applied_prev`` (zeros before the first step: from rest)."""
    u_before = jnp.concatenate([u_prev[None], traj.u_cmd[:-1]])
    applied_before = jnp.concatenate([applied_prev[None], traj.u_applied[:-1]])
    terms = jax.vmap(_step_terms, in_axes=(None, 0, 0, 0, None))(robot, traj, u_before, applied_before, dt)
    return _reduce(terms)


def finish_metrics(parts: PartialMetrics, steps: int) -> Metrics:
    """The metrics of a run of ``steps`` steps from the partials of its consecutive pieces
    (stacked along a leading axis, in order)."""

    def share(counts):  # of the run's steps
        return jnp.sum(counts, axis=0) / steps

    min_clearance = jnp.min(parts.min_clearance)
    excess = jnp.max(parts.max_excess)
    u_ratio = jnp.max(parts.max_u_ratio)
    max_accel = jnp.max(parts.max_accel)
    tracking_max = jnp.max(parts.tracking_max)
    raw_speed, filt_speed = ordered_sum(parts.raw_speed), ordered_sum(parts.filt_speed)
    speed_ratio = jnp.where(raw_speed > 0, filt_speed / jnp.where(raw_speed > 0, raw_speed, 1.0), 1.0)
    collision = min_clearance <= 0.0
    jl = excess > 0.0
    act = u_ratio > 1.0 + LIMIT_SLACK
    track_fail = tracking_max >= TRACKING_TOLERANCE
    return Metrics(
        success=~(collision | jl | act | track_fail),
        collision=collision,
        min_clearance=min_clearance,
        joint_limit_violation=jl,
        max_joint_excess=excess,
        actuator_limit_violation=act,
        max_abs_u_ratio=u_ratio,
        max_u_ratio_raw=jnp.max(parts.max_u_ratio_raw),
        guard_fraction=share(parts.guard),
        accel_guard_fraction=share(parts.accel_guard),
        accel_violation=max_accel > 1.0 + LIMIT_SLACK,
        max_accel_ratio=max_accel,
        accel_violation_fraction=share(parts.accel_violation),
        max_applied_accel_ratio=jnp.max(parts.max_applied),
        torque_saturation_fraction=share(parts.saturated),
        infeasible_fraction=share(parts.infeasible),
        tracking_rmse=jnp.sqrt(ordered_sum(parts.err2) / steps),
        tracking_max=tracking_max,
        tracking_failure=track_fail,
        active_fraction=share(parts.active),
        alpha_mean=ordered_sum(parts.alpha) / steps,
        speed_ratio=speed_ratio,
    )


def scenario_metrics(robot: Robot, traj: Trajectory, dt: float) -> Metrics:
    """Metrics of one trajectory (a single-scenario function: vmap it for batches)."""
    rest = jnp.zeros_like(traj.u_cmd[0])  # from rest: the command before the first step is 0
    part = partial_metrics(robot, traj, rest, rest, dt)
    return finish_metrics(jax.tree.map(lambda x: x[None], part), traj.q.shape[0])


def rollout_metrics(plant, controller, robot: Robot, gains, scenario) -> Metrics:
    """The metrics of ``scenario``'s closed-loop run without keeping its trajectory: those of
    ``scenario_metrics(robot, rollout(plant, controller, robot, gains, scenario), dt)``.

    Each step emits its terms (:func:`_step_terms`, 16 numbers and the active constraint's
    one-hot) instead of its row of the trajectory, and the run is scanned in blocks of
    :data:`BLOCK_STEPS` steps (and a shorter last one) whose terms are reduced (:func:`_reduce`)
    as soon as the block ends. So a batch holds a block of terms, not a run (a sweep's chunk held
    180 MB of rows per device at T = 2000, and the operating system mapped them afresh for every
    chunk). Extremes and step counts combine exactly; the pairwise sums of blocks of a
    power-of-two length combine into the pairwise sum of the whole run (``ordered_sum``'s tree
    pairs aligned blocks first). So from the same rows the metrics are the same bits
    (``tests/test_closed_loop.py``). XLA may round a row's arithmetic differently in another
    program, by a last bit: the norms of the tracking error and of the set-points' speeds
    (``tracking_rmse``, ``tracking_max`` and ``speed_ratio`` then differ by about 1e-7 relative).
    """
    carry = init_carry(plant, controller, robot, gains, scenario.q0, scenario.obstacles.shape[0])

    def step(state, xi_dot_cmd):
        carry, u_prev, applied_prev = state
        carry, row = closed_loop_step(
            plant, controller, robot, gains, scenario.obstacles, scenario.obstacle_mask, scenario.dt, carry, xi_dot_cmd
        )
        return (carry, row.u_cmd, row.u_applied), _step_terms(robot, row, u_prev, applied_prev, scenario.dt)

    def block(state, joystick):
        state, terms = jax.lax.scan(step, state, joystick)
        return state, _reduce(terms)

    steps = scenario.horizon
    full = steps // BLOCK_STEPS
    rest = jnp.zeros((4,), scenario.joystick.dtype)
    state, parts = (carry, rest, rest), []
    if full:
        blocks = scenario.joystick[: full * BLOCK_STEPS].reshape(full, BLOCK_STEPS, -1)
        state, stacked = jax.lax.scan(block, state, blocks)
        parts.append(stacked)
    if steps % BLOCK_STEPS:
        _, tail = block(state, scenario.joystick[full * BLOCK_STEPS :])
        parts.append(jax.tree.map(lambda x: x[None], tail))
    return finish_metrics(jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts), steps)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (well behaved at 0 and n)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


#: The rates of a summary: name -> per-scenario boolean metric.
RATES = {
    "success": "success",
    "collision": "collision",
    "joint_limit_violation": "joint_limit_violation",
    "actuator_limit_violation": "actuator_limit_violation",
    "accel_violation": "accel_violation",
    "tracking_failure": "tracking_failure",
}


def summarize(metrics: Metrics | dict, constraint_names: tuple[str, ...] = CONSTRAINTS) -> dict:
    """Batch summary of per-scenario metrics (NumPy arrays with a leading N axis).

    ``constraint_names`` names the columns of ``active_fraction`` (the controller's constraints,
    :func:`jaxmobman.controllers.constraint_names`).

    Every rate comes with its 95 % Wilson interval (``<name>_rate``, ``<name>_ci95``).
    """
    m = {k: np.asarray(v) for k, v in (metrics._asdict() if hasattr(metrics, "_asdict") else metrics).items()}
    n = int(m["success"].shape[0])
    out: dict = {"n": n}
    for name, field in RATES.items():
        k = int(np.sum(m[field]))
        out[f"{name}_rate"] = k / n
        out[f"{name}_ci95"] = list(wilson_interval(k, n))
    out["max_abs_u_ratio"] = float(np.max(m["max_abs_u_ratio"]))
    out["max_u_ratio_raw"] = float(np.max(m["max_u_ratio_raw"]))
    out["guard_fraction_mean"] = float(np.mean(m["guard_fraction"]))
    out["accel_guard_fraction_mean"] = float(np.mean(m["accel_guard_fraction"]))
    out["max_accel_ratio_p95"] = float(np.percentile(m["max_accel_ratio"], 95))
    out["accel_violation_fraction_mean"] = float(np.mean(m["accel_violation_fraction"]))
    out["max_applied_accel_ratio_p95"] = float(np.percentile(m["max_applied_accel_ratio"], 95))
    out["torque_saturation_fraction_mean"] = float(np.mean(m["torque_saturation_fraction"]))
    out["infeasible_fraction_mean"] = float(np.mean(m["infeasible_fraction"]))
    out["tracking_rmse_mean"] = float(np.mean(m["tracking_rmse"]))
    out["tracking_rmse_p95"] = float(np.percentile(m["tracking_rmse"], 95))
    out["tracking_max_p95"] = float(np.percentile(m["tracking_max"], 95))
    out["min_clearance_p05"] = float(np.percentile(m["min_clearance"], 5))
    out["min_clearance_min"] = float(np.min(m["min_clearance"]))
    out["alpha_mean"] = float(np.mean(m["alpha_mean"]))
    out["speed_ratio_mean"] = float(np.mean(m["speed_ratio"]))
    frac = np.mean(m["active_fraction"], axis=0)
    if len(constraint_names) != frac.shape[0]:
        raise ValueError(f"summarize: {frac.shape[0]} constraints in the metrics, {len(constraint_names)} names given")
    out["active_fraction"] = {name: float(f) for name, f in zip(constraint_names, frac)}
    out["tracking_tolerance_m"] = TRACKING_TOLERANCE
    return out


def format_summary(summary: dict) -> str:
    """A short human-readable table of a summary."""
    lines = [f"{'metric':<30} {'value':>10}   95% interval"]
    for name in RATES:
        lo, hi = summary[f"{name}_ci95"]
        lines.append(f"{name + ' rate':<30} {summary[f'{name}_rate']:>10.4f}   [{lo:.4f}, {hi:.4f}]")
    for key, unit in (
        ("max_abs_u_ratio", ""),
        ("guard_fraction_mean", ""),
        ("max_accel_ratio_p95", ""),
        ("tracking_rmse_mean", "m"),
        ("tracking_rmse_p95", "m"),
        ("min_clearance_p05", "m"),
        ("alpha_mean", ""),
        ("speed_ratio_mean", ""),
    ):
        lines.append(f"{key:<30} {summary[key]:>10.4f}   {unit}")
    act = ", ".join(f"{k} {v:.2f}" for k, v in summary["active_fraction"].items())
    lines.append(f"{'active fraction':<30} {act}")
    return "\n".join(lines)
