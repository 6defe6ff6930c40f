r"""Arbitration between secondary constraints and the :math:`\beta^3` transitions (paper section 3).

Each constraint *wants* to be active when its indicator falls below its activation threshold and
stops wanting it only once the indicator rises above its (larger) deactivation threshold: the
hysteresis keeps the choice from chattering. Exactly one constraint is active at every step: the
wanting constraint of highest priority, and the default constraint, the last one (manipulability
for the paper's four), when no other wants it (as in the paper's simulation). The functions take
any number C of constraints, from the shape of their indicators. On every switch the potential
moves from the old to the new one over the transition time :math:`t_{tf} - t_{ti}`:

.. math::
   \beta(t) = \mathrm{clip}\left(\frac{t - t_{ti}}{t_{tf} - t_{ti}}, 0, 1\right),\qquad
   \mathcal P(t) = \mathcal P_{new}\,\beta^3 + \mathcal P_{old}\,(1 - \beta^3).

A switch during a transition takes the current blend as :math:`\mathcal P_{old}`, so the blend
weights (and P) stay continuous whatever the sequence of switches.

The choice of the active constraint is discrete, so its derivative with respect to the indicators
(and through them the gains) is zero. With a ``temperature`` :math:`T` the step keeps the exact
choice in the forward pass and gives it the gradient of a soft choice (straight-through): each
hysteresis comparison becomes :math:`\sigma((\text{threshold} - \text{indicator})/T)` and the
priority rule the probability that constraint i is the first wanting one,
:math:`p_i = s_i \prod_{j \text{ before } i} (1 - s_j)`. Gain tuning uses it so the gradient
sees that moving closer to a threshold moves a switch.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

#: Default priority of the paper's four, highest first: obstacle, the joint limits, manipulability.
DEFAULT_PRIORITY = (0, 1, 2, 3)


def _order(priority: tuple[int, ...] | None, n: int) -> tuple[int, ...]:
    return tuple(range(n)) if priority is None else tuple(priority)


class ArbitrationState(NamedTuple):
    """Arbitration memory between control steps."""

    wanting: jax.Array  # (C,) bool, hysteresis flag of each constraint
    active: jax.Array  # () int32, index of the active constraint
    blend_from: jax.Array  # (C,) weights of P_old, the blend in force when the transition began
    beta: jax.Array  # () transition progress beta in [0, 1] at this step
    selection: jax.Array  # (C,) one-hot of ``active`` (carrying the soft gradient when relaxed)


def init(dtype=jnp.float32, soft_start: bool = False, *, n: int) -> ArbitrationState:
    """The default (last of ``n``) constraint active; with ``soft_start`` a transition to it from a
    zero potential begins (P(t) = beta^3 P_default), otherwise it is fully on from the first step."""
    one_hot = jax.nn.one_hot(n - 1, n, dtype=dtype)
    return ArbitrationState(
        wanting=one_hot > 0,
        active=jnp.asarray(n - 1, jnp.int32),
        blend_from=jnp.zeros_like(one_hot) if soft_start else one_hot,
        beta=jnp.zeros((), dtype) if soft_start else jnp.ones((), dtype),
        selection=one_hot,
    )


def hysteresis(wanting: jax.Array, indicator: jax.Array, on: jax.Array, off: jax.Array) -> jax.Array:
    """Update the wanting flags (C,): switch on below ``on``, off above ``off`` (``on <= off``)."""
    return jnp.where(wanting, indicator < off, indicator < on)


def select(wanting: jax.Array, priority: tuple[int, ...] | None = None) -> jax.Array:
    """Index of the highest-priority wanting constraint (``priority``: indices, highest first;
    None for their order); the default (last) one if none wants."""
    n = wanting.shape[0]
    chosen = jnp.asarray(n - 1, jnp.int32)
    for index in reversed(_order(priority, n)):
        chosen = jnp.where(wanting[index], jnp.int32(index), chosen)
    return chosen


def blend_weights(state: ArbitrationState) -> jax.Array:
    r"""Weights (C,) of each potential in :math:`\mathcal P(t)`: :math:`\beta^3 e_{new} + (1-\beta^3) w_{old}`."""
    b3 = state.beta**3
    return b3 * state.selection + (1.0 - b3) * state.blend_from


def step(
    state: ArbitrationState,
    indicator: jax.Array,
    on: jax.Array,
    off: jax.Array,
    dt: float,
    transition_time: jax.Array,
    priority: tuple[int, ...] | None = None,
    temperature: float | None = None,
) -> ArbitrationState:
    """One arbitration step: hysteresis, priority selection, transition bookkeeping.

    Args:
      state: the previous step's arbitration state.
      indicator: (C,) indicators at this step (low is dangerous).
      on, off: (C,) activation and deactivation thresholds.
      dt: control period [s].
      transition_time: () duration of a transition [s].
      priority: constraint indices, highest priority first (static); None: their order.
      temperature: None for the exact rule; a positive number (in the indicators' units) for the
        straight-through soft gradient of the module docstring (static).
    """
    n = indicator.shape[0]
    wanting = hysteresis(state.wanting, indicator, on, off).at[n - 1].set(True)
    candidate = select(wanting, priority)
    switched = candidate != state.active
    advanced = jnp.minimum(state.beta + dt / transition_time, 1.0)
    # On a switch, beta restarts at 0, so this step's P equals the previous blend exactly.
    blend_from = jnp.where(switched, blend_weights(state._replace(beta=advanced)), state.blend_from)
    beta = jnp.where(switched, jnp.zeros_like(state.beta), advanced)
    selection = jax.nn.one_hot(candidate, n, dtype=state.blend_from.dtype)
    if temperature is not None:
        soft = soft_selection(state.wanting, indicator, on, off, temperature, priority)
        selection = selection + (soft - jax.lax.stop_gradient(soft))
    return ArbitrationState(wanting, candidate, blend_from, beta, selection)


def soft_selection(wanting, indicator, on, off, temperature: float, priority=None) -> jax.Array:
    """Probabilities (C,) of each constraint being chosen, from sigmoid-relaxed hysteresis flags."""
    n = indicator.shape[0]
    threshold = jnp.where(wanting, off, on)
    s = jax.nn.sigmoid((threshold - indicator) / temperature).at[n - 1].set(1.0)
    p = jnp.zeros_like(s)
    none_before = jnp.ones((), s.dtype)
    for index in _order(priority, n):
        p = p.at[index].set(s[index] * none_before)
        none_before = none_before * (1.0 - s[index])
    return p
