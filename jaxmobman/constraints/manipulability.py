r"""Manipulability: the default constraint, active whenever no other is (paper section 5)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxmobman.constraints.base import Context


@dataclasses.dataclass(frozen=True)
class ManipulabilityConstraint:
    r"""Indicator: :math:`\min(w, |w_b|)` (``arm=True``, which also sees the arm's own singularity)
    or the manipulability w of :math:`\bar J` (``arm=False``, the 2006 form); thresholds
    ``Gains.manipulability_on`` / ``manipulability_off``. No damper: a whole-body QP keeps
    manipulability through its objective, not a bound."""

    arm: bool = True
    name: str = "manipulability"

    def indicator(self, ctx: Context) -> jax.Array:
        w = ctx.manipulability
        return jnp.minimum(w, ctx.arm_manipulability) if self.arm else w

    def thresholds(self, gains) -> tuple[jax.Array, jax.Array]:
        return gains.manipulability_on, gains.manipulability_off

    def damper(self, ctx: Context) -> None:
        return None
