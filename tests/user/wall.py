"""A user's constraint and controller, defined outside the package (used by tests/test_testbed.py).

``WallConstraint``: the platform disc must stay west of a wall at x = ``wall_x``. Its indicator
is the disc's distance c to the wall; its damper bounds the platform's eastward speed
v cos(theta) by the same linear ramp as the package's obstacle damper; its potential is the
package's obstacle barrier of c, whose gradient has the one partial dP/dx = -phi'(c).

``controller`` is the whole-body QP with the wall, ``paper`` the paper's controller arbitrating it
with its own four.
"""

import dataclasses

import jax.numpy as jnp

from jaxmobman.constraints import DEFAULT_CONSTRAINTS, Bounds
from jaxmobman.constraints.reference import obstacle_barrier
from jaxmobman.controllers import PaperController, WholeBodyQP
from jaxmobman.model.setpoint import approach_ramp


@dataclasses.dataclass(frozen=True)
class WallConstraint:
    wall_x: float = 0.8
    name: str = "wall"

    def indicator(self, ctx):
        return self.wall_x - ctx.q[2] - ctx.robot.platform_radius

    def thresholds(self, gains):
        return gains.obstacle_on, gains.obstacle_off

    def damper(self, ctx):
        robot, gains = ctx.robot, ctx.gains
        v_max = robot.u_max[2]
        ramp = approach_ramp(self.indicator(ctx), gains.obstacle_stop, gains.obstacle_on)  # as the obstacle's
        east = jnp.cos(ctx.q[4])  # dx/dt = v cos(theta)
        room = jnp.where(jnp.abs(east) * v_max > v_max * ramp, v_max * ramp / jnp.maximum(jnp.abs(east), 1e-9), v_max)
        v_hi = jnp.where(east > 0, room, v_max)
        v_lo = jnp.where(east < 0, -room, -v_max)
        return Bounds(
            jnp.stack([-robot.u_max[0], -robot.u_max[1], v_lo, -robot.u_max[3]]),
            jnp.stack([robot.u_max[0], robot.u_max[1], v_hi, robot.u_max[3]]),
        )

    def potential(self, ctx):
        return obstacle_barrier(self.indicator(ctx), ctx.gains.obstacle_influence)

    def gradient(self, ctx):
        d0 = ctx.gains.obstacle_influence
        depth = jnp.maximum(d0 - self.indicator(ctx), 0.0) / d0  # phi'(c) = -depth^2, dc/dx = -1
        return (0.0, 0.0, depth * depth, 0.0, 0.0, 0.0, 0.0)


# The wall before manipulability, which stays the default (last) constraint.
controller = WholeBodyQP(constraints=(*DEFAULT_CONSTRAINTS[:3], WallConstraint(), DEFAULT_CONSTRAINTS[3]))
paper = PaperController(extra_constraints=(WallConstraint(),))
