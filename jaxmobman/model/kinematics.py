r"""Kinematics of the mobile manipulator (paper section 2.1, eqs. 1-2, Remark 1).

Conventions: ``q = [qb1, qb2, x, y, theta, phi_r, phi_l]`` (7,), ``u = [qb1_dot, qb2_dot, v, omega]``
(4,), end-effector ``xi = [x_EE, y_EE]`` (2,) in the world frame [m].

.. math::
   \xi = f(q) = O_p + R(\theta) m + l_1 e(\theta + q_{b1}) + l_2 e(\theta + q_{b1} + q_{b2}),
   \quad e(a) = (\cos a, \sin a)

with ``m`` the arm mount in the platform frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman.core import trig
from jaxmobman.core.numerics import perp, safe_sqrt
from jaxmobman.model.robot import Robot


class ArmTerms(NamedTuple):
    """World-frame geometry of the arm at one configuration, as scalars (one sin/cos per angle).

    The controller's fast path works on these scalars instead of small matrices: under ``vmap``
    every operation on them is elementwise over the scenario axis, which XLA fuses into a few
    vectorised loops (the *Performance* guide).
    """

    c: jax.Array  # cos(theta)
    s: jax.Array  # sin(theta)
    mx: jax.Array  # arm mount R(theta) m, x [m]
    my: jax.Array  # arm mount, y [m]
    l1x: jax.Array  # link 1 vector l1 e(theta + qb1), x [m]
    l1y: jax.Array
    l2x: jax.Array  # link 2 vector l2 e(theta + qb1 + qb2), x [m]
    l2y: jax.Array


def arm_terms(robot: Robot, q: jax.Array) -> ArmTerms:
    """The :class:`ArmTerms` of configuration ``q`` (7,)."""
    theta = q[4]
    a1 = theta + q[0]
    a2 = a1 + q[1]
    s, c = trig.sincos(theta)
    s1, c1 = trig.sincos(a1)
    s2, c2 = trig.sincos(a2)
    m0, m1 = robot.arm_mount[0], robot.arm_mount[1]
    l1, l2 = robot.link_lengths[0], robot.link_lengths[1]
    return ArmTerms(
        c=c,
        s=s,
        mx=c * m0 - s * m1,
        my=s * m0 + c * m1,
        l1x=l1 * c1,
        l1y=l1 * s1,
        l2x=l2 * c2,
        l2y=l2 * s2,
    )


def end_effector_xy(q: jax.Array, arm: ArmTerms) -> tuple[jax.Array, jax.Array]:
    """End-effector position as two scalars ``(x_EE, y_EE)`` [m] from :func:`arm_terms`."""
    return q[2] + arm.mx + arm.l1x + arm.l2x, q[3] + arm.my + arm.l1y + arm.l2y


def jbar_columns(arm: ArmTerms) -> tuple[tuple[jax.Array, jax.Array], ...]:
    r"""The four columns of :math:`\bar J` (eq. 2) as ``(x, y)`` scalar pairs.

    ``d xi/d qb1 = perp(l_1 + l_2)``, ``d xi/d qb2 = perp(l_2)``, the heading
    ``(cos theta, sin theta)`` (for v) and ``d xi/d theta = perp(m + l_1 + l_2)`` (for omega).
    """
    d_qb2 = (-arm.l2y, arm.l2x)
    d_qb1 = (-arm.l1y - arm.l2y, arm.l1x + arm.l2x)
    d_theta = (d_qb1[0] - arm.my, d_qb1[1] + arm.mx)
    return d_qb1, d_qb2, (arm.c, arm.s), d_theta


def arm_vectors(robot: Robot, q: jax.Array):
    """World-frame vectors of the mount, link 1 and link 2 (each (2,)) and the heading."""
    a = arm_terms(robot, q)
    return (
        jnp.stack([a.mx, a.my]),
        jnp.stack([a.l1x, a.l1y]),
        jnp.stack([a.l2x, a.l2y]),
        jnp.stack([a.c, a.s]),
    )


def end_effector(robot: Robot, q: jax.Array) -> jax.Array:
    """End-effector position ``xi = f(q)`` (2,) [m], world frame (paper section 2.1)."""
    mount, link1, link2, _ = arm_vectors(robot, q)
    return q[2:4] + mount + link1 + link2


def input_matrix(robot: Robot, q: jax.Array) -> jax.Array:
    r"""``S(q_p)`` (7, 4) with :math:`\dot q = S(q_p) u` (paper section 2.1).

    Rows: arm joints take ``qb_dot`` directly; ``x_dot = v cos(theta)``, ``y_dot = v sin(theta)``,
    ``theta_dot = omega``; the wheels roll without slipping:
    ``phi_r_dot = (v + b omega)/r``, ``phi_l_dot = (v - b omega)/r``.
    """
    theta = q[4]
    r, b = robot.wheel_radius, robot.half_track
    zero = jnp.zeros_like(theta)
    one = jnp.ones_like(theta)
    rows = [
        [one, zero, zero, zero],
        [zero, one, zero, zero],
        [zero, zero, trig.cos(theta), zero],
        [zero, zero, trig.sin(theta), zero],
        [zero, zero, zero, one],
        [zero, zero, one / r, b / r],
        [zero, zero, one / r, -b / r],
    ]
    return jnp.stack([jnp.stack(row) for row in rows])


def jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    r"""``J(q) = \partial f / \partial q`` (2, 7) (paper eq. 1); the wheel-angle columns are zero."""
    mount, link1, link2, _ = arm_vectors(robot, q)
    d_qb2 = perp(link2)
    d_qb1 = perp(link1) + d_qb2
    d_theta = perp(mount) + d_qb1
    eye = jnp.eye(2, dtype=q.dtype)
    zeros = jnp.zeros((2, 2), dtype=q.dtype)
    return jnp.concatenate([d_qb1[:, None], d_qb2[:, None], eye, d_theta[:, None], zeros], axis=1)


def jacobian_bar(robot: Robot, q: jax.Array) -> jax.Array:
    r"""``\bar J(q) = J(q) S(q_p)`` (2, 4), so that :math:`\dot\xi = \bar J u` (paper eq. 2).

    Columns: ``[d xi/d qb1, d xi/d qb2, heading (cos theta, sin theta), d xi/d theta]``; built
    directly rather than as the product, which is the same matrix with fewer operations.
    """
    mount, link1, link2, heading = arm_vectors(robot, q)
    d_qb2 = perp(link2)
    d_qb1 = perp(link1) + d_qb2
    d_theta = perp(mount) + d_qb1
    return jnp.stack([d_qb1, d_qb2, heading, d_theta], axis=1)


def manipulability(robot: Robot, q: jax.Array) -> jax.Array:
    r"""Manipulability :math:`w = \sqrt{\det(\bar J \bar J^T)}` of the whole system [m/s per unit u].

    Zero when :math:`\bar J` loses rank; its square root has a finite gradient there.
    """
    jb = jacobian_bar(robot, q)
    return safe_sqrt(_det2(jb @ jb.T))


def _det2(a: jax.Array) -> jax.Array:
    """Determinant of a 2x2 matrix in closed form."""
    return a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]


def _mx_inverse(mx: jax.Array) -> jax.Array:
    """M_x^{-1} (4, 4) from a (4,) diagonal or a (4, 4) symmetric positive-definite weight."""
    if mx.ndim == 1:
        return jnp.diag(1.0 / mx)
    return jnp.linalg.inv(mx)


def weighted_pinv(
    jbar: jax.Array,
    mx: jax.Array,
    sigma_floor: float | jax.Array = 1e-2,
    damping: float | jax.Array = 1e-2,
) -> jax.Array:
    r"""Weighted pseudo-inverse :math:`\bar J^\star_{M_x}` (4, 2) of ``jbar`` (2, 4) (Remark 1).

    .. math::
       \bar J^\star_{M_x} = M_x^{-1} \bar J^T (\bar J M_x^{-1} \bar J^T + \lambda^2 I)^{-1}

    With :math:`\lambda = 0` this is the paper's formula exactly: a right inverse of
    :math:`\bar J` giving the minimum :math:`M_x`-norm solution. Near a singularity the damping
    switches on smoothly (Nakamura & Hanafusa style): with :math:`\sigma^2` the smallest eigenvalue
    of :math:`A = \bar J M_x^{-1} \bar J^T` (the squared smallest weighted singular value),
    :math:`\lambda^2 = \text{damping}^2 (1 - \sigma^2/\sigma_f^2)^2` for :math:`\sigma < \sigma_f`
    (``sigma_floor``) and 0 above, so the result is exact wherever the system is well
    conditioned and stays bounded (norm at most ~1/(2 damping)) at a singularity.

    Args:
      jbar: (2, 4) the reduced Jacobian.
      mx: (4,) diagonal or (4, 4) symmetric positive-definite weight :math:`M_x`.
      sigma_floor: smallest weighted singular value below which damping starts.
      damping: maximum damping :math:`\lambda`, reached at an exact singularity.
    """
    mx_inv = _mx_inverse(mx)
    b = mx_inv @ jbar.T  # (4, 2)
    a = jbar @ b  # (2, 2) symmetric positive semi-definite
    half_trace = 0.5 * (a[0, 0] + a[1, 1])
    radius = safe_sqrt(0.25 * (a[0, 0] - a[1, 1]) ** 2 + a[0, 1] * a[1, 0])
    sigma2 = jnp.maximum(half_trace - radius, 0.0)  # smallest eigenvalue of A
    shortfall = jnp.clip(1.0 - sigma2 / sigma_floor**2, 0.0, 1.0)
    lam2 = (damping * shortfall) ** 2
    a = a + lam2 * jnp.eye(2, dtype=a.dtype)
    det = _det2(a)
    a_inv = jnp.stack([jnp.stack([a[1, 1], -a[0, 1]]), jnp.stack([-a[1, 0], a[0, 0]])]) / det
    return b @ a_inv


def redundant_solution(jstar: jax.Array, jbar: jax.Array, xi_dot: jax.Array, u0: jax.Array) -> jax.Array:
    r"""Paper eq. 3: :math:`u = \bar J^\sharp \dot\xi + (I - \bar J^\sharp \bar J) u_0` (4,).

    Every u giving the end-effector velocity ``xi_dot`` (2,) when :math:`\bar J^\sharp` is a
    right inverse; ``u0`` (4,) is free and only moves the system in the null space of :math:`\bar J`.
    """
    return jstar @ xi_dot + u0 - jstar @ (jbar @ u0)


def weighted_pinv_rows(
    columns: tuple[tuple[jax.Array, jax.Array], ...],
    mx: jax.Array,
    sigma_floor: float | jax.Array = 1e-2,
    damping: float | jax.Array = 1e-2,
) -> tuple[tuple[jax.Array, jax.Array], ...]:
    r""":func:`weighted_pinv` in scalar form: the four rows of :math:`\bar J^\star_{M_x}` as pairs.

    The same formula (and the same smooth damping) for a diagonal :math:`M_x` (``mx`` (4,)),
    written on the scalar entries: ``columns`` are :func:`jbar_columns`. Row k is
    :math:`m_k^{-1} \bar J_{:,k}^T A^{-1}` with :math:`A = \sum_k m_k^{-1} \bar J_{:,k} \bar J_{:,k}^T + \lambda^2 I`.
    """
    inv_m = [1.0 / mx[k] for k in range(4)]
    b = [(inv_m[k] * columns[k][0], inv_m[k] * columns[k][1]) for k in range(4)]
    a00 = sum(b[k][0] * columns[k][0] for k in range(4))
    a01 = sum(b[k][0] * columns[k][1] for k in range(4))
    a11 = sum(b[k][1] * columns[k][1] for k in range(4))
    radius = safe_sqrt(0.25 * (a00 - a11) ** 2 + a01 * a01)
    sigma2 = jnp.maximum(0.5 * (a00 + a11) - radius, 0.0)
    lam2 = (damping * jnp.clip(1.0 - sigma2 / sigma_floor**2, 0.0, 1.0)) ** 2
    a00, a11 = a00 + lam2, a11 + lam2
    inv_det = 1.0 / (a00 * a11 - a01 * a01)
    return tuple(((bx * a11 - by * a01) * inv_det, (by * a00 - bx * a01) * inv_det) for bx, by in b)


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


class Minors(NamedTuple):
    r"""The six 2x2 minors of :math:`\bar J` and their derivatives in qb1 and qb2 (scalars)."""

    minors: tuple  # (6,) l1 x l2, -E.h, E x m, -l2.h, l2 x (m + l1), (m + E).h
    d_qb1: tuple  # (6,) d minor / d qb1
    d_qb2: tuple  # (6,) d minor / d qb2
    l1_dot_l2: jax.Array  # () d w_b / d qb2, w_b = l1 x l2 = minors[0]


def manipulability_minors(arm: ArmTerms) -> Minors:
    r"""The minors of :math:`\bar J` behind :math:`w = \sqrt{\det(\bar J\bar J^T)}`, on scalars.

    Cauchy-Binet: :math:`\det(\bar J\bar J^T) = \sum_{i<j} (\bar J_{:,i} \times \bar J_{:,j})^2`,
    the six minors being (with :math:`E = l_1 + l_2`, mount m, heading h, all world-frame vectors)
    :math:`l_1\times l_2,\ -E\cdot h,\ E\times m,\ -l_2\cdot h,\ l_2\times(m + l_1),\ (m+E)\cdot h`;
    each minor's derivative follows from :math:`\partial l_i/\partial q = \mathrm{rot}_{90}(l_i)`.
    The first minor is the arm's own :math:`w_b = l_1 l_2 \sin q_{b2}`. None depends on the
    platform's pose: :math:`\det(\bar J \bar J^T)` is invariant to it.
    """
    hx, hy = arm.c, arm.s
    ex, ey = arm.l1x + arm.l2x, arm.l1y + arm.l2y
    e_cross_h, l2_cross_h = _cross(ex, ey, hx, hy), _cross(arm.l2x, arm.l2y, hx, hy)
    e_dot_m, l2_dot_m = ex * arm.mx + ey * arm.my, arm.l2x * arm.mx + arm.l2y * arm.my
    l1_dot_l2 = arm.l1x * arm.l2x + arm.l1y * arm.l2y
    minors = (
        _cross(arm.l1x, arm.l1y, arm.l2x, arm.l2y),
        -(ex * hx + ey * hy),
        _cross(ex, ey, arm.mx, arm.my),
        -(arm.l2x * hx + arm.l2y * hy),
        _cross(arm.l2x, arm.l2y, arm.mx + arm.l1x, arm.my + arm.l1y),
        (arm.mx + ex) * hx + (arm.my + ey) * hy,
    )
    d_qb1 = (0.0, -e_cross_h, -e_dot_m, -l2_cross_h, -l2_dot_m, e_cross_h)
    d_qb2 = (l1_dot_l2, -l2_cross_h, -l2_dot_m, -l2_cross_h, -l2_dot_m - l1_dot_l2, l2_cross_h)
    return Minors(minors, d_qb1, d_qb2, l1_dot_l2)
