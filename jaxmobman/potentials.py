r"""The three families of potential functions P(q) and their indicators (paper sections 3 and 5).

Each constraint has a scalar potential to be *minimised* through the redundancy and an indicator
that the arbitration compares with its thresholds. The constraints, in their default priority:

==================  ==================================  =====================================
constraint          potential P(q)                       indicator
==================  ==================================  =====================================
``obstacle``        low-obstacle repulsion of O_p        smallest platform clearance [m]
``joint_limit_qb1`` C² barrier (or bowl) on qb1          distance of qb1 to its nearest limit [rad]
``joint_limit_qb2`` C² barrier (or bowl) on qb2          distance of qb2 to its nearest limit [rad]
``manipulability``  :math:`-\tfrac12\log(w^2 w_b^2)`     :math:`\min(w, |w_b|)` (or w of :math:`\bar J`)
==================  ==================================  =====================================

Obstacles are low points: only the platform disc must avoid them, the arm passes over. The
bracketed forms are the 2006 form's (:class:`PotentialParams` ``joint_barrier`` and
``arm_manipulability`` off).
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
    r"""Low-obstacle potential :math:`P_{obs}(q) = \sum_k \varphi(c_k)` of the platform."""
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


def joint_limit_barrier(robot: Robot, q: jax.Array, influence: jax.Array) -> jax.Array:
    r"""C² barriers (2,) on the arm joints: :math:`\varphi` of :func:`obstacle_barrier` on each limit's margin.

    .. math::
       P_j = \varphi(q_j - q_j^{lo}) + \varphi(q_j^{hi} - q_j),\qquad
       \varphi(m) = \frac{d_J}{3}\left(\frac{(d_J - m)_+}{d_J}\right)^3,\qquad
       \left|\frac{\partial P_j}{\partial q_j}\right| = \left(\frac{(d_J - m)_+}{d_J}\right)^2

    with :math:`d_J` = ``influence`` [rad] (``Gains.joint_influence``, less than the half-range, so
    at most one limit is within reach). Zero at mid-range, C² everywhere (the paper asks for C²
    potentials), with a gradient that grows monotonically towards each limit and on beyond it.
    **Scaling:** the gradient is 1 [1/rad · rad] at the limit, the obstacle barrier's gradient at
    contact, so :math:`K\nabla P` is then of the order of the joint's rated speed (1 rad/s), and it
    is :math:`((d_J - m_{on})/d_J)^2` = 0.17 at the activation margin :math:`m_{on}` = 0.35 rad
    (defaults), of the order of the manipulability gradient there, not 50 times it.
    """
    margin_lo = q[0:2] - robot.joint_limits[:, 0]
    margin_hi = robot.joint_limits[:, 1] - q[0:2]
    return obstacle_barrier(margin_lo, influence) + obstacle_barrier(margin_hi, influence)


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
    """The shape parameters of the potentials (``influence`` and ``joint_influence`` traced, from
    :class:`~jaxmobman.Gains`; the two switches static, from the controller)."""

    influence: jax.Array  # () [m] d_0, clearance beyond which P_obs = 0
    joint_influence: jax.Array | float = 0.6  # () [rad] d_J of the joint-limit barrier
    joint_barrier: bool = False  # C² barrier (True) or the bowl s²/max(1 - s², floor) (False)
    arm_manipulability: bool = False  # manipulability indicator min(w, w_b) (True) or w (False)


def joint_limit_potential(robot: Robot, q: jax.Array, params: PotentialParams) -> jax.Array:
    """The joint-limit potentials (2,) the parameters select: barrier or bowl."""
    if params.joint_barrier:
        return joint_limit_barrier(robot, q, params.joint_influence)
    return joint_limit_bowl(robot, q)


def potentials(robot: Robot, q: jax.Array, obstacles: jax.Array, mask: jax.Array, params: PotentialParams) -> jax.Array:
    """All four potentials (4,) at q, in the order of :data:`CONSTRAINTS`."""
    p_obs = obstacle_potential(robot, q, obstacles, mask, params.influence)
    p_jl = joint_limit_potential(robot, q, params)
    p_w = manipulability_potential(robot, q)
    return jnp.stack([p_obs, p_jl[0], p_jl[1], p_w])


def arm_manipulability(robot: Robot, q: jax.Array) -> jax.Array:
    r"""The arm's own manipulability :math:`|w_b| = l_1 l_2 |\sin q_{b2}|` [m²]: 0 stretched or folded."""
    return robot.link_lengths[0] * robot.link_lengths[1] * jnp.abs(jnp.sin(q[1]))


def manipulability_indicator(w: jax.Array, w_arm: jax.Array, params: PotentialParams) -> jax.Array:
    r"""The manipulability constraint's indicator: :math:`w` of :math:`\bar J` (2006 form), or
    :math:`\min(w, |w_b|)`, which also falls as the arm stretches: the platform keeps :math:`\bar J`
    of full rank (w stays near 1.3) while the arm's own singularity takes the platform's forward
    motion out of the null space."""
    return jnp.minimum(w, w_arm) if params.arm_manipulability else w


def indicators(robot: Robot, q: jax.Array, clearance: jax.Array, params: PotentialParams) -> jax.Array:
    """The four indicators (4,): min clearance [m], joint margins [rad], manipulability.

    For each, a *low* value is the dangerous side.
    """
    margin = joint_limit_margin(robot, q)
    w = manipulability_indicator(manipulability(robot, q), arm_manipulability(robot, q), params)
    return jnp.stack([jnp.min(clearance), margin[0], margin[1], w])


# --------------------------------------------------------------------------------------------------
# Values and hand-derived gradients in scalar form (the controller's fast path)
# --------------------------------------------------------------------------------------------------


class PotentialTerms(NamedTuple):
    r"""Every potential, its gradient and the geometry behind the indicators, at one configuration.

    The gradients are derived by hand (checked against ``jax.jacobian`` of :func:`potentials` in
    the tests). Only their non-zero partials are kept: the obstacle potential depends on (x, y),
    the bowls on their own joint, and manipulability on (qb1, qb2) only, since
    :math:`\det(\bar J \bar J^T)` is invariant to the platform pose.
    """

    p_obstacle: jax.Array  # () P_obs
    p_joint: tuple[jax.Array, jax.Array]  # bowls on qb1, qb2
    p_manipulability: jax.Array  # () P_w
    d_obstacle: tuple[jax.Array, jax.Array]  # dP_obs/dx, dP_obs/dy [1/m * m]
    d_joint: tuple[jax.Array, jax.Array]  # dP_j/dq_j [1/rad]
    d_manipulability: tuple[jax.Array, jax.Array]  # dP_w/dqb1, dP_w/dqb2 [1/rad]
    manipulability: jax.Array  # () w = sqrt(det(J̄ J̄^T))
    arm_manipulability: jax.Array  # () |w_b| = l1 l2 |sin qb2|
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
    :math:`\det(\bar J\bar J^T) = \sum_{i<j} (\bar J_{:,i} \times \bar J_{:,j})^2` of the six 2x2
    minors, which are (with :math:`E = l_1 + l_2`, mount m, heading h, all world-frame vectors)
    :math:`l_1\times l_2,\ -E\cdot h,\ E\times m,\ -l_2\cdot h,\ l_2\times(m + l_1),\ (m+E)\cdot h`;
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

    p_joint, d_joint = [], []
    for j in range(2 if params.joint_barrier else 0):
        # C² barriers: P = phi(q - lo) + phi(hi - q), dP/dq = -x_lo^2 + x_hi^2.
        dj = params.joint_influence
        x_lo = jnp.maximum(dj - (q[j] - robot.joint_limits[j, 0]), 0.0) / dj
        x_hi = jnp.maximum(dj - (robot.joint_limits[j, 1] - q[j]), 0.0) / dj
        p_joint.append(dj / 3.0 * (x_lo**3 + x_hi**3))
        d_joint.append(x_hi * x_hi - x_lo * x_lo)
    for j in range(0 if params.joint_barrier else 2):
        # Joint-limit bowls (2006 form here): P = s^2 / max(1 - s^2, floor), s = (q - mid) / half.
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
        arm_manipulability=jnp.abs(w_arm),
        clearance=clearance,
        normal_x=nx,
        normal_y=ny,
        slope=slope,
    )
