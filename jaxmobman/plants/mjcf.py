"""The MJCF of :class:`~jaxmobman.model.robot.Robot`: the one physical model both engines step (see
:mod:`jaxmobman.plants.physical` for the model's description)."""

from __future__ import annotations

import numpy as np

from jaxmobman.model.robot import Robot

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
