import itertools

import jax
import jax.numpy as jnp
import numpy as np

import jaxmobman as jm


def test_weighted_pinv_is_right_inverse_and_minimum_weighted_norm(x64, rng):
    for _ in range(50):
        jbar = rng.normal(size=(2, 4))
        mx_diag = rng.uniform(0.2, 5.0, size=4)
        jstar = np.asarray(jm.weighted_pinv(jnp.asarray(jbar), jnp.asarray(mx_diag)))
        np.testing.assert_allclose(jbar @ jstar, np.eye(2), atol=1e-10)
        # Closed form of min ||u||_Mx s.t. J u = xi_dot: u = Mx^-1/2 pinv(J Mx^-1/2) xi_dot.
        half = np.diag(mx_diag**-0.5)
        np.testing.assert_allclose(jstar, half @ np.linalg.pinv(jbar @ half), atol=1e-9)
        # Full (4, 4) weights give the same result as their diagonal.
        np.testing.assert_allclose(
            jm.weighted_pinv(jnp.asarray(jbar), jnp.diag(jnp.asarray(mx_diag))), jstar, atol=1e-10
        )


def test_weighted_pinv_bounded_and_finite_at_singularity(x64):
    jbar = jnp.asarray([[1.0, 2.0, 0.5, -1.0], [2.0, 4.0, 1.0, -2.0]])  # rank 1
    jstar = jm.weighted_pinv(jbar, jnp.ones(4))
    assert np.all(np.isfinite(jstar))
    assert float(jnp.max(jnp.abs(jstar))) < 50.0
    g = jax.grad(lambda j: jnp.sum(jm.weighted_pinv(j, jnp.ones(4))))(jbar)
    assert np.all(np.isfinite(g))
    zero = jm.weighted_pinv(jnp.zeros((2, 4)), jnp.ones(4))
    assert np.all(np.isfinite(zero))


def test_weighted_pinv_continuous_across_damping_threshold(x64):
    base = jnp.asarray([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    values = [jm.weighted_pinv(base.at[1, 1].set(s), jnp.ones(4), 0.05, 0.05) for s in np.linspace(0.049, 0.051, 21)]
    steps = [float(jnp.max(jnp.abs(a - b))) for a, b in itertools.pairwise(values)]
    assert max(steps) < 0.5


def test_null_space_motion_leaves_end_effector_still(x64, rng):
    robot = jm.Robot()
    for _ in range(20):
        q = jnp.asarray(np.r_[rng.uniform(-2, 2, 2), rng.uniform(-3, 3, 3), 0, 0])
        jbar = jm.jacobian_bar(robot, q)
        mx = jnp.asarray(rng.uniform(0.5, 2.0, 4))
        null = jnp.eye(4) - jm.weighted_pinv(jbar, mx) @ jbar
        u0 = jnp.asarray(rng.normal(size=4))
        assert float(jnp.linalg.norm(jbar @ null @ u0)) < 1e-13 * (1 + float(jnp.linalg.norm(u0)))


def test_redundant_solution_realises_the_task_whatever_u0(x64, rng):
    robot = jm.Robot()
    q = jnp.asarray([0.4, -1.1, 0.0, 0.0, 0.3, 0.0, 0.0])
    jbar = jm.jacobian_bar(robot, q)
    jstar = jm.weighted_pinv(jbar, jnp.ones(4))
    xi_dot = jnp.asarray([0.2, -0.1])
    for _ in range(10):
        u0 = jnp.asarray(rng.normal(size=4))
        u = jm.redundant_solution(jstar, jbar, xi_dot, u0)
        np.testing.assert_allclose(jbar @ u, xi_dot, atol=1e-12)
        np.testing.assert_allclose(u, jstar @ xi_dot + (jnp.eye(4) - jstar @ jbar) @ u0, atol=1e-12)
