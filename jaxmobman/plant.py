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
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman.robot import Robot


class PlantState(NamedTuple):
    """State of a plant; every plant exposes the configuration as ``q``."""

    q: jax.Array  # (7,) configuration [qb1, qb2, x, y, theta, phi_r, phi_l]
    speed: jax.Array  # (4,) actuator speeds [qb1_dot, qb2_dot, phi_r_dot, phi_l_dot] [rad/s]
    integral: jax.Array  # (4,) PI integrators [rad]


class PlantOutput(NamedTuple):
    """What a plant step reports besides its new state."""

    u_applied: jax.Array  # (4,) [qb1_dot, qb2_dot, v, omega] realised at the end of the step
    saturated: jax.Array  # () bool, an actuator hit its torque (peak acceleration) limit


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
    half = 0.5 * omega * h
    chord = v * h * jnp.sinc(half / jnp.pi)  # sin(half)/half, smooth at 0
    mid = pose[2] + half
    return jnp.stack([pose[0] + chord * jnp.cos(mid), pose[1] + chord * jnp.sin(mid), pose[2] + omega * h])


@dataclasses.dataclass(frozen=True)
class KinematicPlant:
    """Kinematic tier: PI-controlled first-order motors and exact nonholonomic integration.

    Attributes (static configuration; a change recompiles):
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
        """Hold the command ``u`` (4,) for one control period ``dt`` [s] (zero-order hold)."""
        h = dt / self.substeps
        decay = math.exp(-h / self.motor_tau)
        rated_speed, rated_accel = actuator_ratings(robot)
        ref = u_to_actuators(robot, u)
        c_max = self.drive_headroom * rated_speed
        z_max = 0.5 * rated_speed / self.ki if self.ki > 0 else jnp.zeros_like(rated_speed)
        dw_max = self.accel_headroom * rated_accel * h
        q, speed, integral = state
        saturated = jnp.zeros((), bool)
        for _ in range(self.substeps):
            error = ref - speed
            integral = jnp.clip(integral + error * h, -z_max, z_max)
            command = jnp.clip(ref + self.kp * error + self.ki * integral, -c_max, c_max)
            target = command + (speed - command) * decay
            change = target - speed
            saturated = saturated | jnp.any(jnp.abs(change) > dw_max)
            speed = speed + jnp.clip(change, -dw_max, dw_max)
            u_now = actuators_to_u(robot, speed)
            pose = unicycle_step(q[2:5], u_now[2], u_now[3], h)
            q = jnp.concatenate([q[0:2] + speed[0:2] * h, pose, q[5:7] + speed[2:4] * h])
        return PlantState(q, speed, integral), PlantOutput(actuators_to_u(robot, speed), saturated)
