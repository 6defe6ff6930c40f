"""The fixes of the constraint-satisfaction issue, each tested against what it claims, and the 2006
form shown to fail the same test where it should (so each test can fail)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.constraints.reference import PotentialParams, arm_manipulability, indicators, potentials
from jaxmobman.controllers.paper import FIXES
from jaxmobman.eval.metrics import scenario_metrics
from jaxmobman.model.law import acceleration_alpha, tangential_command

PLANT = jm.KinematicPlant()


@pytest.fixture(scope="module")
def short_batch():
    """32 random scenarios of 1.2 s: one shape for every rollout here, so each controller compiles once."""
    return jm.random_scenarios(jax.random.key(7), 32, jm.GeneratorConfig(horizon=120), jm.Robot())


def _joint_gradient(q1: np.ndarray, barrier: bool) -> np.ndarray:
    robot = jm.Robot()
    params = PotentialParams(jnp.asarray(0.6), jnp.asarray(0.6), barrier)
    no_obstacle = (jnp.zeros((1, 2)), jnp.zeros(1, bool))

    def p(x):
        q = jnp.zeros(7).at[0].set(x).at[1].set(0.8)
        return potentials(robot, q, *no_obstacle, params)[1]

    return np.asarray(jax.vmap(jax.grad(p))(jnp.asarray(q1)))


def test_joint_limit_barrier_gradient_is_continuous_and_grows_towards_the_limit(x64):
    # A dense scan from mid-range to just beyond the upper limit (2.5 rad).
    q1 = np.linspace(0.0, 2.55, 25501)
    step = q1[1] - q1[0]
    grad = _joint_gradient(q1, barrier=True)
    assert np.all(np.diff(grad) >= -1e-12)  # monotone: the push never weakens towards the limit
    assert grad[np.searchsorted(q1, 2.5)] == pytest.approx(1.0, abs=1e-3)  # scaled: 1 at the limit
    # C¹: no jump anywhere; the second derivative is 2 x / d_J, x = (d_J - margin) / d_J <= 0.65 / 0.6 here.
    assert np.max(np.abs(np.diff(grad))) <= 2.0 * (0.65 / 0.6) / 0.6 * step * 1.01
    # At the activation margin (0.35 rad) it is of the order of the manipulability gradient.
    at_on = grad[np.searchsorted(q1, 2.5 - 0.35)]
    assert 0.1 < at_on < 0.25
    # The 2006 bowl fails the same scan: its gradient jumps 20-fold 0.063 rad from the limit.
    bowl = _joint_gradient(q1, barrier=False)
    assert np.max(np.abs(np.diff(bowl))) > 100.0
    assert np.any(np.diff(bowl) < -100.0)


def test_tangential_component_is_bounded_and_continuous_as_g_vanishes(x64, rng):
    k = jnp.asarray([1.0, 2.0, 0.5, 1.0])
    bound_factor = 1.0 + float(jnp.max(k) / jnp.min(k))
    for _ in range(200):
        u_t = jnp.asarray(rng.normal(size=4))
        g = jnp.asarray(rng.normal(size=4))
        turned = g + 0.5 * jnp.asarray(rng.normal(size=4))  # another direction of the same size
        for scale in (1.0, 1e-2, 1e-4, 1e-8, 0.0):
            out = tangential_command(scale * g, u_t, k, 1.0, eps=0.1)
            assert bool(jnp.all(jnp.isfinite(out)))
            assert float(jnp.linalg.norm(out)) <= bound_factor * float(jnp.linalg.norm(k * u_t)) + 1e-9
        # Continuous at g = 0: two very different small gradients give nearly the same command.
        a = tangential_command(1e-4 * g, u_t, k, 1.0, eps=0.1)
        b = tangential_command(1e-4 * turned, u_t, k, 1.0, eps=0.1)
        assert float(jnp.linalg.norm(a - b)) < 1e-4 * float(jnp.linalg.norm(u_t)) * 10
    # The 2006 form (eps = 0) spins with g's direction however small g is.
    g, turned = jnp.asarray([1.0, 0.0, 0.0, 0.0]), jnp.asarray([0.0, 1.0, 0.0, 0.0])
    u_t = jnp.asarray([1.0, 1.0, 0.0, 0.0])
    jump = tangential_command(1e-6 * g, u_t, k, 1.0) - tangential_command(1e-6 * turned, u_t, k, 1.0)
    assert float(jnp.linalg.norm(jump)) > 1.0


def test_first_command_from_rest_respects_rated_accelerations(short_batch):
    robot, gains, batch = jm.Robot(), jm.Gains(), short_batch
    limit = np.asarray(robot.u_dot_max) * batch.dt * (1 + 1e-5)
    fixed = jm.batch_rollout(PLANT, jm.PaperController(), robot, gains, batch)
    assert np.all(np.abs(np.asarray(fixed.u_cmd[:, 0])) <= limit)
    # The guard off, the soft start and the accelerated alpha alone still hold the first command.
    unguarded = jm.batch_rollout(PLANT, jm.PaperController(acceleration_guard=False), robot, gains, batch)
    assert np.all(np.abs(np.asarray(unguarded.u_cmd[:, 0])) <= limit)
    original = jm.batch_rollout(PLANT, jm.PaperController.original(), robot, gains, batch)
    assert np.mean(np.any(np.abs(np.asarray(original.u_cmd[:, 0])) > limit, axis=-1)) > 0.5


def test_acceleration_metric_counts_the_first_step_from_rest(short_batch):
    robot, gains, batch = jm.Robot(), jm.Gains(), short_batch
    for controller in (jm.PaperController(), jm.PaperController.original()):
        traj = jm.batch_rollout(PLANT, controller, robot, gains, batch)
        m = jax.jit(jax.vmap(lambda t: scenario_metrics(robot, t, batch.dt)))(traj)
        u = np.asarray(traj.u_cmd, np.float64)
        change = np.diff(np.concatenate([np.zeros_like(u[:, :1]), u], axis=1), axis=1)
        ratio = np.abs(change) / batch.dt / np.asarray(robot.u_dot_max)
        np.testing.assert_allclose(np.asarray(m.max_accel_ratio), ratio.max(axis=(1, 2)), rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(m.accel_violation), ratio.max(axis=(1, 2)) > 1 + 1e-5)
        np.testing.assert_allclose(
            np.asarray(m.accel_violation_fraction), np.mean(ratio.max(-1) > 1 + 1e-5, axis=1), atol=1e-6
        )
    # A trajectory whose only change is its first command, from rest, violates.
    rows = jax.tree_util.tree_map(lambda x: x[0], traj)
    u_const = jnp.tile(jnp.asarray([0.5, 0.0, 0.0, 0.0], rows.u_cmd.dtype), (rows.u_cmd.shape[0], 1))
    m = scenario_metrics(robot, rows._replace(u_cmd=u_const), batch.dt)
    assert bool(m.accel_violation)
    assert float(m.max_accel_ratio) == pytest.approx(0.5 / batch.dt / 2.0)
    assert float(m.accel_violation_fraction) == pytest.approx(1.0 / u_const.shape[0])


def _trap_scenario(dtype=jnp.float32) -> jm.Scenario:
    """The operator pushes the end-effector straight ahead, over a low obstacle in front of the
    platform, well beyond the arm's reach: the arm stretches while the platform must stop."""
    steps = 1500
    joy = np.tile([0.5, 0.0], (steps, 1))
    joy[:20] *= np.linspace(0.0, 1.0, 20)[:, None]
    return jm.Scenario(
        joystick=jnp.asarray(joy, dtype),
        obstacles=jnp.asarray([[1.3, 0.0]], dtype),
        obstacle_mask=jnp.ones(1, bool),
        q0=jnp.asarray([0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0], dtype),
        dt=0.01,
    )


def test_pushing_the_end_effector_over_a_low_obstacle_ends_with_no_contact():
    robot, gains, scenario = jm.Robot(), jm.Gains(), _trap_scenario()
    traj = jm.rollout(PLANT, jm.PaperController(), robot, gains, scenario)
    clearance = np.asarray(traj.clearance)
    assert clearance.min() > 0.0
    assert clearance[-1] < 0.2  # the platform was brought right up to the obstacle: it was pushed
    assert float(jnp.max(jnp.abs(traj.xi[:, 0] - traj.xi[0, 0]))) > 0.5  # the operator got far
    tracking = np.linalg.norm(np.asarray(traj.xi_ref - traj.xi), axis=1)
    assert tracking.max() < 0.05
    # The 2006 form drives the platform into it.
    original = jm.rollout(PLANT, jm.PaperController.original(), robot, gains, scenario)
    assert float(np.min(original.clearance)) < 0.0


def test_directional_slowing_keeps_the_motion_along_the_obstacle(x64):
    """With an obstacle straight ahead inside the stop margin, a set-point across the heading is
    kept whole, and one into the obstacle loses its platform-forward part entirely."""
    robot, gains = jm.Robot(), jm.Gains()
    controller = jm.PaperController()
    q = jnp.asarray([0.4, -0.9, 0.0, 0.0, 0.0, 0.0, 0.0])
    clearance = jnp.asarray([0.04])  # inside obstacle_stop
    n_dot_h = jnp.asarray([-1.0])  # straight ahead
    jstar = jm.weighted_pinv(jm.jacobian_bar(robot, q), gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)
    rows = tuple((jstar[i, 0], jstar[i, 1]) for i in range(4))
    ctx = jm.constraints.make_context(robot, gains, q, jnp.zeros((1, 2)), jnp.ones((1,), bool))
    bounds = controller.input_bounds(ctx._replace(clearance=clearance, n_dot_h=n_dot_h))
    assert float(bounds[1][2]) == 0.0 and float(bounds[0][2]) == -float(robot.u_max[2])
    ahead = controller.slow_towards_constraints(robot, gains, jnp.asarray([0.3, 0.0]), rows, bounds)
    assert float(jstar[2] @ ahead) <= 1e-12  # no forward platform motion asked by the operator
    assert float(jnp.linalg.norm(ahead)) > 0.0  # what does not drive into it is kept
    back = jnp.asarray([-0.3, 0.05])
    np.testing.assert_allclose(controller.slow_towards_constraints(robot, gains, back, rows, bounds), back)


def test_acceleration_alpha_keeps_the_command_within_rated_changes(rng):
    du = np.array([0.02, 0.02, 0.01, 0.02])
    u_max = np.array([1.0, 1.0, 0.5, 1.0])
    for _ in range(2000):
        u_prev = rng.uniform(-1, 1, 4) * u_max
        u_p = u_prev + rng.uniform(-1, 1, 4) * du * 0.5  # the operational term within its budget
        u_red = rng.normal(size=4) * 10 ** rng.uniform(-2, 0.5)
        target = float(rng.uniform(0, 1.5))
        lam = float(acceleration_alpha(*map(jnp.asarray, (target, u_p, u_red, u_prev, du))))
        assert 0.0 <= lam <= target + 1e-6
        # lambda = 0 always meets the bound here, so the result must too.
        assert np.all(np.abs(u_p + lam * u_red - u_prev) <= du * (1 + 1e-4) + 1e-7)


def test_arm_manipulability_indicator_sees_the_stretched_arm():
    robot = jm.Robot()
    stretched = jnp.asarray([0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    clearance = jnp.asarray([10.0])
    system = indicators(robot, stretched, clearance, PotentialParams(jnp.asarray(0.6)))[3]
    arm = indicators(robot, stretched, clearance, PotentialParams(jnp.asarray(0.6), arm_manipulability=True))[3]
    assert float(system) > 1.0  # J̄ keeps full rank: w of the system is blind to it
    assert float(arm) == pytest.approx(float(arm_manipulability(robot, stretched)))
    assert float(arm) < 0.01


def test_every_fix_is_a_switch_and_original_turns_them_all_off():
    assert all(getattr(jm.PaperController(), name) for name in FIXES)
    assert not any(getattr(jm.PaperController.original(), name) for name in FIXES)
    assert jm.make_controller("paper-2006", soft_start=True).soft_start
    with pytest.raises(ValueError, match="unknown options"):
        jm.make_controller("paper", soft_startt=True)
    with pytest.raises(ValueError, match="expected one of"):
        jm.make_controller("holistic")
    with pytest.raises(ValueError, match="expected True or False"):
        jm.PaperController(soft_start=1)
