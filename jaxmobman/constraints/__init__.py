"""Secondary constraints as objects: indicator, thresholds, potential and gradient, velocity damper
(one file each).

``DEFAULT_CONSTRAINTS`` are the paper's four, in the order of
:data:`jaxmobman.constraints.names.CONSTRAINTS`: obstacle, the two joint limits, manipulability.
A user's constraint is any object with the :class:`Constraint` protocol's ``name``,
``indicator``, ``thresholds``, ``damper``, ``potential`` and ``gradient`` (a whole-body QP reads
the first four only).
"""

from jaxmobman.constraints.base import (
    FAR,
    METHODS,
    Bounds,
    Constraint,
    Context,
    check,
    indicators,
    input_bounds,
    intersect,
    make_context,
    names,
    potentials,
    thresholds,
    unbounded,
)
from jaxmobman.constraints.joint_limit import JointLimitConstraint
from jaxmobman.constraints.manipulability import ManipulabilityConstraint
from jaxmobman.constraints.obstacle import ObstacleConstraint

#: The paper's four constraints, highest priority first.
DEFAULT_CONSTRAINTS = (
    ObstacleConstraint(),
    JointLimitConstraint(0),
    JointLimitConstraint(1),
    ManipulabilityConstraint(),
)

__all__ = [
    "DEFAULT_CONSTRAINTS",
    "FAR",
    "METHODS",
    "Bounds",
    "Constraint",
    "Context",
    "JointLimitConstraint",
    "ManipulabilityConstraint",
    "ObstacleConstraint",
    "check",
    "indicators",
    "input_bounds",
    "intersect",
    "make_context",
    "names",
    "potentials",
    "thresholds",
    "unbounded",
]
