"""Checks at the Python boundary: dtypes, concreteness, finite arrays of a shape, messages."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# --------------------------------------------------------------------------------------------------
# Validation at the Python boundary
# --------------------------------------------------------------------------------------------------


def float_dtype():
    """The default float dtype: float32, or float64 when ``jax_enable_x64`` is on."""
    return jnp.zeros(()).dtype if jax.config.read("jax_enable_x64") else jnp.float32


def is_concrete(x: Any) -> bool:
    """True for Python numbers and NumPy/JAX arrays whose values are known (not tracers)."""
    return not isinstance(x, jax.core.Tracer)


def as_float_array(owner: str, name: str, value: Any, shape: tuple[int, ...]) -> Any:
    """Convert ``value`` to a float array of ``shape``, raising a ValueError naming the field.

    Tracers pass through unchanged (shape checked) so objects can be rebuilt under ``jit``.
    """
    if not is_concrete(value):
        if tuple(value.shape) != shape:
            raise ValueError(f"{owner}.{name}: expected shape {shape}, got {tuple(value.shape)}")
        return value
    found = _non_number(value)
    if found is not None:
        (bad,) = found
        kind = "null" if bad is None else type(bad).__name__
        raise ValueError(f"{owner}.{name}: expected numbers (shape {shape}), got {kind} {short_text(repr(bad))}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float64 (JSON reads 4000 digits as an int)
        raise ValueError(
            f"{owner}.{name}: {_huge_integers(value)}: expected values within +-{MAX_MAGNITUDE:g}"
        ) from None
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{owner}.{name}: expected a float array of shape {shape}, got {short_text(repr(value))}"
        ) from exc
    if arr.shape != shape:
        if arr.ndim == 0 and shape != ():
            arr = np.full(shape, float(arr))
        else:
            raise ValueError(f"{owner}.{name}: expected shape {shape}, got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}.{name}: expected finite values, got {short_text(arr.tolist())}")
    magnitude = np.abs(arr)
    if np.any(magnitude > MAX_MAGNITUDE):
        raise ValueError(f"{owner}.{name}: {short_text(arr.tolist())}: expected values within +-{MAX_MAGNITUDE:g}")
    if np.any((magnitude > 0) & (magnitude < MIN_MAGNITUDE)):
        raise ValueError(
            f"{owner}.{name}: {short_text(arr.tolist())}: a nonzero value below {MIN_MAGNITUDE:g} in magnitude "
            "(it would round to 0 in float32)"
        )
    return jnp.asarray(arr, dtype=float_dtype())


#: Largest magnitude of a validated parameter (robot, gains): finite in float32 with room to spare,
#: and far beyond any physical value of this robot or its controllers.
MAX_MAGNITUDE = 1e6
#: Smallest nonzero magnitude of a validated parameter (float32 keeps ~1e-38; values below 1e-12
#: are typing errors here, not gains).
MIN_MAGNITUDE = 1e-12


def short_text(text: Any, limit: int = 120) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _non_number(value: Any):
    """The first entry of ``value`` that is not a real number (strings, booleans, null and objects
    are not), as a one-element tuple, or None when every entry is a number."""
    if value is None or isinstance(value, str | bytes | bool | np.bool_ | complex | dict):
        return (value,)
    if isinstance(value, list | tuple):
        for item in value:
            bad = _non_number(item)
            if bad is not None:
                return bad
        return None
    if isinstance(value, np.ndarray) and not (
        np.issubdtype(value.dtype, np.integer) or np.issubdtype(value.dtype, np.floating)
    ):
        return (value,)
    return None


def _huge_integers(value: Any) -> str:
    """Words for a value holding an integer too large for a float (its digits are not printed:
    Python refuses to print more than 4300 of them)."""
    items = value if isinstance(value, list | tuple) else [value]
    big = next((v for v in items if isinstance(v, int) and abs(v) > 1 << 1000), None)
    if big is None:
        return "a value beyond float64"
    try:
        return f"an integer of {len(str(abs(big)))} digits"
    except ValueError:  # beyond the digits Python converts
        return "an integer of more than 4300 digits"


def require(owner: str, name: str, value: Any, ok: bool, expected: str) -> None:
    """Raise ``ValueError('<owner>.<name> = <value>: expected <expected>')`` unless ``ok``."""
    if not ok:
        shown = np.asarray(value).tolist() if is_concrete(value) else value
        raise ValueError(f"{owner}.{name} = {shown}: expected {expected}")


def check_positive(owner: str, name: str, value: Any) -> None:
    """All entries of a concrete field are > 0."""
    if is_concrete(value):
        require(owner, name, value, bool(np.all(np.asarray(value) > 0)), "every entry > 0")
