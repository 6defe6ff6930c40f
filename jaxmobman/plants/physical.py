r"""The dynamics tier: the robot as a physical model, stepped by MJX or by C MuJoCo, under the same controller.

One MJCF, generated from :class:`~jaxmobman.model.robot.Robot` (:func:`robot_mjcf`), serves both engines,
and both plants have the kinematic plant's ``init(robot, q0)`` / ``step(robot, state, u, dt)``
signature, so :func:`jaxmobman.sim.rollout.rollout`, the sweeps and the metrics run on them unchanged:

- :class:`MJXPlant` steps the model with ``mujoco.mjx`` inside the rollout's ``lax.scan`` (physics
  substeps in an inner scan): jittable, vmappable and differentiable end to end.
- :class:`MujocoPlant` steps the same model with C MuJoCo (``mujoco.rollout``, on every core) from
  a ``jax.pure_callback``: the JAX controller computes ``u`` for the whole batch at each control
  period, the callback advances every scenario's physics by one period. Faster on CPU; not
  differentiable (a callback has no derivative).

**The model** (every length from :class:`Robot`; masses are this module's constants):

- a **chassis** on a free joint: a cylinder of ``platform_radius``, :data:`CHASSIS_MASS`, its
  centre O_p at axle height; two frictionless **casters** (spheres front and back, ``priority="1"``
  so that their ``condim="1"`` wins over the floor's) keep it level;
- two **driven wheels**, cylinders (or spheres, ``wheel="sphere"``) of ``wheel_radius`` and
  :data:`WHEEL_MASS` on hinges along the axle at ``+-half_track``, rolling on the floor through
  friction (``mu = 1``);
- the **arm**: two hinges about the vertical at ``arm_mount`` on top of the chassis, capsule links
  of ``link_lengths`` and :data:`LINK_MASSES`, no contacts (the arm passes over the low obstacles,
  which stay points for the controller and are not simulated); a site ``end_effector`` at the tip;
- **velocity servos** standing for the low-level loops, ``force = kv (omega_ref - omega)``, one per
  actuator ``[qb1, qb2, wheel_r, wheel_l]``. Each gain is ``kv = J / servo_tau`` with ``J`` the
  inertia the actuator drives (:func:`actuator_inertias`), so every servo has the kinematic tier's
  motor time constant; each torque limit is ``torque_headroom * J * rated acceleration``, so an
  actuator saturates when asked for more than ``torque_headroom`` times its rated acceleration
  (the kinematic tier's ``accel_headroom``). Only wheel-floor and caster-floor contacts exist
  (every other pair is filtered by ``contype``/``conaffinity``, so MJX allocates no slots for them);
- ``implicitfast`` integration (explicit Euler blew up with stiff velocity servos).

**State and read-back.** A plant state carries ``q`` (7,) as the controller reads it, and the
physics state ``qpos`` (11,), ``qvel`` (10,) and the solver's warm start. After each control period
``q = [qb1, qb2, x, y, theta, phi_r, phi_l]`` is read from ``qpos`` with the heading unwrapped
(continuous across +-pi, like the kinematic tier's), and ``u_applied = [qb1_dot, qb2_dot, v,
omega]`` from the chassis' actual motion (so wheel slip shows in it). ``saturated`` is set when an
actuator's force reached its torque limit during the period. A period whose physics diverged
(non-finite state; seen only with ``iterations=1``) keeps the last finite state, at rest, and
counts as saturated, so the controller never reads NaN.

**Precision.** The physics state travels in the rollout's dtype (float32 unless x64 is on); the C
plant steps in float64 between control periods.
"""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cached_property
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.model.robot import Robot
from jaxmobman.plants.mjcf import ACTUATORS, SATURATION_SLACK, WHEELS, robot_mjcf, servo_settings
from jaxmobman.plants.protocol import PlantOutput


class PhysicsState(NamedTuple):
    """State of a dynamics-tier plant."""

    q: jax.Array  # (7,) configuration [qb1, qb2, x, y, theta, phi_r, phi_l] as the controller reads it
    qpos: jax.Array  # (nq,) MuJoCo positions (free joint: x, y, z, quaternion w x y z; then hinges)
    qvel: jax.Array  # (nv,) MuJoCo velocities
    warmstart: jax.Array  # (nv,) constraint solver warm start (MJX; zeros for the C plant)


class _Layout(NamedTuple):
    """Where q's coordinates live in qpos / qvel (from the compiled model's joint addresses)."""

    base_qpos: int
    base_dof: int
    hinge_qpos: tuple[int, int, int, int]  # qb1, qb2, wheel_r, wheel_l
    hinge_dof: tuple[int, int, int, int]

    @staticmethod
    def of(model) -> _Layout:
        import mujoco

        def joint(name):
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            return int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])

        base = joint("base")
        hinges = [joint(n) for n in ACTUATORS]
        return _Layout(base[0], base[1], tuple(h[0] for h in hinges), tuple(h[1] for h in hinges))


def import_mjx():
    """``mujoco.mjx``, imported without its notice that the optional Warp backend is missing
    (MJX prints it to stdout; jaxmobman uses MJX's JAX implementation)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


def _wrap(angle):
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _read_q(layout: _Layout, qpos: jax.Array, theta_prev: jax.Array) -> jax.Array:
    """q (7,) from qpos, with the heading unwrapped next to ``theta_prev``."""
    b = layout.base_qpos
    w, qx, qy, qz = qpos[b + 3], qpos[b + 4], qpos[b + 5], qpos[b + 6]
    yaw = jnp.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    theta = theta_prev + _wrap(yaw - theta_prev)
    a1, a2, wr, wl = layout.hinge_qpos
    return jnp.stack([qpos[a1], qpos[a2], qpos[b], qpos[b + 1], theta, qpos[wr], qpos[wl]])


def _read_u(layout: _Layout, qvel: jax.Array, theta: jax.Array) -> jax.Array:
    """``[qb1_dot, qb2_dot, v, omega]`` of the actual motion (free-joint qvel: world linear, local angular)."""
    d = layout.base_dof
    v = qvel[d] * jnp.cos(theta) + qvel[d + 1] * jnp.sin(theta)
    a1, a2, _, _ = layout.hinge_dof
    return jnp.stack([qvel[a1], qvel[a2], v, qvel[d + 5]])


def _qpos_of(layout: _Layout, nq: int, robot_r: float, q: jax.Array) -> jax.Array:
    """qpos (nq,) of configuration ``q`` (7,): chassis at axle height, level, heading theta."""
    b = layout.base_qpos
    qpos = jnp.zeros((nq,), q.dtype)
    half = 0.5 * q[4]
    qpos = qpos.at[b : b + 7].set(
        jnp.stack([q[2], q[3], jnp.asarray(robot_r, q.dtype), jnp.cos(half), 0.0 * half, 0.0 * half, jnp.sin(half)])
    )
    a1, a2, wr, wl = layout.hinge_qpos
    return qpos.at[jnp.array([a1, a2, wr, wl])].set(jnp.stack([q[0], q[1], q[5], q[6]]))


@dataclasses.dataclass(frozen=True)
class PhysicalPlantBase:
    """What the MJX and the C MuJoCo plants share: configuration, model, init and read-back.

    Every attribute is static: a change recompiles, and two plants with equal settings share programs.

    Attributes:
      robot: the geometry the model is built from (defaults when None). Pass the same robot to
        ``step``: the plant's physics use this one.
      timestep: [s] physics step; the control period must be a whole number of them.
      wheel: ``"cylinder"`` or ``"sphere"`` wheels.
      servo_tau: [s] time constant of the velocity servos (sets ``kv``, :func:`servo_settings`).
      torque_headroom: torque limits as a multiple of the torque for rated acceleration.
      iterations, ls_iterations: constraint solver (line-search) iterations; None for MuJoCo's.
    """

    robot: Robot | None = dataclasses.field(default=None, compare=False, hash=False)
    timestep: float = 0.005
    wheel: str = "cylinder"
    servo_tau: float = 0.02
    torque_headroom: float = 2.0
    iterations: int | None = None
    ls_iterations: int | None = None
    robot_key: str = dataclasses.field(default="", init=False)
    #: whether the model carries an ``actuatorfrc`` sensor per actuator (the C plant reads forces there)
    _force_sensors: ClassVar[bool] = False

    def __post_init__(self):
        robot = Robot() if self.robot is None else self.robot
        object.__setattr__(self, "robot", robot)
        object.__setattr__(self, "robot_key", json.dumps(robot.to_dict(), sort_keys=True))
        name = type(self).__name__
        for field in ("timestep", "servo_tau", "torque_headroom"):
            value = getattr(self, field)
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}.{field} = {value!r}: expected a finite number > 0")
        if self.wheel not in WHEELS:
            raise ValueError(f"{name}.wheel = {self.wheel!r}: expected one of {WHEELS}")
        for field in ("iterations", "ls_iterations"):
            value = getattr(self, field)
            if value is not None and not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name}.{field} = {value!r}: expected an integer >= 1 or None")
        _ = self.mj_model  # build (and check) the model now, outside any trace

    # The MjModel and everything derived from it are built on first use (not compared or hashed).
    def mjcf(self, sensors: bool = False) -> str:
        """The MJCF this plant steps."""
        kv, limits = servo_settings(self.robot, self.servo_tau, self.torque_headroom)
        return robot_mjcf(
            self.robot,
            self.timestep,
            kv=tuple(kv),
            torque_limits=tuple(limits),
            wheel=self.wheel,
            sensors=sensors,
            iterations=self.iterations,
            ls_iterations=self.ls_iterations,
        )

    @cached_property
    def mj_model(self):
        """The compiled C MuJoCo model (``mujoco.MjModel``)."""
        import mujoco

        return mujoco.MjModel.from_xml_string(self.mjcf(sensors=self._force_sensors))

    @cached_property
    def _layout(self) -> _Layout:
        return _Layout.of(self.mj_model)

    @cached_property
    def torque_limits(self) -> np.ndarray:
        """(4,) [N m] the actuators' torque limits."""
        return np.asarray(self.mj_model.actuator_forcerange[:, 1], float)

    def substeps(self, dt: float) -> int:
        """Physics steps per control period ``dt``."""
        n = round(dt / self.timestep)
        if n < 1 or abs(n * self.timestep - dt) > 1e-9 * max(dt, 1.0):
            raise ValueError(
                f"{type(self).__name__}: control period dt = {dt!r} is not a whole number of "
                f"physics steps (timestep = {self.timestep!r})"
            )
        return n

    def init(self, robot: Robot, q0: jax.Array) -> PhysicsState:
        """At rest in configuration ``q0`` (7,), chassis level at axle height."""
        del robot
        m = self.mj_model
        qpos = _qpos_of(self._layout, m.nq, float(self.robot.wheel_radius), q0)
        zeros = jnp.zeros((m.nv,), q0.dtype)
        return PhysicsState(q=q0, qpos=qpos, qvel=zeros, warmstart=zeros)

    def _finish(self, state: PhysicsState, qpos, qvel, warmstart, force_ratio) -> tuple[PhysicsState, PlantOutput]:
        # A physics step that diverged (seen only with a one-iteration solver) must not hand NaN to
        # the controller: the plant keeps its last finite state, at rest, and reports saturation.
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)) & jnp.all(jnp.isfinite(warmstart))
        qpos = jnp.where(finite, qpos, state.qpos)
        qvel = jnp.where(finite, qvel, jnp.zeros_like(qvel))
        warmstart = jnp.where(finite, warmstart, jnp.zeros_like(warmstart))
        q = _read_q(self._layout, qpos, state.q[4])
        u_applied = _read_u(self._layout, qvel, q[4])
        saturated = (force_ratio >= 1.0 - SATURATION_SLACK) | ~finite
        return PhysicsState(q, qpos, qvel, warmstart), PlantOutput(u_applied, saturated)
