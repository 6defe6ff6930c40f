"""A matrix-form reference of the paper's potentials and indicators (a test oracle)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman.constraints.names import FAR
from jaxmobman.core import trig
from jaxmobman.core.numerics import perp, safe_div, safe_norm
from jaxmobman.model.kinematics import jacobian_bar, manipulability
from jaxmobman.model.robot import Robot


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
    w_arm = robot.link_lengths[0] * robot.link_lengths[1] * trig.sin(q[1])
    return -0.5 * jnp.log(gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0] + eps) - 0.5 * jnp.log(w_arm**2 + eps)


class PotentialParams(NamedTuple):
    """The shape parameters of the potentials (``influence`` and ``joint_influence`` traced, from
    :class:`~jaxmobman.Gains`; the two switches static, from the controller)."""

    influence: jax.Array  # () [m] d_0, clearance beyond which P_obs = 0
    joint_influence: jax.Array | float = 0.6  # () [rad] d_J of the joint-limit barrier
    joint_barrier: bool = False  # C² barrier (True) or the bowl s²/max(1 - s², floor) (False)
    arm_manipulability: bool = False  # manipulability indicator min(w, w_b) (True) or w (False)


def potential_params(gains, joint_barrier: bool = False, arm_manipulability: bool = False) -> PotentialParams:
    """The potentials' shape parameters of ``gains`` (a :class:`~jaxmobman.model.gains.Gains`), with the
    controller's two static switches."""
    return PotentialParams(gains.obstacle_influence, gains.joint_influence, joint_barrier, arm_manipulability)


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
    return robot.link_lengths[0] * robot.link_lengths[1] * jnp.abs(trig.sin(q[1]))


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
