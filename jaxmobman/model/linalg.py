r"""The two linear-algebra forms the paper's control law is written in, once.

:meth:`jaxmobman.PaperController.law_terms` writes the paper's terms (operational term, redundancy
term, tangential term) a single time, on the few operations that differ between:

- :data:`SCALAR` (the fast form, :class:`ScalarForm`): a matrix is a tuple of rows of scalars and
  every product is written out, so ``vmap`` over scenarios gives elementwise operations that XLA
  fuses into a few vectorised loops (tiny matrices innermost are slow on CPU). A partial known to
  be zero when the program is traced is the Python number ``0.0`` and is skipped (:func:`add`,
  :func:`mul`), as a hand-written sparse product would. The constraints' gradients are their
  hand-derived :meth:`~jaxmobman.constraints.Constraint.gradient`.
- :data:`MATRIX` (the reference form, :class:`MatrixForm`): :math:`\bar J` (2, 4),
  :math:`\bar J^\star` (4, 2), :math:`I - \bar J^\star\bar J` (4, 4) and :math:`S` (7, 4) as arrays,
  the gradients by ``jax.jacobian`` of the constraints' potentials. Readable, the form the paper
  writes, and the one the fast form is tested against (``tests/test_fast_path.py``).

As :func:`~jaxmobman.model.kinematics.weighted_pinv` and
:func:`~jaxmobman.model.kinematics.weighted_pinv_rows` are the same pseudo-inverse in the two forms.
Vectors (u, ξ̇) are arrays in both; only matrices and gradients differ.
"""

from __future__ import annotations

import functools
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from jaxmobman.core.fences import cotangent_fence
from jaxmobman.core.numerics import unstack
from jaxmobman.model.kinematics import (
    ArmTerms,
    arm_terms,
    input_matrix,
    jacobian_bar,
    jbar_columns,
    weighted_pinv,
    weighted_pinv_rows,
)
from jaxmobman.model.robot import Robot


def is_zero(x) -> bool:
    """Whether ``x`` is a zero known when the program is traced (a Python number)."""
    return isinstance(x, (int, float)) and x == 0


def mul(a, b):
    """``a * b``, or the Python zero if either is one."""
    return 0.0 if is_zero(a) or is_zero(b) else a * b


def add(*terms):
    """The sum of ``terms`` left to right, known zeros skipped (the Python zero if all are)."""
    kept = [t for t in terms if not is_zero(t)]
    return functools.reduce(lambda x, y: x + y, kept) if kept else 0.0


def _stack(entries) -> jax.Array:
    arrays = [e for e in entries if not is_zero(e)]
    like = jnp.zeros_like(arrays[0]) if arrays else jnp.zeros(())
    return jnp.stack([like if is_zero(e) else e for e in entries])


class Form(Protocol):
    """A linear-algebra form of the control law (see the module docstring)."""

    name: str

    def configuration(self, q: jax.Array) -> Any:
        """``q`` (7,) as the law reads it: scalars (indexed ``q[i]``) or the array."""

    def pseudo_inverse(self, robot: Robot, gains, q: jax.Array, arm: ArmTerms) -> tuple[Any, Any, Any]:
        r"""``(jbar, jstar, null)``: :math:`\bar J`, :math:`\bar J^\star_{M_x}` and :math:`I - \bar J^\star \bar J`."""

    def rows(self, matrix) -> tuple:
        """The rows of a (n, 2) matrix as (x, y) pairs."""

    def matvec(self, matrix, x: jax.Array) -> jax.Array:
        """``matrix @ x`` as an array."""

    def vecmat(self, x, matrix) -> jax.Array:
        """``x @ matrix`` as an array."""

    def input_gradients(self, constraints, ctx, make_context) -> Any:
        r"""Every constraint's :math:`\nabla^T P_i\,S` (C, 4), in the form's representation."""

    def blend(self, weights: jax.Array, gradients) -> Any:
        r""":math:`\sum_i w_i \nabla^T P_i S` (4,), in the form's representation (``vecmat`` takes it)."""


class ScalarForm:
    """Matrices as tuples of rows of scalars (see the module docstring)."""

    name = "scalar"

    def configuration(self, q):
        # One read of q: in reverse mode its cotangents are gathered once (core.numerics.unstack).
        return q if isinstance(q, tuple) else unstack(q)

    def pseudo_inverse(self, robot, gains, q, arm):
        cols = jbar_columns(arm)
        jbar = tuple(tuple(cols[j][k] for j in range(4)) for k in range(2))
        jstar = weighted_pinv_rows(cols, gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)
        null = tuple(
            tuple(float(i == j) - (jstar[i][0] * jbar[0][j] + jstar[i][1] * jbar[1][j]) for j in range(4))
            for i in range(4)
        )
        # Read by most of the law: in reverse mode their cotangents are computed once (a gradient
        # of the tuning loss 15-25 % faster here; core.fences.cotangent_fence).
        return cotangent_fence((jbar, jstar, null))

    def rows(self, matrix):
        return matrix

    def matvec(self, matrix, x):
        return _stack([add(*(mul(row[j], x[j]) for j in range(len(row)))) for row in matrix])

    def vecmat(self, x, matrix):
        n = len(matrix[0])
        return _stack([add(*(mul(x[i], matrix[i][j]) for i in range(len(matrix)))) for j in range(n)])

    def input_gradients(self, constraints, ctx, make_context):
        del make_context
        return tuple(project_inputs(c.gradient(ctx), ctx.robot, ctx.arm) for c in constraints)

    def blend(self, weights, gradients):
        return tuple(add(*(mul(weights[c], g[j]) for c, g in enumerate(gradients))) for j in range(4))


def project_inputs(grad, robot: Robot, arm: ArmTerms) -> tuple:
    r""":math:`\nabla^T P\,S` (4 scalars) of a gradient ``grad`` (7 partials in q; Python zeros skipped).

    :math:`S` (eq. of section 2.1, :func:`~jaxmobman.model.kinematics.input_matrix`): the arm joints
    take their rates, :math:`\dot x = v\cos\theta`, :math:`\dot y = v\sin\theta`,
    :math:`\dot\theta = \omega`, and the wheels :math:`(v \pm b\omega)/r`.
    """
    g = tuple(grad[i] for i in range(7))
    inv_r, b_r = 1.0 / robot.wheel_radius, robot.half_track / robot.wheel_radius
    v = add(mul(g[2], arm.c), mul(g[3], arm.s), mul(g[5], inv_r), mul(g[6], inv_r))
    omega = add(g[4], mul(g[5], b_r), mul(mul(g[6], b_r), -1.0))
    return (g[0], g[1], v, omega)


class MatrixForm:
    """Matrices as arrays, gradients by autodiff (see the module docstring)."""

    name = "matrix"

    def configuration(self, q):
        return q

    def pseudo_inverse(self, robot, gains, q, arm):
        del arm
        jbar = jacobian_bar(robot, q)  # (2, 4)
        jstar = weighted_pinv(jbar, gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)  # (4, 2)
        return jbar, jstar, jnp.eye(4, dtype=q.dtype) - jstar @ jbar

    def rows(self, matrix):
        return tuple((matrix[i, 0], matrix[i, 1]) for i in range(matrix.shape[0]))

    def matvec(self, matrix, x):
        return matrix @ x

    def vecmat(self, x, matrix):
        return x @ matrix

    def input_gradients(self, constraints, ctx, make_context):
        def values(q):
            at = make_context(q, arm_terms(ctx.robot, q))
            return jnp.stack([c.potential(at) for c in constraints])

        return jax.jacobian(values)(ctx.q) @ input_matrix(ctx.robot, ctx.q)  # (C, 7) @ (7, 4)

    def blend(self, weights, gradients):
        return weights @ gradients


#: The fast form of the control law.
SCALAR = ScalarForm()
#: The reference (matrix) form.
MATRIX = MatrixForm()
