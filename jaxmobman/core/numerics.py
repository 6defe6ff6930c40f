"""Safe math for gradients (norms, divisions, square roots near zero) and ordered reductions."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# --------------------------------------------------------------------------------------------------
# Safe math: finite values and finite gradients at singular points
# --------------------------------------------------------------------------------------------------


def safe_sqrt(x: jax.Array, tiny: float = 1e-12) -> jax.Array:
    """sqrt(x) for x >= 0 whose gradient stays finite at 0 (it is 0 there)."""
    positive = x > tiny
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v: jax.Array, axis: int = -1, tiny: float = 1e-12) -> jax.Array:
    """Euclidean norm along ``axis`` with a finite (zero) gradient at the origin."""
    return safe_sqrt(jnp.sum(v * v, axis=axis), tiny)


def safe_div(num: jax.Array, den: jax.Array, tiny: float = 1e-12) -> jax.Array:
    """``num / den``, 0 where ``|den| <= tiny``, with finite gradients everywhere."""
    ok = jnp.abs(den) > tiny
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def unstack(x: jax.Array) -> tuple[jax.Array, ...]:
    """The entries of a vector as a tuple of scalars, read by one ``split``.

    Indexing a vector ``x[i]`` at many places costs little forward, but in reverse mode each index
    becomes a vector of zeros holding one cotangent, and all of them are summed; read once with
    this, the cotangents are gathered by one concatenation.
    """
    return tuple(jnp.squeeze(part, 0) for part in jnp.split(x, x.shape[0]))


def ordered_sum(x: jax.Array, axis: int = 0) -> jax.Array:
    """Sum along ``axis`` by a fixed pairwise tree of elementwise additions.

    XLA on CPU may vectorise a reduction differently for another batch size or sharding, which
    changes the rounding; this sum's order depends only on the length of ``axis``, so a scenario
    gives bitwise the same result whatever batch, chunk or device it runs in (and pairwise
    summation is also more accurate than a running sum).
    """
    x = jnp.moveaxis(jnp.asarray(x), axis, 0)
    if x.shape[0] == 0:
        return jnp.zeros(x.shape[1:], x.dtype)
    while x.shape[0] > 1:
        if x.shape[0] % 2:
            x = jnp.concatenate([x, jnp.zeros_like(x[:1])], axis=0)
        x = x[0::2] + x[1::2]
    return x[0]


def ordered_mean(x: jax.Array, axis: int = 0) -> jax.Array:
    """Mean along ``axis`` with the fixed summation order of :func:`ordered_sum`."""
    return ordered_sum(x, axis) / jnp.shape(x)[axis]


def perp(v: jax.Array) -> jax.Array:
    """Rotate a planar vector (..., 2) by +90 degrees: (x, y) -> (-y, x)."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)
