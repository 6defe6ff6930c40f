"""The box-QP solver against an independent reference (quadprog's active-set method)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import quadprog

from jaxmobman.core import boxqp as qp


def _problem(rng, n=4):
    """A QP shaped like the controllers': weights plus a heavy rank-2 task term, boxes of every width."""
    jbar = rng.normal(size=(2, n))
    lam = 10 ** rng.uniform(0, 4)
    h = np.diag(rng.uniform(0.05, 2.0, n)) + lam * jbar.T @ jbar
    g = -lam * jbar.T @ rng.normal(scale=0.4, size=2) - rng.normal(size=n)
    centre, width = rng.normal(scale=0.5, size=n), 10 ** rng.uniform(-3, 0, n)
    return h, g, centre - width, centre + width


def _reference(h, g, lo, hi):
    n = g.shape[0]
    c = np.concatenate([np.eye(n), -np.eye(n)], axis=1)
    return quadprog.solve_qp(h, -g, c, np.concatenate([lo, -hi]))[0]


def _batch(problems, dtype):
    return [jnp.asarray(np.stack(x), dtype) for x in zip(*problems)]


@pytest.fixture(scope="module")
def problems():
    rng = np.random.default_rng(7)
    return [_problem(rng) for _ in range(1000)]


def test_matches_reference_solver_float64(problems, x64):
    h, g, lo, hi = _batch(problems, jnp.float64)
    sol = jax.jit(jax.vmap(lambda *a: qp.solve_box_qp(*a, iterations=25)))(h, g, lo, hi)
    ref = np.stack([_reference(*p) for p in problems])
    width = np.asarray(hi - lo).max(axis=1, keepdims=True)
    assert np.max(np.abs(np.asarray(sol.u) - ref) / width) < 1e-5


def test_converges_within_default_iterations_float32(problems):
    h, g, lo, hi = _batch(problems, jnp.float32)
    sol = jax.jit(jax.vmap(qp.solve_box_qp))(h, g, lo, hi)
    ref = np.stack([_reference(*p) for p in problems])

    def objective(u):
        h64, g64 = np.asarray(h, np.float64), np.asarray(g, np.float64)
        return 0.5 * np.einsum("bi,bij,bj->b", u, h64, u) + np.einsum("bi,bi->b", g64, u)

    excess = (objective(np.asarray(sol.u, np.float64)) - objective(ref)) / np.maximum(np.abs(objective(ref)), 1e-6)
    assert np.percentile(excess, 99) < 1e-4 and np.max(excess) < 1e-3
    assert np.all(np.isfinite(np.asarray(sol.u)))


@pytest.mark.parametrize("iterations", [1, 2, 4, 10])
def test_every_iterate_is_inside_the_box(problems, iterations):
    h, g, lo, hi = _batch(problems, jnp.float32)
    u = np.asarray(jax.jit(jax.vmap(lambda *a: qp.solve_box_qp(*a, iterations=iterations).u))(h, g, lo, hi))
    assert np.all(u >= np.asarray(lo)) and np.all(u <= np.asarray(hi))


def test_degenerate_and_pinned_boxes_give_the_pinned_value():
    h = jnp.eye(4) * 2.0 + 0.5
    g = jnp.asarray([1.0, -3.0, 0.5, 0.0])
    lo = jnp.asarray([0.2, -1.0, 0.0, -1.0])
    hi = jnp.asarray([0.2, 1.0, 0.0, 1.0])  # two inputs pinned (lo == hi), as when a damper stops v
    sol = jax.jit(qp.solve_box_qp)(h, g, lo, hi)
    assert float(sol.u[0]) == float(lo[0]) and float(sol.u[2]) == 0.0
    grads = jax.jit(jax.grad(lambda g: jnp.sum(qp.solve_box_qp(h, g, lo, hi).u ** 2)))(g)
    assert np.all(np.isfinite(np.asarray(grads)))


def test_gradient_matches_finite_differences(x64):
    """Differentiating the unrolled iterations gives the solution's derivative (strictly
    complementary problem: two bounds active, two inputs free)."""
    rng = np.random.default_rng(3)
    jbar = rng.normal(size=(2, 4))
    h = jnp.asarray(np.diag([1.0, 0.5, 2.0, 1.0]) + 5.0 * jbar.T @ jbar)
    lo, hi = jnp.full(4, -0.3), jnp.full(4, 0.3)

    @jax.jit
    def f(g):
        return qp.solve_box_qp(h, g, lo, hi, iterations=30).u @ jnp.asarray([1.0, -2.0, 0.5, 3.0])

    g0 = jnp.asarray([2.0, -0.1, 0.2, -3.0])
    u0 = np.asarray(jax.jit(lambda g: qp.solve_box_qp(h, g, lo, hi, iterations=30).u)(g0))
    assert np.sum(np.isclose(np.abs(u0), 0.3, atol=1e-9)) == 2  # the premise: two bounds active
    grad = np.asarray(jax.jit(jax.grad(f))(g0))
    eps = 1e-6
    fd = np.array([(f(g0.at[i].add(eps)) - f(g0.at[i].add(-eps))) / (2 * eps) for i in range(4)])
    np.testing.assert_allclose(grad, fd, atol=1e-5)

    # ... and with respect to the bounds and H (the active bounds move the solution one for one).
    @jax.jit
    def k(h, lo, hi):
        return qp.solve_box_qp(h, g0, lo, hi, iterations=30).u @ jnp.asarray([1.0, -2.0, 0.5, 3.0])

    grads = jax.jit(jax.grad(k, argnums=(0, 1, 2)))(h, lo, hi)
    for arg, value in enumerate((h, lo, hi)):
        flat = np.asarray(value).ravel()
        fd = []
        for i in range(flat.size):
            step = np.zeros_like(flat)
            step[i] = eps
            args = [h, lo, hi]
            args[arg] = jnp.asarray((flat + step).reshape(value.shape))
            up = k(*args)
            args[arg] = jnp.asarray((flat - step).reshape(value.shape))
            fd.append((up - k(*args)) / (2 * eps))
        np.testing.assert_allclose(np.asarray(grads[arg]).ravel(), fd, atol=1e-5)
