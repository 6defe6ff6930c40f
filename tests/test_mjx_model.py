"""The MJCF of the dynamics tier: compiles in C MuJoCo and MJX, steps alike in both, drives like the robot."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jaxmobman as jm
from jaxmobman.plants.mjcf import robot_mjcf


def _yaw(quat):
    w, x, y, z = quat
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _drive(model, ctrl, seconds):
    data = mujoco.MjData(model)
    data.ctrl[:] = ctrl
    heading, previous = 0.0, 0.0
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
        yaw = _yaw(data.qpos[3:7])
        heading += (yaw - previous + np.pi) % (2 * np.pi) - np.pi  # unwrapped
        previous = yaw
    return data, heading


def test_model_compiles_from_the_robot_geometry():
    robot = jm.Robot(link_lengths=(0.6, 0.3), half_track=0.3)
    model = mujoco.MjModel.from_xml_string(robot_mjcf(robot))
    assert (model.nq, model.nv, model.nu) == (11, 10, 4)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # The end-effector site sits at the kinematic tier's end-effector for the same configuration.
    q = np.zeros(7)
    expected = np.asarray(jm.end_effector(robot, q))
    np.testing.assert_allclose(data.site("end_effector").xpos[:2], expected, atol=1e-6)
    with pytest.raises(ValueError, match="timestep"):
        robot_mjcf(robot, timestep=0.0)


def test_equal_wheel_commands_drive_straight_and_opposite_ones_turn_in_place():
    robot = jm.Robot()
    model = mujoco.MjModel.from_xml_string(robot_mjcf(robot))
    r, b = float(robot.wheel_radius), float(robot.half_track)
    data, heading = _drive(model, [0, 0, 5.0, 5.0], 2.0)
    assert data.qpos[0] == pytest.approx(5.0 * r * 2.0, rel=0.05)  # kinematic tier: v = r (wr + wl) / 2
    assert abs(data.qpos[1]) < 0.01 and abs(heading) < 0.01
    data, heading = _drive(model, [0, 0, 5.0, -5.0], 2.0)
    ideal = r * 10.0 / (2 * b) * 2.0  # omega = r (wr - wl) / (2 b)
    assert heading == pytest.approx(ideal, rel=0.15)  # cylinder wheels scrub when turning in place
    assert np.hypot(*data.qpos[:2]) < 0.05


def _one_step_each(ctrl):
    model = mujoco.MjModel.from_xml_string(robot_mjcf())
    data = mujoco.MjData(model)
    data.ctrl[:] = ctrl
    for _ in range(50):  # settle on the floor and get moving, so contacts are active
        mujoco.mj_step(model, data)
    with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit rank promotion
        mx = mjx.put_model(model)
        dx = mjx.put_data(model, data)
        dx = jax.jit(mjx.step)(mx, dx)
    mujoco.mj_step(model, data)
    assert data.ncon >= 4  # both wheels and both casters touch the floor
    return model, data, dx


@pytest.mark.mjx
def test_one_mjx_step_equals_one_c_mujoco_step():
    _, data, dx = _one_step_each([0.03, -0.02, 4.0, 3.0])  # no actuator at its torque limit
    for field, atol in (("qpos", 1e-6), ("qvel", 1e-5), ("qacc_warmstart", 1e-2), ("actuator_force", 1e-5)):
        np.testing.assert_allclose(np.asarray(getattr(dx, field)), getattr(data, field), atol=atol, err_msg=field)
    np.testing.assert_allclose(np.asarray(dx.site_xpos), data.site_xpos, atol=1e-6)


@pytest.mark.mjx
def test_one_mjx_step_equals_one_c_mujoco_step_in_float64(x64):
    _, data, dx = _one_step_each([0.03, -0.02, 4.0, 3.0])
    for field in ("qpos", "qvel", "actuator_force", "site_xpos"):
        np.testing.assert_allclose(np.asarray(getattr(dx, field)), getattr(data, field), atol=1e-12, err_msg=field)


@pytest.mark.mjx
def test_mjx_and_c_mujoco_part_when_a_servo_is_at_its_torque_limit(x64):
    # Measured behaviour, kept visible: with qb2's force clamped at its limit, C MuJoCo's implicitfast
    # drops the clamped actuator's damping from the implicit step and MJX keeps it, so one step
    # differs well above rounding even in float64 (the tiers' trajectories part most at start-up,
    # where the servos saturate; README, dynamics tier).
    model, data, dx = _one_step_each([0.3, -0.2, 4.0, 3.0])
    assert abs(data.actuator_force[1]) == pytest.approx(model.actuator_forcerange[1, 1])
    gap = np.abs(np.asarray(dx.qvel) - data.qvel).max()
    assert 1e-4 < gap < 0.05
