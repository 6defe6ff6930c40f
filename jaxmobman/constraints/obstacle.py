r"""Platform obstacle avoidance: the smallest clearance of the platform disc to a point obstacle."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxmobman.constraints.base import Bounds, Context
from jaxmobman.core.numerics import ordered_sum, safe_div
from jaxmobman.model.setpoint import approach_ramp


@dataclasses.dataclass(frozen=True)
class ObstacleConstraint:
    r"""Indicator: the smallest clearance [m] (``Gains.obstacle_on`` / ``obstacle_off``).

    Damper: the platform closes obstacle k's clearance :math:`c_k` at :math:`-(n_k\cdot h)\,v`
    (the platform's rotation moves no clearance, O_p being the disc's centre), so with
    :math:`\rho(c)` the ramp from 1 at ``obstacle_on`` to 0 at ``obstacle_stop``,
    :math:`v \le u_{max,v}\,\rho(c_k)/|n_k\cdot h|` for each obstacle ahead (:math:`n_k\cdot h < 0`)
    and :math:`v \ge -u_{max,v}\,\rho(c_k)/|n_k\cdot h|` behind: the velocity damper of whole-body
    QP controllers, :math:`\dot c_k \ge -u_{max,v}\,\rho(c_k)`.

    Potential: the low-obstacle repulsion :math:`P_{obs} = \sum_k \varphi(c_k)` of the platform
    centre, :math:`\varphi` the C² barrier of :func:`~jaxmobman.constraints.reference.obstacle_barrier`
    (influence ``Gains.obstacle_influence``); its gradient
    :math:`\partial P/\partial(x, y) = \sum_k \varphi'(c_k)\,n_k`. :meth:`slopes` gives the
    :math:`\varphi'(c_k)` the paper's tangential component is made of.
    """

    name: str = "obstacle"

    def indicator(self, ctx: Context) -> jax.Array:
        return jnp.min(ctx.clearance)

    def thresholds(self, gains) -> tuple[jax.Array, jax.Array]:
        return gains.obstacle_on, gains.obstacle_off

    def damper(self, ctx: Context) -> Bounds:
        robot, gains = ctx.robot, ctx.gains
        v_max = robot.u_max[2]
        reach = v_max * approach_ramp(ctx.clearance, gains.obstacle_stop, gains.obstacle_on)  # (K,)
        n_dot_h = ctx.n_dot_h
        along = jnp.abs(n_dot_h)
        room = jnp.where(along * v_max > reach, safe_div(reach, along), v_max)  # (K,)
        v_hi = jnp.min(jnp.where(n_dot_h < 0.0, room, v_max))
        v_lo = -jnp.min(jnp.where(n_dot_h > 0.0, room, v_max))
        u_max = robot.u_max
        return Bounds(
            jnp.stack([-u_max[0], -u_max[1], v_lo, -u_max[3]]), jnp.stack([u_max[0], u_max[1], v_hi, u_max[3]])
        )

    def _x(self, ctx: Context) -> jax.Array:
        d0 = ctx.gains.obstacle_influence
        return jnp.maximum(d0 - ctx.clearance, 0.0) / d0  # (K,) depth into the influence, in [0, 1]

    def potential(self, ctx: Context) -> jax.Array:
        d0 = ctx.gains.obstacle_influence
        return ordered_sum(d0 / 3.0 * self._x(ctx) ** 3)  # fixed order: the same bits in any batch or sharding

    def slopes(self, ctx: Context) -> jax.Array:
        """(K,) :math:`\\varphi'(c_k) = -x_k^2 \\le 0`, zero beyond the influence and where masked."""
        x = self._x(ctx)
        return -(x * x)

    def gradient(self, ctx: Context) -> tuple:
        slope = self.slopes(ctx)
        return (0.0, 0.0, ordered_sum(slope * ctx.normal_x), ordered_sum(slope * ctx.normal_y), 0.0, 0.0, 0.0)
