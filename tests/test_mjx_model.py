"""The MJCF of the dynamics tier: compiles in C MuJoCo and MJX, steps alike in both, drives like the robot."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import jaxmobman as jm
from jaxmobman.mjx_plant import robot_mjcf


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


def test_one_mjx_step_equals_one_c_mujoco_step():
    model = mujoco.MjModel.from_xml_string(robot_mjcf())
    data = mujoco.MjData(model)
    data.ctrl[:] = [0.3, -0.2, 4.0, 3.0]
    for _ in range(50):  # settle on the floor and get moving, so contacts are active
        mujoco.mj_step(model, data)
    with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit rank promotion
        mx = mjx.put_model(model)
        dx = mjx.put_data(model, data)
        dx = jax.jit(mjx.step)(mx, dx)
    mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.asarray(dx.qpos), data.qpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.qvel), data.qvel, atol=1e-3)
