r"""Arm joint limits: one constraint per joint, on its distance to the nearest limit."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxmobman.constraints.base import Bounds, Context
from jaxmobman.setpoint import approach_ramp


@dataclasses.dataclass(frozen=True)
class JointLimitConstraint:
    r"""Indicator: the margin [rad] of arm joint ``joint`` (0 for qb1, 1 for qb2) to its nearest
    limit (``Gains.joint_margin_on`` / ``joint_margin_off``).

    Damper: the joint may move towards its lower limit at :math:`u_{max,j}\,\rho(q_j - q_j^{lo})` at
    most and towards its upper limit likewise, :math:`\rho` the ramp from 1 at ``joint_margin_on``
    to 0 at ``joint_stop``.
    """

    joint: int = 0
    name: str = ""

    def __post_init__(self):
        if self.joint not in (0, 1):
            raise ValueError(f"JointLimitConstraint.joint = {self.joint!r}: expected 0 (qb1) or 1 (qb2)")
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
