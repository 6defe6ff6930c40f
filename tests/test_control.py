import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxmobman as jm
from jaxmobman.constraints.names import MANIPULABILITY, N_CONSTRAINTS, OBSTACLE
from jaxmobman.constraints.reference import potential_params, potentials
from jaxmobman.model import arbitration, setpoint
from jaxmobman.model.law import alpha_scale

CTRL = jm.PaperController()
STEP = jax.jit(CTRL.step)  # for tests that run many steps (eager, each primitive compiles apart)


def _step(robot, gains, q, xi_dot, obstacles, state=None, dt=0.01):
    obstacles = jnp.asarray(obstacles, q.dtype).reshape(-1, 2)
    mask = jnp.ones(obstacles.shape[0], bool)
    state = CTRL.init(robot, gains, q, obstacles.shape[0]) if state is None else state
    return CTRL.step(robot, gains, state, q, jnp.asarray(xi_dot, q.dtype), obstacles, mask, dt)


def test_scaled_command_never_exceeds_actuator_limits(rng):
    u_max = np.array([1.0, 1.0, 0.5, 1.0])
    for _ in range(2000):
        u_p = rng.uniform(-1, 1, 4) * u_max
        u_red = rng.normal(size=4) * 10 ** rng.uniform(-3, 2)
        u_red[rng.uniform(size=4) < 0.1] = 0.0
        alpha = min(
            float(alpha_scale(jnp.asarray(u_p), jnp.asarray(u_red), jnp.asarray(u_max))),
            float(10 ** rng.uniform(-1, 1)),
        )
        u = u_p + alpha * u_red
        assert np.all(np.abs(u) <= u_max * (1 + 1e-6) + 1e-7), (u_p, u_red, alpha)


def test_alpha_is_zero_when_operational_term_already_at_limit():
    u_max = jnp.asarray([1.0, 1.0, 0.5, 1.0])
    assert float(alpha_scale(jnp.asarray([0.0, 1.0, 0.0, 0.0]), jnp.asarray([0.0, 1.0, 0.0, 0.0]), u_max)) == 0.0
    assert float(alpha_scale(jnp.asarray([0.0, 0.5, 0.0, 0.0]), jnp.asarray([0.0, -1.0, 0.0, 0.0]), u_max)) == 1.5


@pytest.mark.parametrize("obstacle", [(0.5, 0.3), (0.2, 0.55), (-0.45, -0.35)])
def test_redundancy_term_does_not_increase_active_potential(x64, obstacle):
    robot, gains = jm.Robot(), jm.Gains()
    q = jnp.asarray([0.5, -1.0, 0.0, 0.0, 0.3, 0.0, 0.0])
    obstacles = jnp.asarray([obstacle])
    mask = jnp.ones(1, bool)
    state = CTRL.init(robot, gains, q, 1)
    # Run a few steps so the obstacle constraint becomes active and its transition completes.
    for _ in range(80):
        state, out = STEP(robot, gains, state, q, jnp.zeros(2), obstacles, mask, 0.01)
    assert int(out.active) == OBSTACLE and float(out.beta) == 1.0
    grad = jax.grad(lambda x: out.weights @ potentials(robot, x, obstacles, mask, potential_params(gains)))(q)
    p_dot = grad @ jm.input_matrix(robot, q) @ out.u_red
    assert float(p_dot) < 0.0
    # And the null-space term alone does not move the end-effector.
    assert float(jnp.linalg.norm(jm.jacobian_bar(robot, q) @ out.u_red)) < 1e-10


@pytest.mark.parametrize(
    "controller", [jm.PaperController(acceleration_guard=False), jm.PaperController.original()], ids=str
)
def test_command_realises_the_operational_law_exactly(x64, rng, controller):
    """The redundancy term, however alpha scales it (rated speeds, rated accelerations), adds nothing
    at the end-effector. (The acceleration guard, when it acts, does: it is tested apart.)"""
    robot, gains = jm.Robot(), jm.Gains()
    for _ in range(10):
        q = jnp.asarray(np.r_[rng.uniform(-2, 2), rng.uniform(0.4, 2.0), 0.0, 0.0, rng.uniform(-3, 3), 0, 0])
        state = controller.init(robot, gains, q, 1)
        offset = jnp.asarray(rng.normal(size=2) * 0.01)
        state = state._replace(filter=state.filter._replace(xi_ref=state.filter.xi_ref + offset))
        obstacles = jnp.asarray([(0.6, 0.2)], q.dtype)
        xi_dot = jnp.asarray(rng.normal(size=2) * 0.1, q.dtype)
        _, out = controller.step(robot, gains, state, q, xi_dot, obstacles, jnp.ones(1, bool), 0.01)
        # J̄ u = xi_dot_f + W (xi*_f - xi): the redundancy term adds nothing at the end-effector.
        target = out.xi_dot_f + gains.W * (out.xi_ref - out.xi)
        np.testing.assert_allclose(jm.jacobian_bar(robot, q) @ out.u, target, atol=1e-10)


def _toward(robot, gains, q, obstacle):
    """One step from ``q`` with the set-point of the cases below, next to ``obstacle``."""
    return _step(robot, gains, q, [0.3, -0.2], obstacle)


def _command_sum(robot, gains, q, obstacle):
    return jnp.sum(_toward(robot, gains, q, obstacle)[1].u)


# Jitted, as a sweep runs them: the five cases below share one program for the step and one for
# the gradient of its command (eager, each primitive compiles apart).
_jitted_step = jax.jit(_toward)
_command_sum_grad = jax.jit(jax.grad(_command_sum, argnums=(1, 2)))


@pytest.mark.parametrize(
    "q, obstacle",
    [
        ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], (3.0, 3.0)),  # arm stretched
        ([0.0, np.pi, 0.0, 0.0, 0.0, 0.0, 0.0], (3.0, 3.0)),  # arm folded
        ([0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (0.0, 0.0)),  # platform centre on the obstacle
        ([0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (0.35, 0.0)),  # touching
        ([2.5, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0], (0.2, 0.1)),  # at both joint limits and in collision
    ],
)
def test_singular_and_touching_states_give_finite_commands_and_gradients(q, obstacle):
    robot, gains = jm.Robot(), jm.Gains()
    q = jnp.asarray(q, jnp.float32)
    obstacle = jnp.asarray(obstacle, jnp.float32)
    _, out = _jitted_step(robot, gains, q, obstacle)
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(out) if x.dtype != bool)
    assert float(jnp.max(jnp.abs(out.u) / robot.u_max)) <= 1.0 + 1e-6
    gg, gq = _command_sum_grad(robot, gains, q, obstacle)
    assert np.all(np.isfinite(gq))
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(gg))


def test_check_grads_controller_step(x64):
    robot, gains = jm.Robot(), jm.Gains()
    q = jnp.asarray([0.4, -1.1, 0.1, 0.0, 0.2, 0.0, 0.0])
    state = CTRL.init(robot, gains, q, 2)
    obstacles = jnp.asarray([[0.9, 0.6], [3.0, 3.0]])
    mask = jnp.ones(2, bool)

    def f(q, w, k, xi_dot):
        g = gains.replace(W=w, K=k)
        _, out = CTRL.step(robot, g, state, q, xi_dot, obstacles, mask, 0.01)
        return out.u

    check_grads(
        jax.jit(f),
        (q, gains.W, gains.K, jnp.asarray([0.12, 0.05])),
        order=1,
        modes=("fwd", "rev"),
        atol=1e-5,
        rtol=1e-5,
    )


def test_arbitration_hysteresis_priority_and_single_active():
    on = jnp.asarray([0.35, 0.35, 0.35, 0.05])
    off = jnp.asarray([0.45, 0.5, 0.5, 0.1])
    state = arbitration.init(n=N_CONSTRAINTS)
    far = jnp.asarray([1.0, 1.0, 1.0, 1.0])
    state = arbitration.step(state, far, on, off, 0.01, jnp.asarray(0.5))
    assert int(state.active) == MANIPULABILITY
    # Obstacle clearance falls below its activation threshold: obstacle active.
    state = arbitration.step(state, far.at[0].set(0.3), on, off, 0.01, jnp.asarray(0.5))
    assert int(state.active) == OBSTACLE and float(state.beta) == 0.0
    # Between thresholds it stays active (hysteresis)...
    state = arbitration.step(state, far.at[0].set(0.4), on, off, 0.01, jnp.asarray(0.5))
    assert int(state.active) == OBSTACLE
    # ... a joint limit wanting too does not take over (lower priority) ...
    state = arbitration.step(state, far.at[0].set(0.4).at[1].set(0.1), on, off, 0.01, jnp.asarray(0.5))
    assert int(state.active) == OBSTACLE
    # ... and once the obstacle is left behind, the joint limit takes over.
    state = arbitration.step(state, far.at[0].set(0.5).at[1].set(0.1), on, off, 0.01, jnp.asarray(0.5))
    assert int(state.active) == 1
    weights = arbitration.blend_weights(state)
    assert float(jnp.sum(weights)) == pytest.approx(1.0)
    # A reversed priority makes the joint limit win over the obstacle.
    st = arbitration.init(n=N_CONSTRAINTS)
    st = arbitration.step(st, far.at[0].set(0.1).at[1].set(0.1), on, off, 0.01, jnp.asarray(0.5), (1, 0, 2, 3))
    assert int(st.active) == 1


def test_beta_cubed_blend_is_continuous_at_both_ends():
    on = jnp.asarray([0.35, 0.35, 0.35, 0.05])
    off = jnp.asarray([0.45, 0.5, 0.5, 0.1])
    state = arbitration.init(n=N_CONSTRAINTS)
    ind = jnp.asarray([1.0, 1.0, 1.0, 1.0])
    weights = [arbitration.blend_weights(state)]
    schedule = [0.3] * 60 + [0.6] * 30 + [0.3] * 80
    for clearance in schedule:
        state = arbitration.step(state, ind.at[0].set(clearance), on, off, 0.01, jnp.asarray(0.5))
        weights.append(arbitration.blend_weights(state))
    w = np.asarray(weights)
    # Each step moves the weights by at most the steepest slope of beta^3 over one step.
    assert np.max(np.abs(np.diff(w, axis=0))) <= 3 * 0.01 / 0.5 + 1e-6
    # The transitions complete: at the end only the obstacle potential is left.
    np.testing.assert_allclose(w[-1], [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(w[0], [0.0, 0.0, 0.0, 1.0])


def test_setpoint_filter_bounds_acceleration_reaches_steady_state_and_keeps_direction():
    state = setpoint.init(jnp.zeros(2))
    cmd = jnp.asarray([0.3, -0.4])  # 0.5 m/s
    dt, a_max = 0.01, 0.5
    speeds = []
    prev = state.xi_dot_f
    for _ in range(300):
        state = setpoint.step(state, cmd, jnp.asarray(1.0), jnp.asarray(a_max), jnp.asarray(0.05), dt)
        assert float(jnp.linalg.norm(state.xi_dot_f - prev)) <= a_max * dt * (1 + 1e-6)
        prev = state.xi_dot_f
        speeds.append(state.xi_dot_f)
        cross = float(state.xi_dot_f[0] * cmd[1] - state.xi_dot_f[1] * cmd[0])
        assert abs(cross) < 1e-7
    np.testing.assert_allclose(speeds[-1], cmd, atol=1e-5)
    # A reversal is also acceleration bounded.
    for _ in range(300):
        state = setpoint.step(state, -cmd, jnp.asarray(1.0), jnp.asarray(a_max), jnp.asarray(0.05), dt)
        assert float(jnp.linalg.norm(state.xi_dot_f - prev)) <= a_max * dt * (1 + 1e-6)
        prev = state.xi_dot_f
    np.testing.assert_allclose(state.xi_dot_f, -cmd, atol=1e-5)


def test_speed_gain_slows_operator_when_alpha_small_or_potential_high():
    kw = dict(slow_alpha=jnp.asarray(0.5), slow_potential=jnp.asarray(0.05), speed_floor=jnp.asarray(0.2))
    base = setpoint.speed_gain(
        jnp.asarray(0.4), jnp.asarray(0.4), jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(0.0), **kw
    )
    low_alpha = setpoint.speed_gain(
        jnp.asarray(0.4), jnp.asarray(0.4), jnp.asarray(0.1), jnp.asarray(1.0), jnp.asarray(0.0), **kw
    )
    high_p = setpoint.speed_gain(
        jnp.asarray(0.4), jnp.asarray(0.4), jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(0.1), **kw
    )
    assert float(base) == pytest.approx(1.0)
    assert float(low_alpha) == pytest.approx(0.2)
    assert float(high_p) == pytest.approx(1 / 3)


def test_bad_gains_raise_clear_errors():
    with pytest.raises(ValueError, match=r"Gains\.W .*every entry > 0"):
        jm.Gains(W=(1.0, -1.0))
    with pytest.raises(ValueError, match=r"Gains\.alpha_max"):
        jm.Gains(alpha_max=0.0)
    with pytest.raises(ValueError, match=r"Gains\.obstacle_on .*hysteresis"):
        jm.Gains(obstacle_on=0.5, obstacle_off=0.45)
    with pytest.raises(ValueError, match=r"Gains\.K: expected shape \(4,\)"):
        jm.Gains(K=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"Gains\.Mx: expected finite"):
        jm.Gains(Mx=(1.0, float("nan"), 1.0, 1.0))
    with pytest.raises(ValueError, match="missing gains"):
        jm.Gains.from_dict({"W": [1, 1]})
    with pytest.raises(ValueError, match="unknown gains"):
        jm.Gains.from_dict({**jm.Gains().to_dict(), "bogus": 1})
    assert jm.Gains.from_dict(jm.Gains().to_dict()).to_dict() == jm.Gains().to_dict()
