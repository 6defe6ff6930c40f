import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxmobman as jm
from jaxmobman.plants.kinematic import u_to_actuators, unicycle_step


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("link_lengths", (0.5, 0.0), r"Robot\.link_lengths = \[0\.5, 0\.0\]: expected every entry > 0"),
        ("wheel_radius", -0.1, r"Robot\.wheel_radius"),
        ("half_track", 0.0, r"Robot\.half_track"),
        ("joint_limits", ((1.0, -1.0), (-2.0, 2.0)), r"Robot\.joint_limits .*lower < upper"),
        ("u_max", (1.0, 1.0, 0.0, 1.0), r"Robot\.u_max"),
        ("u_dot_max", (1.0, 1.0, 1.0, -2.0), r"Robot\.u_dot_max"),
        ("arm_mount", (0.1,), r"Robot\.arm_mount: expected shape \(2,\)"),
    ],
)
def test_bad_robot_values_raise_clear_errors(field, value, match):
    with pytest.raises(ValueError, match=match):
        jm.Robot(**{field: value})


def test_robot_is_a_pytree_that_survives_jit():
    robot = jm.Robot()
    out = jax.jit(lambda r: r.link_lengths * 2)(robot)
    np.testing.assert_allclose(out, [1.0, 0.8])
    leaves, treedef = jax.tree_util.tree_flatten(robot)
    assert len(leaves) == 8
    jax.tree_util.tree_unflatten(treedef, [object()] * len(leaves))  # no validation on unflatten


def test_unicycle_step_is_exact_on_a_circle(x64):
    pose = jnp.zeros(3)
    v, omega, h = 0.5, 1.0, 0.1
    n = 63
    for _ in range(n):
        pose = unicycle_step(pose, jnp.asarray(v), jnp.asarray(omega), h)
    # On the circle of radius v/omega centred at (0, v/omega), whatever the step.
    t = n * h
    np.testing.assert_allclose(
        pose, [v / omega * np.sin(omega * t), v / omega * (1 - np.cos(omega * t)), omega * t], atol=1e-12
    )


def test_plant_tracks_commanded_speeds_and_integrates_wheels(x64):
    robot, plant = jm.Robot(), jm.KinematicPlant()
    state = plant.init(robot, jnp.zeros(7))
    u = jnp.asarray([0.2, -0.3, 0.25, 0.4])
    step = jax.jit(plant.step, static_argnums=3)
    for _ in range(300):
        state, out = step(robot, state, u, 0.01)
    np.testing.assert_allclose(out.u_applied, u, atol=1e-6)
    # Wheel angles are consistent with the distance rolled.
    r, b = float(robot.wheel_radius), float(robot.half_track)
    theta = float(state.q[4])
    arc = float(state.q[5] + state.q[6]) * r / 2
    assert theta == pytest.approx(float(state.q[5] - state.q[6]) * r / (2 * b), rel=1e-9)
    assert arc > 0.6


def test_plant_respects_actuator_peak_acceleration(x64):
    robot, plant = jm.Robot(), jm.KinematicPlant(substeps=10)
    state = plant.init(robot, jnp.zeros(7))
    state, out = plant.step(robot, state, robot.u_max, 0.01)
    from jaxmobman.plants import actuator_ratings

    _, accel = actuator_ratings(robot)
    assert np.all(np.abs(np.asarray(state.speed)) <= 2.0 * np.asarray(accel) * 0.01 + 1e-9)
    assert bool(out.saturated)


def test_check_grads_plant_step(x64):
    robot, plant = jm.Robot(), jm.KinematicPlant()
    state = plant.init(robot, jnp.asarray([0.3, -0.9, 0.1, 0.2, 0.4, 0.0, 0.0]))
    u0 = jnp.asarray([0.05, -0.02, 0.1, 0.05])
    # Start near the commanded speeds, so no actuator reaches its torque limit (a kink).
    state = state._replace(speed=u_to_actuators(robot, u0) + 0.01)

    def f(q, u):
        return plant.step(robot, state._replace(q=q), u, 0.01)[0].q

    check_grads(f, (state.q, u0), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


def test_bad_plant_configuration_raises():
    with pytest.raises(ValueError, match="substeps"):
        jm.KinematicPlant(substeps=0)
    with pytest.raises(ValueError, match="motor_tau"):
        jm.KinematicPlant(motor_tau=0.0)
