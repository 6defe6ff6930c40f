"""The physical model of the robot for the dynamics tier (MuJoCo / MJX), generated from :class:`Robot`.

This module holds the first piece of the dynamics tier: the MJCF that both MuJoCo engines step.
The MJX plant and the C MuJoCo plant (same ``init``/``step`` signature as the kinematic plant)
are not written yet; ``jaxmobman sweep --tier mjx|mujoco`` says so.

The model (one geometry for both tiers, every number from :class:`Robot` except the masses):

- a **chassis** on a free joint: a cylinder of ``platform_radius`` and 20 kg, its centre O_p at
  axle height; two frictionless **casters** (spheres, front and back, ``priority="1"`` so their
  ``condim="1"`` wins over the floor's, see ``PERF_NOTES``) keep it level;
- two **driven wheels**: cylinders of ``wheel_radius`` (2 kg each, 4 cm wide) on hinges along the
  axle at ``+-half_track``, rolling on the floor through friction (cylinder-plane contacts work in
  MJX);
- the **arm** on two hinges about the vertical at ``arm_mount`` on top of the chassis, links of
  ``link_lengths`` (2 kg and 1 kg capsules) with no contacts (the arm passes over the obstacles);
  a site ``end_effector`` at the tip;
- **velocity actuators** standing for the low-level loops, one per joint (``kv`` per actuator),
  with torque limits ``2 kv`` times the rated speed (a servo saturates beyond twice the rated
  speed error); only wheel-floor and caster-floor contacts exist (every other pair is filtered
  by ``contype``/``conaffinity``);
- ``implicitfast`` integration (explicit Euler blew up with stiff velocity actuators).
"""

from __future__ import annotations

import numpy as np

from jaxmobman.robot import Robot

#: Joint names in the order of q (the free joint stands for x, y, theta).
JOINTS = ("qb1", "qb2", "wheel_r", "wheel_l")
CHASSIS_MASS = 20.0  # [kg]
WHEEL_MASS = 2.0  # [kg] each
LINK_MASSES = (2.0, 1.0)  # [kg]
WHEEL_WIDTH = 0.04  # [m]
CASTER_RADIUS = 0.03  # [m]


def robot_mjcf(
    robot: Robot | None = None, timestep: float = 0.002, kv: tuple[float, ...] = (20.0, 10.0, 4.0, 4.0)
) -> str:
    """The MJCF (XML string) of ``robot``.

    Args:
      robot: geometry and limits (defaults when None).
      timestep: [s] physics step.
      kv: velocity-servo gains [N m s/rad] of the actuators ``qb1, qb2, wheel_r, wheel_l``.

    Raises:
      ValueError: for a non-positive timestep or gain, naming it.
    """
    robot = Robot() if robot is None else robot
    if not timestep > 0:
        raise ValueError(f"robot_mjcf: timestep = {timestep!r}: expected > 0 [s]")
    if len(kv) != 4 or not all(k > 0 for k in kv):
        raise ValueError(f"robot_mjcf: kv = {kv!r}: expected four gains > 0")
    r = float(robot.wheel_radius)
    b = float(robot.half_track)
    rad = float(robot.platform_radius)
    l1, l2 = (float(x) for x in np.asarray(robot.link_lengths))
    mx, my = (float(x) for x in np.asarray(robot.arm_mount))
    lim = np.asarray(robot.joint_limits, float)
    u_max = np.asarray(robot.u_max, float)
    chassis_h = 0.12
    caster_x = 0.75 * rad
    caster_z = CASTER_RADIUS - r  # caster bottoms touch the floor with the chassis at axle height
    arm_z = 0.5 * chassis_h + 0.05
    wheel_speed = (u_max[2] + b * u_max[3]) / r
    speeds = (u_max[0], u_max[1], wheel_speed, wheel_speed)
    # Torque limits: enough for a velocity servo to follow at its gain up to twice the rated speed error.
    torques = [2.0 * k * s for k, s in zip(kv, speeds)]
    return f"""<mujoco model="jaxmobman">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast"/>
  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="0"/>
    <body name="chassis" pos="0 0 {r}">
      <freejoint name="base"/>
      <geom name="chassis" type="cylinder" size="{rad} {chassis_h / 2}" pos="0 0 {chassis_h / 2}" mass="{CHASSIS_MASS}"
            rgba="0.8 0.3 0.3 0.6"/>
      <geom name="caster_front" type="sphere" size="{CASTER_RADIUS}" pos="{caster_x} 0 {caster_z}" mass="0.1"
            conaffinity="1" condim="1" priority="1" friction="0 0 0"/>
      <geom name="caster_back" type="sphere" size="{CASTER_RADIUS}" pos="{-caster_x} 0 {caster_z}" mass="0.1"
            conaffinity="1" condim="1" priority="1" friction="0 0 0"/>
      <body name="wheel_r" pos="0 {-b} 0">
        <joint name="wheel_r" type="hinge" axis="0 1 0"/>
        <geom name="wheel_r" type="cylinder" size="{r} {WHEEL_WIDTH / 2}" euler="1.5707963 0 0" mass="{WHEEL_MASS}"
              conaffinity="1" condim="3" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="wheel_l" pos="0 {b} 0">
        <joint name="wheel_l" type="hinge" axis="0 1 0"/>
        <geom name="wheel_l" type="cylinder" size="{r} {WHEEL_WIDTH / 2}" euler="1.5707963 0 0" mass="{WHEEL_MASS}"
              conaffinity="1" condim="3" rgba="0.2 0.2 0.2 1"/>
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
    <velocity name="qb1" joint="qb1" kv="{kv[0]}" forcerange="{-torques[0]} {torques[0]}"/>
    <velocity name="qb2" joint="qb2" kv="{kv[1]}" forcerange="{-torques[1]} {torques[1]}"/>
    <velocity name="wheel_r" joint="wheel_r" kv="{kv[2]}" forcerange="{-torques[2]} {torques[2]}"/>
    <velocity name="wheel_l" joint="wheel_l" kv="{kv[3]}" forcerange="{-torques[3]} {torques[3]}"/>
  </actuator>
</mujoco>
"""
