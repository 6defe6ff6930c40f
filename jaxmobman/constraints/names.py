"""The default constraints' names, their order in the indicator vector, the far distance."""

from __future__ import annotations

#: Constraint names, in the order of every per-constraint array in the package.
CONSTRAINTS = ("obstacle", "joint_limit_qb1", "joint_limit_qb2", "manipulability")
OBSTACLE, JOINT_LIMIT_QB1, JOINT_LIMIT_QB2, MANIPULABILITY = range(4)
N_CONSTRAINTS = len(CONSTRAINTS)

#: Clearance reported for a masked (absent) obstacle [m]; far beyond any influence distance.
FAR = 1e3
