r"""Kinematics of the mobile manipulator (paper section 2.1, eqs. 1-2, Remark 1).

Conventions: ``q = [qb1, qb2, x, y, theta, phi_r, phi_l]`` (7,), ``u = [qb1_dot, qb2_dot, v, omega]``
(4,), end-effector ``xi = [x_EE, y_EE]`` (2,) in the world frame [m].

.. math::
   \xi = f(q) = O_p + R(\theta) m + l_1 e(\theta + q_{b1}) + l_2 e(\theta + q_{b1} + q_{b2}),
   \quad e(a) = (\cos a, \sin a)

with ``m`` the arm mount in the platform frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmobman._util import perp, safe_sqrt
from jaxmobman.robot import Robot


def _arm_vectors(robot: Robot, q: jax.Array):
    """World-frame vectors of the mount, link 1 and link 2 (each (2,)); one sin/cos per angle."""
    theta = q[4]
    a1 = theta + q[0]
    a2 = a1 + q[1]
    c, s = jnp.cos(theta), jnp.sin(theta)
    mount = jnp.stack(
        [c * robot.arm_mount[0] - s * robot.arm_mount[1], s * robot.arm_mount[0] + c * robot.arm_mount[1]]
    )
    link1 = robot.link_lengths[0] * jnp.stack([jnp.cos(a1), jnp.sin(a1)])
    link2 = robot.link_lengths[1] * jnp.stack([jnp.cos(a2), jnp.sin(a2)])
    return mount, link1, link2, jnp.stack([c, s])


def end_effector(robot: Robot, q: jax.Array) -> jax.Array:
    """End-effector position ``xi = f(q)`` (2,) [m], world frame (paper section 2.1)."""
    mount, link1, link2, _ = _arm_vectors(robot, q)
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
        [zero, zero, jnp.cos(theta), zero],
        [zero, zero, jnp.sin(theta), zero],
        [zero, zero, zero, one],
        [zero, zero, one / r, b / r],
        [zero, zero, one / r, -b / r],
    ]
    return jnp.stack([jnp.stack(row) for row in rows])


def jacobian(robot: Robot, q: jax.Array) -> jax.Array:
    r"""``J(q) = \partial f / \partial q`` (2, 7) (paper eq. 1); the wheel-angle columns are zero."""
    mount, link1, link2, _ = _arm_vectors(robot, q)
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
    mount, link1, link2, heading = _arm_vectors(robot, q)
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
