r"""Small box-constrained quadratic programmes, solved inside jitted, vmapped and differentiated code.

.. math::
   \min_u \tfrac12 u^T H u + g^T u \quad\text{s.t.}\quad l \le u \le h,

with H (n, n) symmetric positive definite and n small (4: the inputs of this robot). Every
constraint of the whole-body QP controllers of :mod:`jaxmobman.controllers` bounds one input (see
:mod:`jaxmobman.dampers`), so after the task slack is eliminated their QP has exactly this form.

The solver is a primal-dual interior-point method with Mehrotra's predictor-corrector and a
fixed number of iterations, written on lists of scalars (so ``vmap`` over scenarios gives
elementwise operations over the batch, the fast layout on CPU). :func:`solve_box_qp` is
differentiated implicitly: its reverse pass solves one linear system, the KKT conditions of the
last iterate differentiated (the relaxed complementarity :math:`y z = \mu` of the interior point,
as qpax does), :math:`(H + D)\,\bar w = \bar u` with :math:`D = y_l/z_l + y_u/z_u`; the
iterations themselves are not unrolled (their reverse pass compiled in 12 s against 1.4 s for
the forward solve here). :func:`solve_box_qp_rows` is the unrolled form.
It starts at the box's centre and keeps every iterate strictly inside the box (a fraction
:data:`TO_BOUNDARY` of the step to the boundary): **the bounds hold whatever the number of
iterations**; only optimality improves with them. A box narrower than :data:`MIN_WIDTH` is
widened to it about its centre for the iterations, so the interior exists; the result is clipped
into the given box.

The problem is scaled by the largest diagonal entry of H before the iterations (the solution is
unchanged), so the multipliers start at the scale of the problem whatever the units of H and g.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

#: Default number of interior-point iterations (measured: the gap on the controllers' problems
#: falls below 1e-6 of the objective's scale within it; see tests/test_qp.py).
ITERATIONS = 10
#: Fraction of the step to the boundary taken at each iteration.
TO_BOUNDARY = 0.99
#: Narrowest box the interior-point method solves in [input units]; narrower ones are widened.
MIN_WIDTH = 2e-6


class BoxQPSolution(NamedTuple):
    """The solution of :func:`solve_box_qp` and the certificate of its optimality."""

    u: jax.Array  # (n,) minimiser, inside [lo, hi] (the given box, also where it was widened)
    y_lower: jax.Array  # (n,) multipliers of u >= lo (scaled problem)
    y_upper: jax.Array  # (n,) multipliers of u <= hi (scaled problem)
    gap: jax.Array  # () mean complementarity y z at the end (scaled problem)
    residual: jax.Array  # () max |H u + g - y_lower + y_upper| at the end (scaled problem)


def _interior_box(lo, hi):
    """``(lo, hi, floor)`` of the box the iterations run in (scalars or arrays alike): widened to
    :data:`MIN_WIDTH` about its centre where narrower, and the smallest distance to a bound the
    iterations use (float rounding can put u exactly on a bound near convergence: 1/0)."""
    mid, half = 0.5 * (lo + hi), jnp.maximum(0.5 * (hi - lo), 0.5 * MIN_WIDTH)
    return mid - half, mid + half, 1e-6 * half


def _ldl(h: list[list[jax.Array]]) -> tuple[list[list[jax.Array]], list[jax.Array]]:
    """LDLᵀ factors of a small SPD matrix given as rows of scalars: (L by rows, 1/D)."""
    n = len(h)
    low = [[None] * n for _ in range(n)]
    inv_d = [None] * n
    d = [None] * n
    for j in range(n):
        dj = h[j][j] - sum((low[j][k] * low[j][k] * d[k] for k in range(j)), 0.0)
        d[j] = jnp.maximum(dj, 1e-12 * jnp.abs(h[j][j]) + 1e-30)
        inv_d[j] = 1.0 / d[j]
        for i in range(j + 1, n):
            low[i][j] = (h[i][j] - sum((low[i][k] * low[j][k] * d[k] for k in range(j)), 0.0)) * inv_d[j]
    return low, inv_d


def _ldl_solve(low, inv_d, b: list[jax.Array]) -> list[jax.Array]:
    n = len(b)
    z = [None] * n
    for i in range(n):
        z[i] = b[i] - sum((low[i][k] * z[k] for k in range(i)), 0.0)
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = z[i] * inv_d[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0.0)
    return x


def _max_step(values: list[jax.Array], directions: list[jax.Array]) -> jax.Array:
    """Largest step in [0, 1] keeping every ``value + step * direction`` >= 0 (values > 0)."""
    step = jnp.ones_like(values[0])
    for v, dv in zip(values, directions):
        falling = dv < 0.0
        step = jnp.minimum(step, jnp.where(falling, -v / jnp.where(falling, dv, -1.0), 1.0))
    return step


def solve_box_qp_rows(
    h: list[list[jax.Array]],
    g: list[jax.Array],
    lo: list[jax.Array],
    hi: list[jax.Array],
    iterations: int = ITERATIONS,
) -> BoxQPSolution:
    """:func:`solve_box_qp` on rows of scalars: ``h`` n lists of n scalars, ``g``, ``lo``, ``hi``
    lists of n scalars. The controllers' fast form."""
    n = len(g)
    scale = 1.0 / jnp.maximum(jnp.max(jnp.stack([h[i][i] for i in range(n)])), 1e-30)
    h = [[h[i][j] * scale for j in range(n)] for i in range(n)]
    g = [gi * scale for gi in g]
    box = (lo, hi)
    lo, hi, floor = (list(x) for x in zip(*(_interior_box(a, b) for a, b in zip(lo, hi))))
    mid = [0.5 * (a + b) for a, b in zip(lo, hi)]

    def gradient(u):
        return [sum((h[i][j] * u[j] for j in range(n)), g[i]) for i in range(n)]

    def iteration(_, carry):
        u, yl, yu = (list(c) for c in carry)
        zl = [jnp.maximum(u[i] - lo[i], floor[i]) for i in range(n)]
        zu = [jnp.maximum(hi[i] - u[i], floor[i]) for i in range(n)]
        rl = [1.0 / z for z in zl]
        ru = [1.0 / z for z in zu]
        mu = sum((yl[i] * zl[i] + yu[i] * zu[i] for i in range(n)), 0.0) / (2 * n)
        hd = [[h[i][j] + (yl[i] * rl[i] + yu[i] * ru[i] if i == j else 0.0) for j in range(n)] for i in range(n)]
        low, inv_d = _ldl(hd)
        grad = gradient(u)
        # Predictor: the affine-scaling direction (centring 0).
        du = _ldl_solve(low, inv_d, [-x for x in grad])
        dyl = [-yl[i] - yl[i] * rl[i] * du[i] for i in range(n)]
        dyu = [-yu[i] + yu[i] * ru[i] * du[i] for i in range(n)]
        step = _max_step(zl + zu + yl + yu, du + [-x for x in du] + dyl + dyu)
        mu_aff = sum(
            ((zl[i] + step * du[i]) * (yl[i] + step * dyl[i]) + (zu[i] - step * du[i]) * (yu[i] + step * dyu[i]))
            for i in range(n)
        ) / (2 * n)
        sigma = (mu_aff / jnp.maximum(mu, 1e-30)) ** 3
        # Corrector: centring sigma mu and the second-order term of the complementarity.
        cl = [sigma * mu - du[i] * dyl[i] for i in range(n)]
        cu = [sigma * mu + du[i] * dyu[i] for i in range(n)]
        du2 = _ldl_solve(low, inv_d, [-grad[i] + cl[i] * rl[i] - cu[i] * ru[i] for i in range(n)])
        dyl2 = [cl[i] * rl[i] - yl[i] - yl[i] * rl[i] * du2[i] for i in range(n)]
        dyu2 = [cu[i] * ru[i] - yu[i] + yu[i] * ru[i] * du2[i] for i in range(n)]
        step = TO_BOUNDARY * _max_step(zl + zu + yl + yu, du2 + [-x for x in du2] + dyl2 + dyu2)
        u = [jnp.clip(u[i] + step * du2[i], lo[i], hi[i]) for i in range(n)]
        yl = [jnp.maximum(yl[i] + step * dyl2[i], 1e-30) for i in range(n)]
        yu = [jnp.maximum(yu[i] + step * dyu2[i], 1e-30) for i in range(n)]
        return tuple(u), tuple(yl), tuple(yu)

    ones = tuple(jnp.ones_like(m) for m in mid)
    u, yl, yu = jax.lax.fori_loop(0, iterations, iteration, (tuple(mid), ones, ones))
    u = [jnp.clip(u[i], box[0][i], box[1][i]) for i in range(n)]  # the given box, even where widened
    zl = [u[i] - lo[i] for i in range(n)]
    zu = [hi[i] - u[i] for i in range(n)]
    gap = sum((yl[i] * zl[i] + yu[i] * zu[i] for i in range(n)), 0.0) / (2 * n)
    grad = gradient(list(u))
    residual = jnp.max(jnp.abs(jnp.stack([grad[i] - yl[i] + yu[i] for i in range(n)])))
    return BoxQPSolution(jnp.stack(u), jnp.stack(yl), jnp.stack(yu), gap, residual)


def _rows(h, g, lo, hi):
    n = g.shape[-1]
    return [[h[i, j] for j in range(n)] for i in range(n)], [g[i] for i in range(n)], list(lo), list(hi)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _solve(h, g, lo, hi, iterations):
    return solve_box_qp_rows(*_rows(h, g, lo, hi), iterations)


def _solve_fwd(h, g, lo, hi, iterations):
    sol = _solve(h, g, lo, hi, iterations)
    # The curvature of each bound's barrier at the last iterate, in the units of h (the solver
    # scaled the problem by 1 / max diag h).
    scale = jnp.maximum(jnp.max(jnp.diagonal(h)), 1e-30)
    inner_lo, inner_hi, floor = _interior_box(lo, hi)
    zl = jnp.maximum(sol.u - inner_lo, floor)
    zu = jnp.maximum(inner_hi - sol.u, floor)
    return sol, (h, sol.u, scale * sol.y_lower / zl, scale * sol.y_upper / zu)


def _solve_bwd(iterations, res, cotangent):
    del iterations
    h, u, d_lower, d_upper = res
    u_bar = cotangent.u  # the multipliers, gap and residual are reported, not differentiated
    n = u.shape[-1]
    rows = [[h[i, j] + (d_lower[i] + d_upper[i] if i == j else 0.0) for j in range(n)] for i in range(n)]
    low, inv_d = _ldl(rows)
    w = jnp.stack(_ldl_solve(low, inv_d, [u_bar[i] for i in range(n)]))
    return -jnp.outer(w, u), -w, d_lower * w, d_upper * w


_solve.defvjp(_solve_fwd, _solve_bwd)


def solve_box_qp(
    h: jax.Array, g: jax.Array, lo: jax.Array, hi: jax.Array, iterations: int = ITERATIONS
) -> BoxQPSolution:
    r"""Minimise :math:`\tfrac12 u^T H u + g^T u` over the box ``lo <= u <= hi``.

    Args:
      h: (n, n) symmetric positive definite.
      g: (n,) linear term.
      lo, hi: (n,) bounds, ``lo <= hi`` (a narrower box than :data:`MIN_WIDTH` is widened).
      iterations: fixed number of interior-point iterations (static).

    Returns:
      :class:`BoxQPSolution`; ``u`` is inside the box at every iteration count. Only ``u`` is
      differentiated (implicitly, see the module docstring); the other fields are reports.
    """
    return _solve(h, g, lo, hi, iterations)
