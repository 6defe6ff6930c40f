r"""Filtering of the operator's speed set-point (paper section 4, eqs. 4-5).

The joystick gives :math:`\dot\xi^*(t)` (2,) [m/s], world frame. The filter

.. math::
   F(s) = \frac{K_f}{1 + \tau s} \quad (4), \qquad
   \underline{\dot\xi}^*_f = F(s)\,\underline{\dot\xi}^* \quad (5), \qquad
   \tau = \frac{K_f \underline{\dot\xi}^* - \underline{\dot\xi}^*_f}{\underline{\ddot\xi}_{max}}

is a first-order low pass whose time constant is chosen so the filtered set-point moves at the
maximum operational acceleration :math:`\ddot\xi_{max}`. Here it acts on the velocity *vector*
with the same :math:`\tau` (computed from the norm of the error), discretised exactly over the
control period and floored at ``tau_min``:

.. math::
   e = K_f \dot\xi^* - \dot\xi^*_f,\quad \tau = \max(\|e\|/\ddot\xi_{max}, \tau_{min}),\quad
   \dot\xi^*_f \leftarrow \dot\xi^*_f + e\,(1 - e^{-\Delta t/\tau}).

While the set-point direction is constant this is exactly eqs. 4-5 on the norm with the direction
kept; when the operator turns or reverses it still bounds the operational acceleration
(:math:`\|\Delta\dot\xi^*_f\| \le \ddot\xi_{max}\Delta t`), which a filter on the norm alone cannot.

The gain :math:`K_f \in (0, 1]` sets the maximum operational speed on line
(:func:`speed_gain`): it lowers the cap :math:`\dot\xi_{max}` when the redundancy scaling
:math:`\alpha` falls short of :math:`\alpha_{max}` and when the potential of a safety constraint
(obstacle, joint limits) rises, so the operator is slowed in favour of the constraint (the 2006
form). With the controller's ``directional_slowing`` the safety constraints act on the set-point's
direction instead (:func:`approach_ramp`, :func:`set_rate`,
:meth:`~jaxmobman.controllers.paper.PaperController.slow_towards_constraints`): only the part of the
operator's motion that drives into a constraint is slowed, down to zero at its stop margin, and
:math:`K_f` keeps the :math:`\alpha` slowing alone.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman.core.numerics import safe_div, safe_norm


class FilterState(NamedTuple):
    """Set-point filter memory."""

    xi_dot_f: jax.Array  # (2,) [m/s] filtered operational velocity set-point, world frame
    xi_ref: jax.Array  # (2,) [m] filtered position set-point xi*_f (integral of xi_dot_f)


def init(xi0: jax.Array) -> FilterState:
    """At rest, the reference on the end-effector's initial position ``xi0`` (2,)."""
    return FilterState(xi_dot_f=jnp.zeros_like(xi0), xi_ref=xi0)


def direction_speed_cap(jstar: jax.Array, direction: jax.Array, u_max: jax.Array, margin: jax.Array) -> jax.Array:
    r"""Largest speed [m/s] along unit ``direction`` (2,) for which :math:`\bar J^\star \dot\xi`
    keeps every input within ``margin * u_max``: :math:`\min_i m\,u_{max,i}/|(\bar J^\star d)_i|`.

    This is the worst-case :math:`\dot\xi_{max}` "associated to :math:`u_{max}`" of the paper,
    evaluated at the current configuration and direction.
    """
    return speed_cap_from_rates(jstar @ direction, u_max, margin)


def speed_cap_from_rates(rates: jax.Array, u_max: jax.Array, margin: jax.Array) -> jax.Array:
    r""":func:`direction_speed_cap` from the input rates (4,) per m/s along the direction, :math:`\bar J^\star d`."""
    per_unit = jnp.abs(rates)
    ratio = jnp.where(per_unit > 1e-9, margin * u_max / jnp.where(per_unit > 1e-9, per_unit, 1.0), jnp.inf)
    return jnp.min(ratio)


def speed_gain(
    raw_speed: jax.Array,
    speed_cap: jax.Array,
    alpha: jax.Array,
    alpha_max: jax.Array,
    safety_potential: jax.Array,
    slow_alpha: jax.Array,
    slow_potential: jax.Array,
    speed_floor: jax.Array,
) -> jax.Array:
    r"""The filter gain :math:`K_f` of eq. 4, a function of :math:`\dot\xi_{max}`, :math:`\mathcal P`, :math:`\alpha`.

    .. math::
       \kappa_\alpha = \mathrm{clip}\!\left(\frac{\alpha}{a_s\,\alpha_{max}}, 0, 1\right),
       \qquad \kappa_P = \frac{1}{1 + \mathcal P_s / P_s^{ref}},

    .. math::
       K_f = \min\!\left(1,\; \frac{\max(\kappa_\alpha \kappa_P, \kappa_{min})\, \dot\xi_{max}}{\|\dot\xi^*\|}\right)

    with :math:`a_s` = ``slow_alpha`` (the fraction of :math:`\alpha_{max}` below which the operator
    is slowed), :math:`\kappa_{min}` = ``speed_floor`` (the operator is never slowed below this
    fraction of the cap, so a constraint cannot stall the mission), :math:`\mathcal P_s` the blended potential
    of the safety constraints (manipulability excluded) and :math:`P_s^{ref}` = ``slow_potential``.
    :math:`\alpha` is the previous step's, since this step's depends on the filtered set-point.
    """
    kappa_alpha = jnp.clip(alpha / (slow_alpha * alpha_max), 0.0, 1.0)
    kappa_p = 1.0 / (1.0 + jnp.maximum(safety_potential, 0.0) / slow_potential)
    cap = jnp.maximum(kappa_alpha * kappa_p, speed_floor) * speed_cap
    return jnp.where(raw_speed > cap, safe_div(cap, raw_speed), 1.0)


def approach_ramp(margin: jax.Array, stop: jax.Array, on: jax.Array) -> jax.Array:
    """Share in [0, 1] of the operator's motion towards a constraint kept at ``margin``: 1 at and above
    the activation threshold ``on``, falling linearly to 0 at ``stop`` (< on) and below."""
    return jnp.clip((margin - stop) / (on - stop), 0.0, 1.0)


def set_rate(cmd: tuple, row: tuple, new_rate) -> tuple:
    r"""The set-point ``cmd`` (x, y) changed as little as possible so that the rate it asks of one input,
    :math:`\rho = r \cdot \dot\xi^*` (``row`` r (x, y): the input's row of :math:`\bar J^\star`),
    becomes ``new_rate(rho)``: :math:`\dot\xi^* - (\rho - \rho')\,r/\|r\|^2`. The motion that
    leaves this input alone is kept whole."""
    rho = row[0] * cmd[0] + row[1] * cmd[1]
    cut = safe_div(rho - new_rate(rho), row[0] * row[0] + row[1] * row[1], 1e-12)
    return cmd[0] - cut * row[0], cmd[1] - cut * row[1]


def step(
    state: FilterState,
    xi_dot_cmd: jax.Array,
    k_f: jax.Array,
    xi_ddot_max: jax.Array,
    tau_min: jax.Array,
    dt: float,
) -> FilterState:
    """Advance the filtered set-point by one control period ``dt`` [s] (eqs. 4-5).

    ``xi_ref`` is integrated with the new velocity, so it is the position set-point for the next
    step; the controller uses the one it had at the start of this step.
    """
    error = k_f * xi_dot_cmd - state.xi_dot_f  # (2,)
    tau = jnp.maximum(safe_norm(error) / xi_ddot_max, tau_min)
    xi_dot_f = state.xi_dot_f + error * (-jnp.expm1(-dt / tau))
    return FilterState(xi_dot_f=xi_dot_f, xi_ref=state.xi_ref + dt * xi_dot_f)
