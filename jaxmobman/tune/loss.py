"""The tuning loss on a trajectory: soft constraint hinges and tracking."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.flatten_util
import jax.numpy as jnp

from jaxmobman.core.numerics import ordered_mean, ordered_sum, safe_norm
from jaxmobman.eval.metrics import TRACKING_TOLERANCE
from jaxmobman.model.robot import Robot
from jaxmobman.sim.rollout import Trajectory


@dataclasses.dataclass(frozen=True)
class LossConfig:
    r"""Weights, scales and temperatures of the surrogate loss (see the module docstring).

    Attributes:
      tracking_scale: [m] e_0, the tracking error that costs 1.
      clearance_margin: [m] c_m, clearance below which the platform is penalised.
      joint_margin: [rad] j_m, joint margin below which an arm joint is penalised.
      actuator_margin: r_m, fraction of u_max above which commands are penalised.
      hinge_temperature: T of the smooth hinge, as a fraction of each margin.
      switch_temperature: [indicator units] straight-through temperature of the arbitration, or
        None (default) for its exact zero derivative. Measured on 256 training scenarios of
        2000 steps: the straight-through gradient is fed back through the closed loop and
        explodes (99th percentile of max ``|dL/dtheta|`` 1.5e16 at 0.2, 9e11 at 0.05, against 44
        for the exact gradient), so it is off by default.
      tracking_margin: [m] e_m, tracking error above which the tolerance hinge counts (below the
        5 cm of :data:`~jaxmobman.eval.metrics.TRACKING_TOLERANCE` that fails a scenario).
      w_tracking, w_clearance, w_joint, w_actuator, w_speed: the weights.
      w_tolerance: weight of the tolerance hinge :math:`\overline{h(e - e_m)^2}/(e_{tol} - e_m)^2`,
        the relaxation of the tracking-failure test (the mean squared error alone lets rare
        excursions past 5 cm through); 0 (off) by default, the loss the measured studies used.
      w_saturation: weight of the fraction of control steps in which an actuator hit its torque
        (on the kinematic tier, peak acceleration) limit, ``Trajectory.saturated``. A count: no
        gradient, so it serves the methods that only evaluate the loss. On C MuJoCo it is the
        frequent precursor of the rare runaway the loss otherwise sees only when it happens (an
        arm joint driven far past its limit under saturated torques); 0 (off) by default.
    """

    tracking_scale: float = 0.01
    clearance_margin: float = 0.1
    joint_margin: float = 0.3
    actuator_margin: float = 0.95
    hinge_temperature: float = 0.1
    switch_temperature: float | None = None
    w_tracking: float = 1.0
    w_clearance: float = 20.0
    w_joint: float = 5.0
    w_actuator: float = 1.0
    w_speed: float = 1.0
    tracking_margin: float = 0.03
    w_tolerance: float = 0.0
    w_saturation: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "switch_temperature" and value is None:
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"LossConfig.{f.name} = {value!r}: expected a finite number >= 0")
        for name in ("tracking_scale", "clearance_margin", "joint_margin", "hinge_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LossConfig.{name} = {getattr(self, name)!r}: expected > 0")
        if not 0 < self.tracking_margin < TRACKING_TOLERANCE:
            raise ValueError(
                f"LossConfig.tracking_margin = {self.tracking_margin!r}: expected in (0, {TRACKING_TOLERANCE}) [m]"
            )
        if not 0 < self.actuator_margin < 1:
            raise ValueError(f"LossConfig.actuator_margin = {self.actuator_margin!r}: expected in (0, 1)")


def _hinge(x: jax.Array, scale: float, temperature: float) -> jax.Array:
    """Smooth (x)_+ / scale with temperature ``temperature * scale``, squared."""
    t = temperature * scale
    return (t * jax.nn.softplus(x / t) / scale) ** 2


def scenario_loss(traj: Trajectory, config: LossConfig, robot: Robot) -> jax.Array:
    """The surrogate loss () of one trajectory (module docstring); joint margins from ``traj.q``
    and ``robot``'s limits, whatever constraints the controller has."""
    err2 = jnp.sum((traj.xi_ref - traj.xi) ** 2, axis=-1)
    tracking = ordered_mean(err2) / config.tracking_scale**2
    t = config.hinge_temperature
    clearance = ordered_mean(_hinge(config.clearance_margin - traj.clearance, config.clearance_margin, t))
    qb = traj.q[:, 0:2]
    margins = jnp.minimum(qb - robot.joint_limits[None, :, 0], robot.joint_limits[None, :, 1] - qb)
    joint = ordered_mean(jnp.sum(_hinge(config.joint_margin - margins, config.joint_margin, t), axis=-1))
    room = 1.0 - config.actuator_margin
    actuator = ordered_mean(_hinge(traj.u_ratio_raw - config.actuator_margin, room, t))
    raw = ordered_sum(safe_norm(traj.xi_dot_raw))
    filt = ordered_sum(safe_norm(traj.xi_dot_f))  # finite gradient at rest
    slowed = jnp.where(raw > 0, 1.0 - filt / jnp.where(raw > 0, raw, 1.0), 0.0)
    room_e = TRACKING_TOLERANCE - config.tracking_margin
    tolerance = ordered_mean(_hinge(jnp.sqrt(err2 + 1e-12) - config.tracking_margin, room_e, t))
    saturation = ordered_mean(traj.saturated.astype(err2.dtype))
    return (
        config.w_tracking * tracking
        + config.w_tolerance * tolerance
        + config.w_saturation * saturation
        + config.w_clearance * clearance
        + config.w_joint * joint
        + config.w_actuator * actuator
        + config.w_speed * slowed
    )
