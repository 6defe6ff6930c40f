import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxmobman as jm


def random_q(rng, n):
    q = rng.uniform(-np.pi, np.pi, size=(n, 7))
    q[:, 2:4] = rng.uniform(-3, 3, size=(n, 2))
    return q


def test_jacobian_matches_finite_differences(x64, rng):
    robot = jm.Robot()
    for q in random_q(rng, 10):
        q = jnp.asarray(q)
        fd = np.zeros((2, 7))
        for i in range(7):
            e = np.zeros(7)
            e[i] = 1e-6
            fd[:, i] = (np.asarray(jm.end_effector(robot, q + e)) - np.asarray(jm.end_effector(robot, q - e))) / 2e-6
        np.testing.assert_allclose(jm.jacobian(robot, q), fd, atol=1e-8)
        np.testing.assert_allclose(
            jm.jacobian(robot, q), jax.jacfwd(lambda x: jm.end_effector(robot, x))(q), atol=1e-12
        )


def test_jacobian_bar_is_j_times_s(x64, rng):
    robot = jm.Robot(arm_mount=(0.2, -0.05))
    for q in random_q(rng, 10):
        q = jnp.asarray(q)
        np.testing.assert_allclose(
            jm.jacobian_bar(robot, q), jm.jacobian(robot, q) @ jm.input_matrix(robot, q), atol=1e-12
        )


def test_input_matrix_rolls_wheels_without_slipping(x64):
    robot = jm.Robot()
    s = np.asarray(jm.input_matrix(robot, jnp.zeros(7)))
    v, omega = 0.3, 0.7
    qdot = s @ np.array([0.0, 0.0, v, omega])
    r, b = float(robot.wheel_radius), float(robot.half_track)
    assert qdot[5] == pytest.approx((v + b * omega) / r)
    assert qdot[6] == pytest.approx((v - b * omega) / r)
    assert qdot[2] == pytest.approx(v) and qdot[4] == pytest.approx(omega)


def _mjcf(robot):
    l1, l2 = np.asarray(robot.link_lengths)
    mx, my = np.asarray(robot.arm_mount)
    return f"""
<mujoco>
  <worldbody>
    <body name="platform">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="theta" type="hinge" axis="0 0 1"/>
      <geom type="cylinder" size="0.35 0.05" mass="10"/>
      <body name="link1" pos="{mx} {my} 0.1">
        <joint name="qb1" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 {l1} 0 0" size="0.02" mass="1"/>
        <body name="link2" pos="{l1} 0 0">
          <joint name="qb2" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 0 {l2} 0 0" size="0.02" mass="1"/>
          <site name="ee" pos="{l2} 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_kinematics_match_mujoco(x64, rng):
    robot = jm.Robot(link_lengths=(0.55, 0.35), arm_mount=(0.12, 0.04))
    model = mujoco.MjModel.from_xml_string(_mjcf(robot))
    data = mujoco.MjData(model)
    site = model.site("ee").id
    for q in random_q(rng, 20):
        data.qpos[:] = [q[2], q[3], q[4], q[0], q[1]]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(jm.end_effector(robot, jnp.asarray(q)), data.site_xpos[site][:2], atol=1e-10)
        jacp = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, None, site)
        # MuJoCo's dofs are (x, y, theta, qb1, qb2); ours (qb1, qb2, x, y, theta, phi_r, phi_l).
        j_mj = np.zeros((2, 7))
        j_mj[:, [2, 3, 4, 0, 1]] = jacp[:2]
        np.testing.assert_allclose(jm.jacobian(robot, jnp.asarray(q)), j_mj, atol=1e-10)
        s = np.asarray(jm.input_matrix(robot, jnp.asarray(q)))
        np.testing.assert_allclose(jm.jacobian_bar(robot, jnp.asarray(q)), j_mj @ s, atol=1e-10)


def test_manipulability_is_the_volume_of_jbar_and_the_arm_singularity_is_seen(x64):
    """w = sqrt(det(J̄ J̄ᵀ)). With the arm stretched (qb2 = 0) the arm's own Jacobian loses rank
    (its two columns are parallel) while the platform keeps J̄ of full rank: w stays positive and
    the arm's manipulability |w_b| vanishes, which is why the indicator is min(w, |w_b|)."""
    from jaxmobman.constraints.reference import arm_manipulability

    robot = jm.Robot()
    for qb2 in (-0.8, 0.0, np.pi):
        q = jnp.asarray([0.3, qb2, 0, 0, 0.2, 0, 0])
        jb = np.asarray(jm.jacobian_bar(robot, q))
        assert float(jm.manipulability(robot, q)) == pytest.approx(np.sqrt(np.linalg.det(jb @ jb.T)))
        assert np.linalg.matrix_rank(jb) == 2 and float(jm.manipulability(robot, q)) > 0.1
        arm = jb[:, :2]
        assert float(arm_manipulability(robot, q)) == pytest.approx(abs(np.linalg.det(arm)), abs=1e-12)
    stretched = jnp.asarray([0.3, 0.0, 0, 0, 0.2, 0, 0])
    assert np.linalg.matrix_rank(np.asarray(jm.jacobian_bar(robot, stretched))[:, :2], tol=1e-9) == 1
