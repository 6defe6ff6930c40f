"""Tuned parameters: which gains, their unconstrained coordinates theta and back."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from jaxmobman.model.gains import Gains

#: Tuned by default.
DEFAULT_PARAMETERS = ("W", "K", "alpha_max")
#: Named in the first tuning experiments (any field of Gains may be tuned).
OPTIONAL_PARAMETERS = ("transition_time", "tau_min")
#: Every field of Gains, in its order.
GAIN_FIELDS = tuple(f.name for f in dataclasses.fields(Gains))
#: Gains in (0, 1]: ``gain = sigmoid(theta)``.
FRACTIONS = ("speed_margin", "slow_alpha", "speed_floor")
#: Thresholds below another gain: ``gain = parent * RATIO_MAX * sigmoid(theta)`` (module docstring).
BELOW = {
    "obstacle_off": "obstacle_influence",
    "obstacle_on": "obstacle_off",
    "obstacle_stop": "obstacle_on",
    "joint_margin_off": "joint_influence",
    "joint_margin_on": "joint_margin_off",
    "joint_stop": "joint_margin_on",
    "manipulability_on": "manipulability_off",
}
#: Largest ratio of a threshold to its parent: below 1 by more than float32 rounding, so the
#: strict orderings hold after rounding.
RATIO_MAX = 1.0 - 1e-3
#: Smallest starting value of a gain mapped by a logarithm or a logit (a gain of 0 starts here).
_TINY = 1e-6


# --------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------


def check_parameters(parameters: tuple[str, ...]) -> tuple[str, ...]:
    unknown = [p for p in parameters if p not in GAIN_FIELDS]
    if unknown or not parameters or len(set(parameters)) != len(parameters):
        raise ValueError(
            f"parameters = {parameters!r}: expected distinct fields of Gains among {GAIN_FIELDS} "
            "(or 'all' on the command line)"
        )
    return tuple(parameters)


def _depth(name: str) -> int:
    return 1 + _depth(BELOW[name]) if name in BELOW else 0


#: Gains in an order that puts every parent of :data:`BELOW` before its thresholds.
_ORDER = tuple(sorted(GAIN_FIELDS, key=_depth))


def _logit(x):
    x = jnp.clip(x, _TINY, 1.0 - _TINY)
    return jnp.log(x) - jnp.log1p(-x)


def gains_to_theta(gains: Gains, parameters: tuple[str, ...]) -> dict[str, jax.Array]:
    """The unconstrained variables of ``gains``' tuned fields (the optimiser's variables; module
    docstring); :func:`theta_to_gains` inverts it."""
    theta = {}
    for name in parameters:
        value = jnp.asarray(getattr(gains, name))
        if name in BELOW:
            theta[name] = _logit(value / jnp.asarray(getattr(gains, BELOW[name])) / RATIO_MAX)
        elif name in FRACTIONS:
            theta[name] = _logit(value)
        else:
            theta[name] = jnp.log(jnp.maximum(value, _TINY))
    return theta


def theta_to_gains(base: Gains, theta: dict[str, jax.Array]) -> Gains:
    """``base`` with the tuned fields set from ``theta`` (traceable). A threshold of
    :data:`BELOW` that is not tuned keeps its ratio to its parent when the parent is changed."""
    values: dict[str, Any] = {}
    for name in _ORDER:
        parent = BELOW.get(name)
        if name in theta:
            t = theta[name]
            if parent is not None:
                values[name] = values.get(parent, getattr(base, parent)) * (RATIO_MAX * jax.nn.sigmoid(t))
            elif name in FRACTIONS:
                values[name] = jax.nn.sigmoid(t)
            else:
                values[name] = jnp.exp(t)
        elif parent is not None and parent in values:
            values[name] = values[parent] * (getattr(base, name) / getattr(base, parent))
    return dataclasses.replace(base, **values)


def flatten_theta(theta: dict[str, Any], parameters: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(theta[p], np.float64)) for p in parameters])


def unflatten_theta(x: np.ndarray, template: dict[str, Any], parameters: tuple[str, ...]) -> dict[str, jax.Array]:
    out, i = {}, 0
    for p in parameters:
        shape = np.shape(template[p])
        size = int(np.prod(shape))
        out[p] = jnp.asarray(np.reshape(x[i : i + size], shape), dtype=jnp.asarray(template[p]).dtype)
        i += size
    return out


def tuned_numbers(parameters: tuple[str, ...]) -> int:
    """How many numbers tuning ``parameters`` moves (a vector gain counts its entries)."""
    return sum(int(np.size(getattr(Gains(), p))) for p in check_parameters(tuple(parameters)))
