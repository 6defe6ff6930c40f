"""Cotangent fences: a gate that stops selected cotangents in a backward pass."""

from __future__ import annotations

import contextlib
import contextvars
from typing import Any

import jax
import jax.numpy as jnp

# --------------------------------------------------------------------------------------------------
# Cotangent fences (reverse mode on XLA's CPU backend)
# --------------------------------------------------------------------------------------------------

_FENCE_GATE: contextvars.ContextVar = contextvars.ContextVar("jaxmobman_fence_gate", default=None)


@contextlib.contextmanager
def cotangent_fences(gate: jax.Array):
    """Turn :func:`cotangent_fence` on while a function is traced inside this block.

    ``gate`` is a boolean scalar, the same for every scenario and unknown to XLA until the program
    runs: derive it from the differentiated parameters, not from a constant (XLA would fold the
    fence away). Where it is false the fenced tangents are NaN: make it false only where the
    gradient is not finite anyway (:func:`jaxmobman.tune.problem.batch_loss` uses "every parameter is
    finite").
    """
    token = _FENCE_GATE.set(gate)
    try:
        yield
    finally:
        _FENCE_GATE.reset(token)


def cotangent_fence(tree: Any) -> Any:
    """``tree`` unchanged; differentiated inside :func:`cotangent_fences`, its tangents (in reverse
    mode, its cotangents) pass through a ``lax.cond``, so XLA computes each of them once.

    XLA's CPU fusion recomputes a value in every kernel that reads it. In the reverse pass a
    cotangent read by many others (those of the pseudo-inverse's entries) was so recomputed in
    kernels of a thousand operations each; the conditional makes it a buffer. The values, and the
    program outside differentiation, are the same; an ``optimization_barrier`` does not do this
    (XLA's CPU pipeline removes it before fusing). Non-float leaves pass as they are.
    """
    gate = _FENCE_GATE.get()
    if gate is None:
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    floats = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)]
    if not floats:
        return tree
    fenced = _fence([leaves[i] for i in floats], gate)
    for i, x in zip(floats, fenced):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


@jax.custom_jvp
def _fence(xs: list, gate: jax.Array) -> list:
    return xs


@_fence.defjvp
def _fence_jvp(primals, tangents):
    (xs, gate), (ts, _) = primals, tangents
    # Two branches that both passed their operand through would be folded away by JAX; the other
    # one, taken only where the gate is false, makes the tangents NaN (linear in them, so that the
    # cotangents are NaN too in reverse mode).
    return xs, jax.lax.cond(gate, lambda t: t, lambda t: [x * jnp.nan for x in t], ts)
