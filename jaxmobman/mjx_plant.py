r"""The dynamics tier: the robot as a physical model, stepped by MJX or by C MuJoCo, under the same controller.

One MJCF, generated from :class:`~jaxmobman.robot.Robot` (:func:`robot_mjcf`), serves both engines,
and both plants have the kinematic plant's ``init(robot, q0)`` / ``step(robot, state, u, dt)``
signature, so :func:`jaxmobman.closed_loop.rollout`, the sweeps and the metrics run on them unchanged:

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

import collections
import dataclasses
import json
import math
import os
import queue
from functools import cached_property
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.plant import PlantOutput, u_to_actuators
from jaxmobman.robot import Robot

CHASSIS_MASS = 20.0  # [kg]
WHEEL_MASS = 2.0  # [kg] each
CASTER_MASS = 0.1  # [kg] each
LINK_MASSES = (2.0, 1.0)  # [kg]
WHEEL_WIDTH = 0.04  # [m]
CASTER_RADIUS = 0.03  # [m]
CHASSIS_HEIGHT = 0.12  # [m]
#: MJCF actuator (and hinge) names, in the order of :func:`~jaxmobman.plant.u_to_actuators`.
ACTUATORS = ("qb1", "qb2", "wheel_r", "wheel_l")
WHEELS = ("cylinder", "sphere")
#: Relative slack under a torque limit at which an actuator counts as saturated.
SATURATION_SLACK = 1e-4


def actuator_inertias(robot: Robot) -> np.ndarray:
    """Inertia [kg m^2] each actuator ``[qb1, qb2, wheel_r, wheel_l]`` drives (slender-rod estimate).

    - qb1: both links about the first joint with the arm stretched (its largest value),
      ``m1 l1^2/3 + m2 (l1^2 + l1 l2 + l2^2/3)``;
    - qb2: the second link about its joint, ``m2 l2^2/3``;
    - each wheel: its own axle inertia ``m_w r^2/2`` plus half the robot's mass at the rim,
      ``(M/2) r^2`` (the platform accelerating straight ahead).
    """
    l1, l2 = (float(x) for x in np.asarray(robot.link_lengths))
    r = float(robot.wheel_radius)
    m1, m2 = LINK_MASSES
    total = CHASSIS_MASS + 2 * WHEEL_MASS + 2 * CASTER_MASS + m1 + m2
    wheel = WHEEL_MASS * r**2 / 2 + total / 2 * r**2
    return np.array([m1 * l1**2 / 3 + m2 * (l1**2 + l1 * l2 + l2**2 / 3), m2 * l2**2 / 3, wheel, wheel])


def servo_settings(
    robot: Robot, servo_tau: float = 0.02, torque_headroom: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity-servo gains ``kv`` [N m s/rad] and torque limits [N m] of the four actuators.

    ``kv = J / servo_tau`` (servo time constant ``servo_tau`` [s]) and
    ``limit = torque_headroom * J * rated acceleration`` (:func:`actuator_inertias`,
    :func:`~jaxmobman.plant.actuator_ratings`).
    """
    inertia = actuator_inertias(robot)
    r, b = float(robot.wheel_radius), float(robot.half_track)
    u_dot_max = np.asarray(robot.u_dot_max, float)
    wheel_accel = (u_dot_max[2] + b * u_dot_max[3]) / r  # as plant.actuator_ratings, in NumPy
    accel = np.array([u_dot_max[0], u_dot_max[1], wheel_accel, wheel_accel])
    return inertia / servo_tau, torque_headroom * inertia * accel


def robot_mjcf(
    robot: Robot | None = None,
    timestep: float = 0.005,
    kv: tuple[float, ...] | None = None,
    torque_limits: tuple[float, ...] | None = None,
    wheel: str = "cylinder",
    sensors: bool = False,
    iterations: int | None = None,
    ls_iterations: int | None = None,
) -> str:
    """The MJCF (XML string) of ``robot``.

    Args:
      robot: geometry and limits (defaults when None).
      timestep: [s] physics step.
      kv: velocity-servo gains [N m s/rad] of ``qb1, qb2, wheel_r, wheel_l``; None for
        :func:`servo_settings`.
      torque_limits: [N m] the four actuators' force ranges; None for :func:`servo_settings`.
      wheel: ``"cylinder"`` or ``"sphere"`` wheels.
      sensors: add an ``actuatorfrc`` sensor per actuator (the C plant reads forces from them).
      iterations, ls_iterations: solver (line-search) iterations; None for MuJoCo's defaults.

    Raises:
      ValueError: for a non-positive timestep, gain or limit, or an unknown wheel, naming it.
    """
    robot = Robot() if robot is None else robot
    default_kv, default_limits = servo_settings(robot)
    kv = tuple(default_kv) if kv is None else tuple(kv)
    torque_limits = tuple(default_limits) if torque_limits is None else tuple(torque_limits)
    if not timestep > 0:
        raise ValueError(f"robot_mjcf: timestep = {timestep!r}: expected > 0 [s]")
    if len(kv) != 4 or not all(k > 0 for k in kv):
        raise ValueError(f"robot_mjcf: kv = {kv!r}: expected four gains > 0")
    if len(torque_limits) != 4 or not all(t > 0 for t in torque_limits):
        raise ValueError(f"robot_mjcf: torque_limits = {torque_limits!r}: expected four limits > 0 [N m]")
    if wheel not in WHEELS:
        raise ValueError(f"robot_mjcf: wheel = {wheel!r}: expected one of {WHEELS}")
    for name, value in (("iterations", iterations), ("ls_iterations", ls_iterations)):
        if value is not None and not (isinstance(value, int) and value >= 1):
            raise ValueError(f"robot_mjcf: {name} = {value!r}: expected an integer >= 1 or None")
    r = float(robot.wheel_radius)
    b = float(robot.half_track)
    rad = float(robot.platform_radius)
    l1, l2 = (float(x) for x in np.asarray(robot.link_lengths))
    mx, my = (float(x) for x in np.asarray(robot.arm_mount))
    lim = np.asarray(robot.joint_limits, float)
    h = CHASSIS_HEIGHT
    caster_x = 0.75 * rad
    caster_z = CASTER_RADIUS - r  # caster bottoms touch the floor with the chassis at axle height
    arm_z = 0.5 * h + 0.05
    solver = "".join(
        f' {k}="{v}"' for k, v in (("iterations", iterations), ("ls_iterations", ls_iterations)) if v is not None
    )
    if wheel == "cylinder":
        wheel_geom = f'type="cylinder" size="{r} {WHEEL_WIDTH / 2}" euler="1.5707963 0 0"'
    else:
        wheel_geom = f'type="sphere" size="{r}"'
    actuators = "\n".join(
        f'    <velocity name="{n}" joint="{n}" kv="{k}" forcerange="{-t} {t}"/>'
        for n, k, t in zip(ACTUATORS, kv, torque_limits)
    )
    sensor = ""
    if sensors:
        sensor = "  <sensor>\n" + "\n".join(f'    <actuatorfrc actuator="{n}"/>' for n in ACTUATORS) + "\n  </sensor>\n"
    return f"""<mujoco model="jaxmobman">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast"{solver}/>
  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="0"/>
    <body name="chassis" pos="0 0 {r}">
      <freejoint name="base"/>
      <geom name="chassis" type="cylinder" size="{rad} {h / 2}" pos="0 0 {h / 2}" mass="{CHASSIS_MASS}"
            rgba="0.8 0.3 0.3 0.6"/>
      <geom name="caster_front" type="sphere" size="{CASTER_RADIUS}" pos="{caster_x} 0 {caster_z}" mass="{CASTER_MASS}"
            conaffinity="1" condim="1" priority="1" friction="0 0 0"/>
      <geom name="caster_back" type="sphere" size="{CASTER_RADIUS}" pos="{-caster_x} 0 {caster_z}" mass="{CASTER_MASS}"
            conaffinity="1" condim="1" priority="1" friction="0 0 0"/>
      <body name="wheel_r" pos="0 {-b} 0">
        <joint name="wheel_r" type="hinge" axis="0 1 0"/>
        <geom name="wheel_r" {wheel_geom} mass="{WHEEL_MASS}" conaffinity="1" condim="3" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="wheel_l" pos="0 {b} 0">
        <joint name="wheel_l" type="hinge" axis="0 1 0"/>
        <geom name="wheel_l" {wheel_geom} mass="{WHEEL_MASS}" conaffinity="1" condim="3" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="link1" pos="{mx} {my} {arm_z}">
        <joint name="qb1" type="hinge" axis="0 0 1" range="{lim[0, 0]} {lim[0, 1]}" limited="false"/>
        <geom type="capsule" fromto="0 0 0 {l1} 0 0" size="0.03" mass="{LINK_MASSES[0]}" rgba="0.3 0.3 0.8 1"/>
        <body name="link2" pos="{l1} 0 0.02">
          <joint name="qb2" type="hinge" axis="0 0 1" range="{lim[1, 0]} {lim[1, 1]}" limited="false"/>
          <geom type="capsule" fromto="0 0 0 {l2} 0 0" size="0.025" mass="{LINK_MASSES[1]}" rgba="0.3 0.5 0.9 1"/>
          <site name="end_effector" pos="{l2} 0 0" size="0.02"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
{sensor}</mujoco>
"""


# --------------------------------------------------------------------------------------------------
# State and read-back, shared by both plants
# --------------------------------------------------------------------------------------------------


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


def _mjx():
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
class _PhysicalPlant:
    """What the MJX and the C MuJoCo plants share: configuration, model, init and read-back.

    Attributes (static; a change recompiles, and two plants with equal settings share programs):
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


@dataclasses.dataclass(frozen=True)
class MJXPlant(_PhysicalPlant):
    """Dynamics tier on MJX: the physics substeps of a control period run in a ``lax.scan``.

    Jittable, vmappable and differentiable (gradients flow through the physics into the gains; see
    the README on which gradients are useful). On CPU keep at most 512 scenarios per device and
    call (MJX stalled at 768 and more in one call on this machine); the sweep caps its chunks so.
    """

    name: str = "mjx"

    def __post_init__(self):
        super().__post_init__()
        _ = self.mjx_model  # put the model now, outside any trace

    @cached_property
    def mjx_model(self):
        """The MJX model (``mjx.Model``)."""
        mjx = _mjx()

        with jax.numpy_rank_promotion("allow"):
            return mjx.put_model(self.mj_model)

    def step(self, robot: Robot, state: PhysicsState, u: jax.Array, dt: float) -> tuple[PhysicsState, PlantOutput]:
        """Hold the servo references of ``u`` (4,) for one control period ``dt`` [s]."""
        mjx = _mjx()

        n = self.substeps(dt)
        model = self.mjx_model
        limits = jnp.asarray(self.torque_limits, state.qpos.dtype)
        with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit rank promotion
            data = mjx.make_data(model)
            cast = lambda x, like: x.astype(like.dtype)  # noqa: E731
            data = data.replace(
                qpos=cast(state.qpos, data.qpos),
                qvel=cast(state.qvel, data.qvel),
                qacc_warmstart=cast(state.warmstart, data.qacc_warmstart),
                ctrl=cast(u_to_actuators(robot, u), data.ctrl),
            )

            def substep(carry, _):
                data, ratio = carry
                data = mjx.step(model, data)
                ratio = jnp.maximum(ratio, jnp.max(jnp.abs(data.actuator_force) / limits))
                return (data, ratio), None

            (data, ratio), _ = jax.lax.scan(substep, (data, jnp.zeros((), limits.dtype)), None, length=n)
        dtype = state.qpos.dtype
        return self._finish(
            state, data.qpos.astype(dtype), data.qvel.astype(dtype), data.qacc_warmstart.astype(dtype), ratio
        )


@dataclasses.dataclass(frozen=True)
class MujocoPlant(_PhysicalPlant):
    """Dynamics tier on C MuJoCo: ``mujoco.rollout`` advances the whole batch one control period
    per call, from a ``jax.pure_callback`` in the rollout's scan.

    Under ``vmap`` the callback receives every scenario of the batch at once and rolls them out on
    ``threads`` threads (None: every core of this process). Run it on one JAX device (the sweep
    does): callbacks from several devices' programs would take turns on the GIL. The controller
    stays jitted JAX; the physics runs in float64. Not differentiable.
    """

    threads: int | None = None
    name: str = "mujoco"
    _force_sensors: ClassVar[bool] = True

    def __post_init__(self):
        super().__post_init__()
        if self.threads is not None and not (isinstance(self.threads, int) and self.threads >= 1):
            raise ValueError(f"MujocoPlant.threads = {self.threads!r}: expected an integer >= 1 or None")

    @cached_property
    def _runners(self) -> dict[int, queue.SimpleQueue]:
        """Idle ``(mujoco.rollout.Rollout, [MjData])`` pairs; a callback takes one and puts it back.

        (Not thread-local storage: XLA calls back from its own worker threads, whose Python thread
        state, and any thread-local object with it, is torn down after every call.)
        """
        return collections.defaultdict(queue.SimpleQueue)

    @cached_property
    def _state_layout(self) -> tuple[int, int, int]:
        """Size of a FULLPHYSICS state and the offsets of qpos and qvel in it (checked on markers)."""
        import mujoco

        m = self.mj_model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        d = mujoco.MjData(m)
        d.qpos[:] = 1000 + np.arange(m.nq)
        d.qvel[:] = 2000 + np.arange(m.nv)
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        p = int(np.flatnonzero(state == 1000)[0])
        v = int(np.flatnonzero(state == 2000)[0])
        assert np.array_equal(state[p : p + m.nq], d.qpos) and np.array_equal(state[v : v + m.nv], d.qvel)
        return state.size, p, v

    def _threads(self, batch: int) -> int:
        """Worker threads for a batch (0: on the calling thread, for a single robot)."""
        if batch <= 1:
            return 0
        if self.threads is not None:
            return self.threads
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def _new_runner(self, threads: int):
        import mujoco
        from mujoco import rollout

        data = [mujoco.MjData(self.mj_model) for _ in range(max(threads, 1))]
        return rollout.Rollout(nthread=threads), data

    def _host_step(self, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, n: int):
        """Advance every scenario ``n`` physics steps (leading axes are the batch)."""
        m = self.mj_model
        batch = qpos.shape[:-1]
        qpos, qvel, ctrl = (np.array(x) for x in (qpos, qvel, ctrl))  # host copies
        qpos2 = np.asarray(qpos, np.float64).reshape(-1, m.nq)
        qvel2 = np.asarray(qvel, np.float64).reshape(-1, m.nv)
        size, p, v = self._state_layout
        initial = np.zeros((qpos2.shape[0], size))
        initial[:, p : p + m.nq] = qpos2
        initial[:, v : v + m.nv] = qvel2
        control = np.repeat(np.asarray(ctrl, np.float64).reshape(-1, 1, m.nu), n, axis=1)
        threads = self._threads(initial.shape[0])
        idle = self._runners[threads]
        try:
            runner, data = idle.get_nowait()
        except queue.Empty:
            runner, data = self._new_runner(threads)
        try:
            states, forces = runner.rollout(m, data, initial, control, nstep=n)
        finally:
            idle.put((runner, data))
        last = states[:, -1]
        ratio = np.max(np.abs(forces) / self.torque_limits[None, None], axis=(1, 2))
        return (
            last[:, p : p + m.nq].reshape(*batch, m.nq).astype(qpos.dtype),
            last[:, v : v + m.nv].reshape(*batch, m.nv).astype(qpos.dtype),
            ratio.reshape(batch).astype(qpos.dtype),
        )

    def step(self, robot: Robot, state: PhysicsState, u: jax.Array, dt: float) -> tuple[PhysicsState, PlantOutput]:
        """Hold the servo references of ``u`` (4,) for one control period ``dt`` [s] (C MuJoCo)."""
        n = self.substeps(dt)
        ctrl = u_to_actuators(robot, u).astype(state.qpos.dtype)
        shapes = (
            jax.ShapeDtypeStruct(state.qpos.shape, state.qpos.dtype),
            jax.ShapeDtypeStruct(state.qvel.shape, state.qvel.dtype),
            jax.ShapeDtypeStruct((), state.qpos.dtype),
        )
        qpos, qvel, ratio = jax.pure_callback(
            lambda a, b, c: self._host_step(a, b, c, n),
            shapes,
            state.qpos,
            state.qvel,
            ctrl,
            vmap_method="broadcast_all",
        )
        return self._finish(state, qpos, qvel, state.warmstart, ratio)


def make_physical_plant(tier: str, robot: Robot | None = None, **settings: Any) -> MJXPlant | MujocoPlant:
    """The plant of ``tier`` (``"mjx"`` or ``"mujoco"``) for ``robot``."""
    if tier == "mjx":
        return MJXPlant(robot=robot, **settings)
    if tier == "mujoco":
        return MujocoPlant(robot=robot, **settings)
    raise ValueError(f"tier = {tier!r}: expected 'mjx' or 'mujoco'")
