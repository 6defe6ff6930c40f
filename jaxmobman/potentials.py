r"""The three families of potential functions P(q) and their indicators (paper sections 3 and 5).

Each constraint has a scalar potential to be *minimised* through the redundancy and an indicator
that the arbitration compares with its thresholds. The constraints, in their default priority:

==================  ==================================  =====================================
constraint          potential P(q)                       indicator
==================  ==================================  =====================================
``obstacle``        low-obstacle repulsion of O_p        smallest platform clearance [m]
``joint_limit_qb1`` bowl on qb1                          distance of qb1 to its nearest limit [rad]
``joint_limit_qb2`` bowl on qb2                          distance of qb2 to its nearest limit [rad]
``manipulability``  :math:`-\tfrac12\log(w^2 w_b^2)`     manipulability w of :math:`\bar J`
==================  ==================================  =====================================

Obstacles are low points: only the platform disc must avoid them, the arm passes over.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman._util import ordered_sum, perp, safe_div, safe_norm, safe_sqrt
from jaxmobman.kinematics import ArmTerms, jacobian_bar, manipulability
from jaxmobman.robot import Robot

#: Constraint names, in the order of every per-constraint array in the package.
CONSTRAINTS = ("obstacle", "joint_limit_qb1", "joint_limit_qb2", "manipulability")
OBSTACLE, JOINT_LIMIT_QB1, JOINT_LIMIT_QB2, MANIPULABILITY = range(4)
N_CONSTRAINTS = len(CONSTRAINTS)

#: Clearance reported for a masked (absent) obstacle [m]; far beyond any influence distance.
FAR = 1e3


class ObstacleGeometry(NamedTuple):
    """Platform-to-obstacle geometry, one row per obstacle (K obstacles)."""

    clearance: jax.Array  # (K,) [m] |O_p - o_k| - platform_radius; FAR where masked
    normal: jax.Array  # (K, 2) unit vector from obstacle k to O_p (0 where they coincide)


def obstacle_geometry(robot: Robot, q: jax.Array, obstacles: jax.Array, mask: jax.Array) -> ObstacleGeometry:
    """Clearances and normals of the platform disc to point obstacles (K, 2) [m], world frame."""
    diff = q[None, 2:4] - obstacles  # (K, 2)
    dist = safe_norm(diff)  # (K,)
    normal = safe_div(diff, dist[:, None])
    clearance = jnp.where(mask, dist - robot.platform_radius, FAR)
    return ObstacleGeometry(clearance, normal)


def obstacle_barrier(clearance: jax.Array, influence: jax.Array) -> jax.Array:
    r"""Per-obstacle repulsion :math:`\varphi(c)` [m] of a clearance c [m].

    .. math::
       \varphi(c) = \frac{d_0}{3}\left(\frac{(d_0 - c)_+}{d_0}\right)^3,\qquad
       \varphi'(c) = -\left(\frac{(d_0 - c)_+}{d_0}\right)^2

    zero beyond the influence distance :math:`d_0` and C^2 there (the paper asks for a C^2
    potential), with a unit gradient at contact (c = 0) that keeps growing inside a collision.
    Its scale is deliberate: :math:`K \nabla P` is then a speed of order the platform's rated
    one near contact, so the gain K and :math:`\alpha_{max}` (not a stiff barrier saturating
    :math:`\alpha_{scale}` at every step) set how hard the platform is pushed.
    """
    x = jnp.maximum(influence - clearance, 0.0) / influence
    return influence / 3.0 * x**3


def obstacle_potential(robot: Robot, q: jax.Array, obstacles: jax.Array, mask: jax.Array, influence):
    """Low-obstacle potential :math:`P_{obs}(q) = \\sum_k \\varphi(c_k)` of the platform."""
    geom = obstacle_geometry(robot, q, obstacles, mask)
    return jnp.sum(obstacle_barrier(geom.clearance, influence))


def tangential_direction(normal: jax.Array, sign: jax.Array) -> jax.Array:
    """Unit tangent (K, 2) to each obstacle's level sets: ``sign_k * rot90(n_k)``."""
    return sign[:, None] * perp(normal)


def choose_tangent_sign(normal: jax.Array, travel: jax.Array) -> jax.Array:
    r"""Side on which to go around each obstacle: +1 (counter-clockwise about it) or -1.

    The tangent :math:`t_k = s_k\,\mathrm{rot}_{+90}(n_k)`, with :math:`n_k` the unit vector from
    obstacle k to the platform centre, gets the sign :math:`s_k = \mathrm{sign}(\mathrm{rot}_{+90}(n_k)
    \cdot d)` that makes it point along the travel direction d (the filtered operator velocity, or
    the platform heading when the operator is still); an exact tie picks +1. The controller
    freezes :math:`s_k` while obstacle k is within the influence distance, so the side chosen on
    approach is kept and the platform never dithers between the two ways round.
    """
    return jnp.where(perp(normal) @ travel >= 0.0, 1.0, -1.0)


def joint_limit_bowl(robot: Robot, q: jax.Array, floor: float = 0.05) -> jax.Array:
    r"""Bowls (2,) on the arm joints, maximal around the joint limits (paper section 5).

    With :math:`s_j = (q_j - \bar q_j)/h_j` (mid-range :math:`\bar q_j`, half-range :math:`h_j`):
    :math:`P_j = s_j^2 / \max(1 - s_j^2, \text{floor})`: 0 at mid-range, 1 at 71 % of the
    half-range, rising steeply to :math:`1/\text{floor}` at the limits, and finite beyond them.
    """
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    s = (q[0:2] - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
    return s**2 / jnp.maximum(1.0 - s**2, floor)


def joint_limit_margin(robot: Robot, q: jax.Array) -> jax.Array:
    """Distance (2,) [rad] of each arm joint to its nearest limit (negative beyond it)."""
    return jnp.minimum(q[0:2] - robot.joint_limits[:, 0], robot.joint_limits[:, 1] - q[0:2])


def manipulability_potential(robot: Robot, q: jax.Array, eps: float = 1e-4) -> jax.Array:
    r"""Singularity-avoidance potential; minimising it maximises manipulability (paper section 5).

    .. math::
       P_w = -\tfrac12 \log\left(\det(\bar J \bar J^T) + \epsilon\right)
             -\tfrac12 \log\left(w_b^2 + \epsilon\right), \qquad w_b = l_1 l_2 \sin q_{b2}

    The first term is the manipulability of the whole system. The second, the arm's own
    manipulability, is there because the arm's singularity (stretched or folded, qb2 = 0 or pi)
    leaves :math:`\bar J` of full rank (the platform still moves the end-effector both ways)
    while removing the platform's forward motion from the null space: with the arm stretched the
    redundancy can no longer move the platform back from an obstacle ahead.
    """
    jb = jacobian_bar(robot, q)
    gram = jb @ jb.T
    w_arm = robot.link_lengths[0] * robot.link_lengths[1] * jnp.sin(q[1])
    return -0.5 * jnp.log(gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0] + eps) - 0.5 * jnp.log(w_arm**2 + eps)


class PotentialParams(NamedTuple):
    """The shape parameters of the potentials (traced; taken from :class:`~jaxmobman.Gains`)."""

    influence: jax.Array  # () [m] d_0, clearance beyond which P_obs = 0


def potentials(robot: Robot, q: jax.Array, obstacles: jax.Array, mask: jax.Array, params: PotentialParams) -> jax.Array:
    """All four potentials (4,) at q, in the order of :data:`CONSTRAINTS`."""
    p_obs = obstacle_potential(robot, q, obstacles, mask, params.influence)
    p_jl = joint_limit_bowl(robot, q)
    p_w = manipulability_potential(robot, q)
    return jnp.stack([p_obs, p_jl[0], p_jl[1], p_w])


def indicators(robot: Robot, q: jax.Array, clearance: jax.Array) -> jax.Array:
    """The four indicators (4,): min clearance [m], joint margins [rad], manipulability w.

    For each, a *low* value is the dangerous side.
    """
    margin = joint_limit_margin(robot, q)
    return jnp.stack([jnp.min(clearance), margin[0], margin[1], manipulability(robot, q)])


# --------------------------------------------------------------------------------------------------
# Values and hand-derived gradients in scalar form (the controller's fast path)
# --------------------------------------------------------------------------------------------------


class PotentialTerms(NamedTuple):
    """Every potential, its gradient and the geometry behind the indicators, at one configuration.

    The gradients are derived by hand (checked against ``jax.jacobian`` of :func:`potentials` in
    the tests). Only their non-zero partials are kept: the obstacle potential depends on (x, y),
    the bowls on their own joint, and manipulability on (qb1, qb2) only, since
    :math:`\\det(\bar J \bar J^T)` is invariant to the platform pose.
    """

    p_obstacle: jax.Array  # () P_obs
    p_joint: tuple[jax.Array, jax.Array]  # bowls on qb1, qb2
    p_manipulability: jax.Array  # () P_w
    d_obstacle: tuple[jax.Array, jax.Array]  # dP_obs/dx, dP_obs/dy [1/m * m]
    d_joint: tuple[jax.Array, jax.Array]  # dP_j/dq_j [1/rad]
    d_manipulability: tuple[jax.Array, jax.Array]  # dP_w/dqb1, dP_w/dqb2 [1/rad]
    manipulability: jax.Array  # () w = sqrt(det(J̄ J̄^T))
    clearance: jax.Array  # (K,) [m], FAR where masked
    normal_x: jax.Array  # (K,) unit vector from each obstacle to O_p, x
    normal_y: jax.Array  # (K,) ... y
    slope: jax.Array  # (K,) dφ/dc of each obstacle (<= 0)

    @property
    def values(self) -> jax.Array:
        """The four potentials (4,) in the order of :data:`CONSTRAINTS`."""
        return jnp.stack([self.p_obstacle, self.p_joint[0], self.p_joint[1], self.p_manipulability])

    def gradient(self) -> jax.Array:
        """Jacobian (4, 7) of the potentials with respect to q, rows in the order of :data:`CONSTRAINTS`."""
        zero = jnp.zeros_like(self.p_obstacle)
        rows = [
            [zero, zero, self.d_obstacle[0], self.d_obstacle[1], zero, zero, zero],
            [self.d_joint[0], zero, zero, zero, zero, zero, zero],
            [zero, self.d_joint[1], zero, zero, zero, zero, zero],
            [self.d_manipulability[0], self.d_manipulability[1], zero, zero, zero, zero, zero],
        ]
        return jnp.stack([jnp.stack(r) for r in rows])


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def potential_terms(
    robot: Robot,
    q: jax.Array,
    arm: ArmTerms,
    obstacles: jax.Array,
    mask: jax.Array,
    params: PotentialParams,
    floor: float = 0.05,
    eps: float = 1e-4,
) -> PotentialTerms:
    r"""The values of :func:`potentials` with their gradients, written on scalars.

    Manipulability uses the Cauchy-Binet form
    :math:`\det(ar Jar J^T) = \sum_{i<j} (ar J_{:,i} 	imes ar J_{:,j})^2` of the six 2x2
    minors, which are (with :math:`E = l_1 + l_2`, mount m, heading h, all world-frame vectors)
    :math:`l_1	imes l_2,\ -E\cdot h,\ E	imes m,\ -l_2\cdot h,\ l_2	imes(m + l_1),\ (m+E)\cdot h`;
    each minor's derivative follows from :math:`\partial l_i/\partial q = \mathrm{rot}_{90}(l_i)`.
    The first minor is the arm's own :math:`w_b = l_1 l_2 \sin q_{b2}`.
    """
    # Obstacles: P_obs = sum_k phi(c_k), dP/dp = sum_k phi'(c_k) n_k.
    dx = q[2] - obstacles[:, 0]
    dy = q[3] - obstacles[:, 1]
    dist = safe_sqrt(dx * dx + dy * dy)
    nx, ny = safe_div(dx, dist), safe_div(dy, dist)
    clearance = jnp.where(mask, dist - robot.platform_radius, FAR)
    d0 = params.influence
    x = jnp.maximum(d0 - clearance, 0.0) / d0
    slope = -(x * x)
    p_obs = ordered_sum(d0 / 3.0 * x**3)  # fixed order: the same bits in any batch or sharding
    d_obs = (ordered_sum(slope * nx), ordered_sum(slope * ny))

    # Joint-limit bowls: P = s^2 / max(1 - s^2, floor), s = (q - mid) / half.
    p_joint, d_joint = [], []
    for j in range(2):
        lo, hi = robot.joint_limits[j, 0], robot.joint_limits[j, 1]
        half = 0.5 * (hi - lo)
        s = (q[j] - 0.5 * (lo + hi)) / half
        room = 1.0 - s * s
        inside = room > floor
        den = jnp.where(inside, room, floor)  # = max(room, floor), and a safe divisor
        p_joint.append(s * s / den)
        d_joint.append(2.0 * s / jnp.where(inside, den * den, floor) / half)

    # Manipulability: the six minors of J̄ and their derivatives in qb1, qb2.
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
    d_minors_1 = (0.0, -e_cross_h, -e_dot_m, -l2_cross_h, -l2_dot_m, e_cross_h)
    d_minors_2 = (l1_dot_l2, -l2_cross_h, -l2_dot_m, -l2_cross_h, -l2_dot_m - l1_dot_l2, l2_cross_h)
    det = sum(m * m for m in minors)
    w_arm = minors[0]
    p_w = -0.5 * jnp.log(det + eps) - 0.5 * jnp.log(w_arm * w_arm + eps)
    d_det = [2.0 * sum(m * d for m, d in zip(minors, dm)) for dm in (d_minors_1, d_minors_2)]
    d_w = (
        -0.5 * d_det[0] / (det + eps),
        -0.5 * d_det[1] / (det + eps) - w_arm * l1_dot_l2 / (w_arm * w_arm + eps),
    )
    return PotentialTerms(
        p_obstacle=p_obs,
        p_joint=tuple(p_joint),
        p_manipulability=p_w,
        d_obstacle=d_obs,
        d_joint=tuple(d_joint),
        d_manipulability=d_w,
        manipulability=safe_sqrt(det),
        clearance=clearance,
        normal_x=nx,
        normal_y=ny,
        slope=slope,
    )
