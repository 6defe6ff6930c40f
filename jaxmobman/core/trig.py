r"""Sines and cosines that vectorise on XLA's CPU backend.

XLA's CPU backend lowers ``sin`` and ``cos`` to calls of the C library's scalar ``sinf`` and
``cosf``, one element at a time, inside the fused kernels of the step; the kernels that hold one
are then only partly vectorised. The kinematics and the plant take about 25 of them per control
step (three angles of the arm, and the heading, chord and mid-angle of each actuator substep).
:func:`sincos` evaluates both in a handful of elementwise operations that XLA fuses and vectorises
with their neighbours:

- **Range reduction** (Cody and Waite): :math:`k = \mathrm{round}(2x/\pi)`,
  :math:`r = x - k\,\pi/2` with :math:`\pi/2` split in three parts, the first of them exact in 8
  bits, so :math:`k\,p_1` is exact for :math:`|k| < 2^{16}`; :math:`|r| \le \pi/4`.
- **Polynomials** on :math:`[-\pi/4, \pi/4]` (the minimax coefficients of Cephes' ``sinf`` and
  ``cosf``), then the quadrant :math:`k \bmod 4` swaps them and sets their signs.

In float32 the absolute error is at most :math:`10^{-7}` (about 1.5 units in the last place away
from the zeros) for :math:`|x| \le 10^4`, against the C library's :math:`3 \cdot 10^{-8}`
(``tests/test_trig.py`` checks it against float64). The angles of a rollout stay far inside
that range. Other dtypes (float64 under ``jax_enable_x64``, for the derivative checks) take
``jnp.sin`` and ``jnp.cos`` as they are. The derivative is the exact one of the functions approximated
(``d sin = cos dx``, ``d cos = -sin dx``), by a ``custom_jvp``, not the polynomial's own.

``benchmarks/profile_sweep.py`` counts the sines and cosines left in the sweep program: none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: pi/2 = P1 + P2 + P3, P1 with 8 significant bits (Cephes' DP1..DP3 for pi/4, doubled).
_P1, _P2, _P3 = 1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8
_TWO_OVER_PI = float(np.float32(2.0 / np.pi))
#: sin r = r + r z (S1 + z (S2 + z S3)), z = r^2, on |r| <= pi/4 (Cephes sinf).
_S1, _S2, _S3 = -1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4
#: cos r = 1 - z/2 + z^2 (C1 + z (C2 + z C3)) (Cephes cosf).
_C1, _C2, _C3 = 4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5
#: Below these |a|, sin(a)/a is its Taylor series to a^8: relative error < 3e-11 in float32 (below
#: 0.5), below float64's rounding (below 1e-3).
_SINC_SERIES_FLOAT32, _SINC_SERIES_OTHER = 0.5, 1e-3


def _reduced(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _P1) - k * _P2) - k * _P3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * _S3))
    c = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * _C3))
    quadrant = k.astype(jnp.int32)
    swap = (quadrant & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where((quadrant & 2) == 2, -sin, sin)
    cos = jnp.where(((quadrant + 1) & 2) == 2, -cos, cos)
    return sin, cos


@jax.custom_jvp
def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)``, elementwise; vectorisable polynomials in float32 (see the module)."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    return _reduced(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x: jax.Array) -> jax.Array:
    """``sin x`` by :func:`sincos` (XLA merges the reduction with a cosine of the same angle)."""
    return sincos(x)[0]


def cos(x: jax.Array) -> jax.Array:
    """``cos x`` by :func:`sincos`."""
    return sincos(x)[1]


def sin_over(a: jax.Array) -> jax.Array:
    """``sin(a)/a``, 1 at 0, smooth (its Taylor series below ``|a|`` = 0.5 in float32, 1e-3 in
    other dtypes; the quotient above)."""
    a = jnp.asarray(a)
    small = jnp.abs(a) < (_SINC_SERIES_FLOAT32 if a.dtype == jnp.float32 else _SINC_SERIES_OTHER)
    a2 = a * a
    series = 1.0 - a2 / 6.0 * (1.0 - a2 / 20.0 * (1.0 - a2 / 42.0 * (1.0 - a2 / 72.0)))
    safe = jnp.where(small, jnp.ones_like(a), a)  # no 0/0 in the branch not taken, nor in its gradient
    return jnp.where(small, series, sin(safe) / safe)
