"""The robot: a differential-drive platform carrying a planar 2R arm (paper section 2, Fig. 2).

The paper gives no numbers; the defaults below describe a plausible laboratory robot of about
1 m reach. Every field is a pytree leaf, so geometry can be differentiated like any gain.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jaxmobman.core.checks import as_float_array, check_positive, is_concrete, require
from jaxmobman.core.pytree import pytree_dataclass

#: Names of the four control inputs ``u = [qb1_dot, qb2_dot, v, omega]`` (paper section 2.1).
CONTROL_NAMES = ("qb1_dot", "qb2_dot", "v", "omega")
#: Names of the seven configuration coordinates ``q = [qb1, qb2, x, y, theta, phi_r, phi_l]``.
CONFIG_NAMES = ("qb1", "qb2", "x", "y", "theta", "phi_r", "phi_l")


@pytree_dataclass
class Robot:
    """Geometry and limits of the wheeled mobile manipulator.

    Attributes:
      link_lengths: (2,) [m] lengths l1, l2 of the arm's two links. Default (0.5, 0.4).
      arm_mount: (2,) [m] position of the arm's first joint in the platform frame
        (x_p forward, y_p left) relative to the platform centre O_p. Default (0.15, 0.0).
      wheel_radius: () [m] radius r of both driving wheels. Default 0.1.
      half_track: () [m] distance b from O_p to each wheel along the axle, so
        ``phi_r_dot = (v + b omega) / r`` and ``phi_l_dot = (v - b omega) / r``. Default 0.25.
      platform_radius: () [m] radius of the disc that bounds the platform's footprint; clearance
        to a (point) obstacle is its distance to O_p minus this radius. Default 0.35.
      joint_limits: (2, 2) [rad] rows ``[lower, upper]`` for qb1 and qb2. Default +-2.5 rad.
      u_max: (4,) rated speed of each control input ``[qb1_dot, qb2_dot, v, omega]``
        [rad/s, rad/s, m/s, rad/s]. Default (1.0, 1.0, 0.5, 1.0).
      u_dot_max: (4,) rated acceleration of each input [rad/s^2, rad/s^2, m/s^2, rad/s^2].
        Default (2.0, 2.0, 1.0, 2.0).

    Raises:
      ValueError: naming the field and value, for non-positive lengths, radii or limits, or
        joint limits whose lower bound is not below the upper bound.
    """

    link_lengths: jax.Array = (0.5, 0.4)
    arm_mount: jax.Array = (0.15, 0.0)
    wheel_radius: jax.Array = 0.1
    half_track: jax.Array = 0.25
    platform_radius: jax.Array = 0.35
    joint_limits: jax.Array = ((-2.5, 2.5), (-2.5, 2.5))
    u_max: jax.Array = (1.0, 1.0, 0.5, 1.0)
    u_dot_max: jax.Array = (2.0, 2.0, 1.0, 2.0)

    def __post_init__(self):
        shapes = {
            "link_lengths": (2,),
            "arm_mount": (2,),
            "wheel_radius": (),
            "half_track": (),
            "platform_radius": (),
            "joint_limits": (2, 2),
            "u_max": (4,),
            "u_dot_max": (4,),
        }
        for name, shape in shapes.items():
            object.__setattr__(self, name, as_float_array("Robot", name, getattr(self, name), shape))
        for name in ("link_lengths", "wheel_radius", "half_track", "platform_radius", "u_max", "u_dot_max"):
            check_positive("Robot", name, getattr(self, name))
        if is_concrete(self.joint_limits):
            lim = np.asarray(self.joint_limits)
            require(
                "Robot",
                "joint_limits",
                lim,
                bool(np.all(lim[:, 0] < lim[:, 1])),
                "each row [lower, upper] with lower < upper [rad]",
            )

    @property
    def reach(self) -> jax.Array:
        """l1 + l2 [m], the arm's maximum reach from its first joint."""
        return self.link_lengths[0] + self.link_lengths[1]

    def to_dict(self) -> dict:
        """Plain-Python view (lists of floats), for JSON records."""
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in dataclasses.fields(self)}
