r"""The kinematic plant: four velocity-controlled actuators under the controller (paper section 4).

The controller's ``u = [qb1_dot, qb2_dot, v, omega]`` becomes four actuator speed references:
the two arm joints and the two wheels (``phi_r_dot = (v + b omega)/r``,
``phi_l_dot = (v - b omega)/r``). Each actuator runs a discrete PI velocity loop with
feed-forward around a first-order motor, at ``substeps`` times the control rate:

.. math::
   e = \omega_{ref} - \omega,\quad z \leftarrow \mathrm{clip}(z + e\,h),\quad
   c = \mathrm{clip}(\omega_{ref} + k_p e + k_i z,\ \pm c_{max}),\quad
   \omega \leftarrow c + (\omega - c)\,e^{-h/\tau_m},

with the change of speed per substep bounded by the actuator's peak acceleration (its torque
limit). The arm joints integrate their speeds; the platform integrates the unicycle exactly for
constant wheel speeds over a substep,

.. math::
   \theta' = \theta + \Omega h,\quad
   (x, y)' = (x, y) + v h\,\mathrm{sinc}(\Omega h/2)\,(\cos, \sin)(\theta + \Omega h/2),

and the wheel angles integrate the wheel speeds. Joint limits are not enforced by the plant: a
joint that leaves them is a violation the metrics report.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman.core import trig
from jaxmobman.core.numerics import unstack
from jaxmobman.model.robot import Robot
from jaxmobman.plants.protocol import Capabilities, PlantOutput


class PlantState(NamedTuple):
    """State of a plant; every plant exposes the configuration as ``q``."""

    q: jax.Array  # (7,) configuration [qb1, qb2, x, y, theta, phi_r, phi_l]
    speed: jax.Array  # (4,) actuator speeds [qb1_dot, qb2_dot, phi_r_dot, phi_l_dot] [rad/s]
    integral: jax.Array  # (4,) PI integrators [rad]


def actuator_ratings(robot: Robot) -> tuple[jax.Array, jax.Array]:
    """Rated speed (4,) [rad/s] and acceleration (4,) [rad/s^2] of [arm1, arm2, wheel_r, wheel_l]."""
    r, b = robot.wheel_radius, robot.half_track
    wheel_speed = (robot.u_max[2] + b * robot.u_max[3]) / r
    wheel_accel = (robot.u_dot_max[2] + b * robot.u_dot_max[3]) / r
    speed = jnp.stack([robot.u_max[0], robot.u_max[1], wheel_speed, wheel_speed])
    accel = jnp.stack([robot.u_dot_max[0], robot.u_dot_max[1], wheel_accel, wheel_accel])
    return speed, accel


def u_to_actuators(robot: Robot, u: jax.Array) -> jax.Array:
    """Control inputs (4,) -> actuator speeds (4,) [arm1, arm2, wheel_r, wheel_l] [rad/s]."""
    r, b = robot.wheel_radius, robot.half_track
    return jnp.stack([u[0], u[1], (u[2] + b * u[3]) / r, (u[2] - b * u[3]) / r])


def actuators_to_u(robot: Robot, speed: jax.Array) -> jax.Array:
    """Actuator speeds (4,) -> control inputs (4,) ``[qb1_dot, qb2_dot, v, omega]``."""
    r, b = robot.wheel_radius, robot.half_track
    return jnp.stack([speed[0], speed[1], r * (speed[2] + speed[3]) / 2, r * (speed[2] - speed[3]) / (2 * b)])


def unicycle_step(pose: jax.Array, v: jax.Array, omega: jax.Array, h: float) -> jax.Array:
    """Exact pose (3,) ``[x, y, theta]`` after ``h`` [s] at constant ``v`` [m/s], ``omega`` [rad/s]."""
    return jnp.stack(unicycle_step_xy(pose[0], pose[1], pose[2], v, omega, h))


def unicycle_step_xy(x, y, theta, v, omega, h: float):
    """:func:`unicycle_step` on scalars: ``(x, y, theta)`` after ``h`` [s]."""
    half = 0.5 * omega * h
    chord = v * h * trig.sin_over(half)  # sin(half)/half, smooth at 0
    sin_mid, cos_mid = trig.sincos(theta + half)
    return x + chord * cos_mid, y + chord * sin_mid, theta + omega * h


@dataclasses.dataclass(frozen=True)
class KinematicPlant:
    """Kinematic tier: PI-controlled first-order motors and exact nonholonomic integration.

    Every attribute is static configuration: a change recompiles.

    Attributes:
      substeps: low-level loop steps per control period (the loops run this much faster).
      motor_tau: [s] mechanical time constant of each motor.
      kp: proportional gain of the velocity loops (dimensionless).
      ki: [1/s] integral gain of the velocity loops.
      accel_headroom: peak actuator acceleration (torque limit) as a multiple of the rated one.
      drive_headroom: motor command saturation as a multiple of the rated speed.
    """

    substeps: int = 5
    motor_tau: float = 0.02
    kp: float = 2.0
    ki: float = 20.0
    accel_headroom: float = 2.0
    drive_headroom: float = 1.5
    name: str = "kinematic"
    #: Differentiable in reverse mode; wide chunks on CPU.
    capabilities: ClassVar[Capabilities] = Capabilities(gradient_mode="reverse", wide_cpu_chunks=True)

    def __post_init__(self):
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"KinematicPlant.substeps = {self.substeps!r}: expected an integer >= 1")
        for field in ("motor_tau", "accel_headroom", "drive_headroom"):
            if not getattr(self, field) > 0:
                raise ValueError(f"KinematicPlant.{field} = {getattr(self, field)!r}: expected > 0")
        for field in ("kp", "ki"):
            if not getattr(self, field) >= 0:
                raise ValueError(f"KinematicPlant.{field} = {getattr(self, field)!r}: expected >= 0")

    def init(self, robot: Robot, q0: jax.Array) -> PlantState:
        """At rest in configuration ``q0`` (7,)."""
        del robot
        zeros = jnp.zeros((4,), q0.dtype)
        return PlantState(q=q0, speed=zeros, integral=zeros)

    def step(self, robot: Robot, state: PlantState, u: jax.Array, dt: float) -> tuple[PlantState, PlantOutput]:
        """Hold the command ``u`` (4,) for one control period ``dt`` [s] (zero-order hold).

        Written on scalars (one per actuator and pose coordinate), so that under ``vmap`` every
        operation of the substep loop is elementwise over the batch.
        """
        h = dt / self.substeps
        decay = math.exp(-h / self.motor_tau)
        r, b = robot.wheel_radius, robot.half_track
        rated_speed, rated_accel = actuator_ratings(robot)
        # Every vector read once (unstack): in reverse mode, cotangents gathered by one concatenation.
        ref = u_to_actuators(robot, unstack(u))
        speed = list(unstack(state.speed))
        integral = list(unstack(state.integral))
        c_max = [self.drive_headroom * rated_speed[i] for i in range(4)]
        z_max = [0.5 * rated_speed[i] / self.ki if self.ki > 0 else 0.0 * rated_speed[i] for i in range(4)]
        dw_max = [self.accel_headroom * rated_accel[i] * h for i in range(4)]
        pose = unstack(state.q)
        excess = tuple(jnp.zeros_like(speed[0]) for _ in range(4))  # largest |change| - dw_max seen

        def substep(carry, _):
            (qb1, qb2, x, y, theta, phi_r, phi_l), speed, integral, excess = carry
            speed, integral, excess = list(speed), list(integral), list(excess)
            for i in range(4):
                error = ref[i] - speed[i]
                integral[i] = jnp.clip(integral[i] + error * h, -z_max[i], z_max[i])
                command = jnp.clip(ref[i] + self.kp * error + self.ki * integral[i], -c_max[i], c_max[i])
                change = (command - speed[i]) * (1.0 - decay)  # first-order motor towards the command
                excess[i] = jnp.maximum(excess[i], jnp.abs(change) - dw_max[i])
                speed[i] = speed[i] + jnp.clip(change, -dw_max[i], dw_max[i])
            v = 0.5 * r * (speed[2] + speed[3])
            omega = 0.5 * r * (speed[2] - speed[3]) / b
            x, y, theta = unicycle_step_xy(x, y, theta, v, omega, h)
            pose = (qb1 + speed[0] * h, qb2 + speed[1] * h, x, y, theta, phi_r + speed[2] * h, phi_l + speed[3] * h)
            return (pose, tuple(speed), tuple(integral), tuple(excess)), None

        carry = (pose, tuple(speed), tuple(integral), excess)
        (pose, speed, integral, excess), _ = jax.lax.scan(substep, carry, None, length=self.substeps)
        qb1, qb2, x, y, theta, phi_r, phi_l = pose
        q = jnp.stack([qb1, qb2, x, y, theta, phi_r, phi_l])
        speed = jnp.stack(speed)
        saturated = jnp.max(jnp.stack(excess)) > 0.0
        return PlantState(q, speed, jnp.stack(integral)), PlantOutput(actuators_to_u(robot, speed), saturated)
