r"""Arm joint limits: one constraint per joint, on its distance to the nearest limit."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxmobman.constraints.base import Bounds, Context
from jaxmobman.model.setpoint import approach_ramp


@dataclasses.dataclass(frozen=True)
class JointLimitConstraint:
    r"""Indicator: the margin [rad] of arm joint ``joint`` (0 for qb1, 1 for qb2) to its nearest
    limit (``Gains.joint_margin_on`` / ``joint_margin_off``).

    Damper: the joint may move towards its lower limit at :math:`u_{max,j}\,\rho(q_j - q_j^{lo})` at
    most and towards its upper limit likewise, :math:`\rho` the ramp from 1 at ``joint_margin_on``
    to 0 at ``joint_stop``.

    Potential (``barrier=True``): the C² barrier
    :math:`\varphi(q_j - q_j^{lo}) + \varphi(q_j^{hi} - q_j)` of
    :func:`~jaxmobman.constraints.reference.joint_limit_barrier`, zero beyond ``Gains.joint_influence`` of
    both limits; (``barrier=False``, the 2006 form here) the bowl :math:`s^2/\max(1 - s^2, 0.05)`,
    :math:`s` the joint's offset from mid-range over the half-range
    (:func:`~jaxmobman.constraints.reference.joint_limit_bowl`), whose gradient jumps 20-fold 0.063 rad from
    the limit. Its gradient has the one partial in :math:`q_j`.
    """

    joint: int = 0
    name: str = ""
    barrier: bool = True

    #: s² at which the bowl's denominator 1 - s² stops falling.
    BOWL_FLOOR = 0.05

    def __post_init__(self):
        if self.joint not in (0, 1):
            raise ValueError(f"JointLimitConstraint.joint = {self.joint!r}: expected 0 (qb1) or 1 (qb2)")
        if not isinstance(self.barrier, bool):
            raise ValueError(f"JointLimitConstraint.barrier = {self.barrier!r}: expected True or False")
        if not self.name:
            object.__setattr__(self, "name", f"joint_limit_qb{self.joint + 1}")

    def indicator(self, ctx: Context) -> jax.Array:
        q, limits = ctx.q[self.joint], ctx.robot.joint_limits[self.joint]
        return jnp.minimum(q - limits[0], limits[1] - q)

    def thresholds(self, gains) -> tuple[jax.Array, jax.Array]:
        return gains.joint_margin_on, gains.joint_margin_off

    def damper(self, ctx: Context) -> Bounds:
        robot, gains, j = ctx.robot, ctx.gains, self.joint
        q, limits = ctx.q[j], robot.joint_limits[j]
        lo = -robot.u_max[j] * approach_ramp(q - limits[0], gains.joint_stop, gains.joint_margin_on)
        hi = robot.u_max[j] * approach_ramp(limits[1] - q, gains.joint_stop, gains.joint_margin_on)
        u_max = robot.u_max
        lower = [lo if i == j else -u_max[i] for i in range(4)]
        upper = [hi if i == j else u_max[i] for i in range(4)]
        return Bounds(jnp.stack(jnp.broadcast_arrays(*lower)), jnp.stack(jnp.broadcast_arrays(*upper)))

    def _value_and_slope(self, ctx: Context) -> tuple[jax.Array, jax.Array]:
        q, limits = ctx.q[self.joint], ctx.robot.joint_limits[self.joint]
        lo, hi = limits[0], limits[1]
        if self.barrier:
            # P = phi(q - lo) + phi(hi - q), dP/dq = -x_lo^2 + x_hi^2.
            dj = ctx.gains.joint_influence
            x_lo = jnp.maximum(dj - (q - lo), 0.0) / dj
            x_hi = jnp.maximum(dj - (hi - q), 0.0) / dj
            return dj / 3.0 * (x_lo**3 + x_hi**3), x_hi * x_hi - x_lo * x_lo
        # The bowl: P = s^2 / max(1 - s^2, floor), s = (q - mid) / half.
        floor = self.BOWL_FLOOR
        half = 0.5 * (hi - lo)
        s = (q - 0.5 * (lo + hi)) / half
        room = 1.0 - s * s
        inside = room > floor
        den = jnp.where(inside, room, floor)  # = max(room, floor), and a safe divisor
        return s * s / den, 2.0 * s / jnp.where(inside, den * den, floor) / half

    def potential(self, ctx: Context) -> jax.Array:
        return self._value_and_slope(ctx)[0]

    def gradient(self, ctx: Context) -> tuple:
        slope = self._value_and_slope(ctx)[1]
        return tuple(slope if i == self.joint else 0.0 for i in range(7))
