r"""Manipulability: the default constraint, active whenever no other is (paper section 5)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxmobman.constraints.base import Context
from jaxmobman.model.kinematics import manipulability_minors


@dataclasses.dataclass(frozen=True)
class ManipulabilityConstraint:
    r"""Indicator: :math:`\min(w, |w_b|)` (``arm=True``, which also sees the arm's own singularity)
    or the manipulability w of :math:`\bar J` (``arm=False``, the 2006 form); thresholds
    ``Gains.manipulability_on`` / ``manipulability_off``. No damper: a whole-body QP keeps
    manipulability through its objective, not a bound.

    Potential (:func:`~jaxmobman.constraints.reference.manipulability_potential`):
    :math:`P_w = -\tfrac12\log(\det(\bar J\bar J^T) + \epsilon) - \tfrac12\log(w_b^2 + \epsilon)`,
    written on the minors of :math:`\bar J` (:func:`~jaxmobman.model.kinematics.manipulability_minors`);
    it depends on qb1 and qb2 only.
    """

    arm: bool = True
    name: str = "manipulability"

    #: Regularisation of the logarithms.
    EPS = 1e-4

    def indicator(self, ctx: Context) -> jax.Array:
        w = ctx.manipulability
        return jnp.minimum(w, ctx.arm_manipulability) if self.arm else w

    def thresholds(self, gains) -> tuple[jax.Array, jax.Array]:
        return gains.manipulability_on, gains.manipulability_off

    def damper(self, ctx: Context) -> None:
        return None

    def potential(self, ctx: Context) -> jax.Array:
        minors = manipulability_minors(ctx.arm).minors
        det, w_arm = sum(m * m for m in minors), minors[0]
        return -0.5 * jnp.log(det + self.EPS) - 0.5 * jnp.log(w_arm * w_arm + self.EPS)

    def gradient(self, ctx: Context) -> tuple:
        mm = manipulability_minors(ctx.arm)
        det, w_arm, eps = sum(m * m for m in mm.minors), mm.minors[0], self.EPS
        d_det = [2.0 * sum(m * d for m, d in zip(mm.minors, dm)) for dm in (mm.d_qb1, mm.d_qb2)]
        d_qb1 = -0.5 * d_det[0] / (det + eps)
        d_qb2 = -0.5 * d_det[1] / (det + eps) - w_arm * mm.l1_dot_l2 / (w_arm * w_arm + eps)
        return (d_qb1, d_qb2, 0.0, 0.0, 0.0, 0.0, 0.0)
