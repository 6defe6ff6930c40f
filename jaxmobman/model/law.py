"""The control law's equations shared by the controllers: alpha scaling, tangential commands."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmobman.core.numerics import safe_div

#: alpha_scale when no input bounds the redundancy term (u_red = 0).
UNBOUNDED = 1e9


def alpha_scale(u_p: jax.Array, u_red: jax.Array, u_max: jax.Array, u_min: jax.Array | None = None) -> jax.Array:
    r"""Largest :math:`\alpha \ge 0` with :math:`|u_p + \alpha u_{red}| \le u_{max}` componentwise.

    Per input, :math:`(u_{max,i}\,\mathrm{sign}(u_{red,i}) - u_{p,i})/u_{red,i}`: the paper's ratio
    of absolute values wherever :math:`|u_{p,i}| \le u_{max,i}`, and 0 (no redundancy) where the
    operational term alone already exceeds the limit in the direction of :math:`u_{red,i}`.
    Inputs with :math:`u_{red,i} = 0` impose no bound; with no bound at all the result is
    :data:`UNBOUNDED` (1e9, finite so trajectories stay free of Inf). With ``u_min`` (4,) the
    bounds are :math:`u_{min} \le u \le u_{max}` instead (the constraint-damped rated speeds of
    :meth:`PaperController.input_bounds`; ``u_min <= 0 <= u_max``).
    """
    u_min = -u_max if u_min is None else u_min
    moving = jnp.abs(u_red) > 1e-12
    room = jnp.where(u_red > 0, u_max, u_min) - u_p
    ratio = jnp.where(moving, jnp.maximum(room / jnp.where(moving, u_red, 1.0), 0.0), UNBOUNDED)
    return jnp.minimum(jnp.min(ratio), UNBOUNDED)


def platform_tangent_input(v_t: jax.Array, heading: jax.Array, length: jax.Array) -> jax.Array:
    r"""Inputs (4,) that steer the platform along the planar tangential field ``v_t`` (2,).

    A differential-drive platform cannot move sideways, so the tangential motion is asked of it the
    way a unicycle follows a velocity: drive along the heading h with :math:`v = h \cdot v_t` and
    turn towards :math:`v_t` with :math:`\omega = (h \times v_t)/\ell` (``length`` :math:`\ell`
    [m], the platform radius). The arm inputs are left at 0; the null-space projection adds the
    arm motion that keeps the end-effector on its task.
    """
    zero = jnp.zeros_like(v_t[0])
    cross = heading[0] * v_t[1] - heading[1] * v_t[0]
    return jnp.stack([zero, zero, heading[0] * v_t[0] + heading[1] * v_t[1], cross / length])


def tangential_command(
    grad_n: jax.Array, u_t: jax.Array, k: jax.Array, gain: jax.Array, eps: jax.Array | float = 0.0
) -> jax.Array:
    r"""Tangential component of :math:`u_0` (4,), neutral for the blended potential to first order.

    ``u_t`` (4,) steers the platform along the tangent of the obstacles' level sets
    (:func:`platform_tangent_input` of :math:`\sum_k |\varphi'(c_k)|\,t_k`); it is scaled by
    ``gain`` and K. Its part along :math:`K g^T`, :math:`g = \nabla^T\mathcal P S (I - \bar
    J^\star\bar J)`, which would change :math:`\mathcal P` to first order, is removed:

    .. math::
       u_0^t = u_t - \frac{g\,u_t}{g K g^T + \epsilon^2}\,K g^T

    With :math:`\epsilon = 0` (the 2006 form here) the redundancy term never increases the active
    potential (:math:`g\,u_0^t = 0`), but as :math:`g \to 0` the removed direction spins with
    :math:`g`'s (a ratio of two vanishing quantities): the command jumps from one step to the next.
    With :math:`\epsilon > 0` (``Gains.tangent_eps``, the regularised form) the removal fades out
    for :math:`\|g\| \lesssim \epsilon`: :math:`u_0^t` is a continuous function of g everywhere,
    bounded by :math:`(1 + k_{max}/k_{min})\|u_t\|`, and :math:`|g\,u_0^t| \le
    \epsilon^2 |g\,u_t| / (k_{min}\|g\|^2 + \epsilon^2)`, so the tangential part changes P only where
    the gradient itself is small.
    """
    u_t = gain * k * u_t
    kg = k * grad_n
    return u_t - safe_div(grad_n @ u_t, grad_n @ kg + eps * eps, 1e-20) * kg


def acceleration_alpha(
    alpha: jax.Array, u_p: jax.Array, u_red: jax.Array, u_prev: jax.Array, du_max: jax.Array
) -> jax.Array:
    r"""The redundancy scaling closest to ``alpha`` for which the command respects rated accelerations.

    The paper: "we must ensure rated acceleration". Its :math:`\alpha_{scale}` keeps
    :math:`u = u_p + \alpha u_{red}` within the rated speeds; the same reasoning on the change of
    the command from the previous step's :math:`u^-` gives, per input,
    :math:`|\lambda u_{red,i} - c_i| \le \delta_i` with :math:`c_i = u^-_i - u_{p,i}` (the
    redundancy that would leave input i unchanged) and :math:`\delta_i = \dot u_{max,i}\Delta t`,
    an interval of :math:`\lambda`. Where no :math:`\lambda \in [0, \alpha]` meets it
    (the operational term alone breaks that input's rated acceleration, or the redundancy cannot
    reach back far enough: its least change :math:`b_i = \min_\lambda |\lambda u_{red,i} - c_i|`
    exceeds :math:`\delta_i`), its budget becomes :math:`\delta_i + 2(b_i - \delta_i)`, as
    much again above its best as the best is above the rated change: it asks no more than is
    possible, still pulls towards its best, and the bound stays continuous in :math:`b_i`.
    The result is ``alpha`` clipped into the intersection of the intervals (their midpoint if
    they still do not meet), then into :math:`[0, \alpha]`, ``alpha`` being
    :math:`\min(\alpha_{scale}, \alpha_{max})`: the rated speeds, and the damped bounds of
    :meth:`PaperController.input_bounds` when they are on, always win. (Letting the redundancy
    exceed the damped bounds to smooth the command was measured: it used u_red to absorb jumps of
    u_p and drove the platform into an obstacle.) Scaling keeps :math:`u_{red}` in the null space: the
    end-effector is not disturbed, only the redundancy is slowed. From rest it ramps the
    redundancy up at the rated accelerations; when :math:`u_{red}` turns quickly it holds the
    command back likewise.
    """
    moving = jnp.abs(u_red) > 1e-12
    safe = jnp.where(moving, u_red, 1.0)
    c = u_prev - u_p
    best = jnp.abs(jnp.clip(c / safe, 0.0, alpha) * u_red - c)  # least |lambda u_red - c| on [0, alpha]
    best = jnp.where(moving, best, jnp.abs(c))
    delta = du_max + 2.0 * jnp.maximum(best - du_max, 0.0)
    b1, b2 = (c - delta) / safe, (c + delta) / safe
    lo = jnp.max(jnp.where(moving, jnp.minimum(b1, b2), -UNBOUNDED))
    hi = jnp.min(jnp.where(moving, jnp.maximum(b1, b2), UNBOUNDED))
    lam = jnp.where(lo <= hi, jnp.clip(alpha, lo, hi), 0.5 * (lo + hi))
    return jnp.clip(lam, 0.0, alpha)
