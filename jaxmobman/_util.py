"""Small shared helpers: pytree dataclasses, boundary validation, safe math.

Nothing here knows about robots; every other module may import it.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# --------------------------------------------------------------------------------------------------
# Pytree dataclasses
# --------------------------------------------------------------------------------------------------


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A dataclass field that is part of the treedef (hashable configuration), not a leaf."""
    metadata = dict(kwargs.pop("metadata", {}), static=True)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree.

    Fields are leaves unless declared with :func:`static_field`. Unflattening bypasses
    ``__init__``/``__post_init__``, so validation in ``__post_init__`` runs only when a user
    builds the object, never on the tracers or placeholders JAX puts in its leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    leaf_names = tuple(f.name for f in fields if not f.metadata.get("static"))
    static_names = tuple(f.name for f in fields if f.metadata.get("static"))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaf_names]
        return children, tuple(getattr(obj, n) for n in static_names)

    def unflatten(aux, leaves):
        obj = object.__new__(cls)
        for name, value in zip(leaf_names, leaves):
            object.__setattr__(obj, name, value)
        for name, value in zip(static_names, aux):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten)

    def replace(self, **changes):
        """A copy with some fields changed (validated like a new object)."""
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls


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
        raise ValueError(f"{owner}.{name}: expected numbers (shape {shape}), got {kind} {_short(repr(bad))}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float64 (JSON reads 4000 digits as an int)
        raise ValueError(
            f"{owner}.{name}: {_huge_integers(value)}: expected values within +-{MAX_MAGNITUDE:g}"
        ) from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{owner}.{name}: expected a float array of shape {shape}, got {_short(repr(value))}") from exc
    if arr.shape != shape:
        if arr.ndim == 0 and shape != ():
            arr = np.full(shape, float(arr))
        else:
            raise ValueError(f"{owner}.{name}: expected shape {shape}, got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}.{name}: expected finite values, got {_short(arr.tolist())}")
    magnitude = np.abs(arr)
    if np.any(magnitude > MAX_MAGNITUDE):
        raise ValueError(f"{owner}.{name}: {_short(arr.tolist())}: expected values within +-{MAX_MAGNITUDE:g}")
    if np.any((magnitude > 0) & (magnitude < MIN_MAGNITUDE)):
        raise ValueError(
            f"{owner}.{name}: {_short(arr.tolist())}: a nonzero value below {MIN_MAGNITUDE:g} in magnitude "
            "(it would round to 0 in float32)"
        )
    return jnp.asarray(arr, dtype=float_dtype())


#: Largest magnitude of a validated parameter (robot, gains): finite in float32 with room to spare,
#: and far beyond any physical value of this robot or its controllers.
MAX_MAGNITUDE = 1e6
#: Smallest nonzero magnitude of a validated parameter (float32 keeps ~1e-38; values below 1e-12
#: are typing errors here, not gains).
MIN_MAGNITUDE = 1e-12


def _short(text: Any, limit: int = 120) -> str:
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


# --------------------------------------------------------------------------------------------------
# Safe math: finite values and finite gradients at singular points
# --------------------------------------------------------------------------------------------------


def safe_sqrt(x: jax.Array, tiny: float = 1e-12) -> jax.Array:
    """sqrt(x) for x >= 0 whose gradient stays finite at 0 (it is 0 there)."""
    positive = x > tiny
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v: jax.Array, axis: int = -1, tiny: float = 1e-12) -> jax.Array:
    """Euclidean norm along ``axis`` with a finite (zero) gradient at the origin."""
    return safe_sqrt(jnp.sum(v * v, axis=axis), tiny)


def safe_div(num: jax.Array, den: jax.Array, tiny: float = 1e-12) -> jax.Array:
    """num / den, 0 where |den| <= tiny, with finite gradients everywhere."""
    ok = jnp.abs(den) > tiny
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def unstack(x: jax.Array) -> tuple[jax.Array, ...]:
    """The entries of a vector as a tuple of scalars, read by one ``split``.

    Indexing a vector ``x[i]`` at many places costs little forward, but in reverse mode each index
    becomes a vector of zeros holding one cotangent, and all of them are summed; read once with
    this, the cotangents are gathered by one concatenation.
    """
    return tuple(jnp.squeeze(part, 0) for part in jnp.split(x, x.shape[0]))


def ordered_sum(x: jax.Array, axis: int = 0) -> jax.Array:
    """Sum along ``axis`` by a fixed pairwise tree of elementwise additions.

    XLA on CPU may vectorise a reduction differently for another batch size or sharding, which
    changes the rounding; this sum's order depends only on the length of ``axis``, so a scenario
    gives bitwise the same result whatever batch, chunk or device it runs in (and pairwise
    summation is also more accurate than a running sum).
    """
    x = jnp.moveaxis(jnp.asarray(x), axis, 0)
    if x.shape[0] == 0:
        return jnp.zeros(x.shape[1:], x.dtype)
    while x.shape[0] > 1:
        if x.shape[0] % 2:
            x = jnp.concatenate([x, jnp.zeros_like(x[:1])], axis=0)
        x = x[0::2] + x[1::2]
    return x[0]


def ordered_mean(x: jax.Array, axis: int = 0) -> jax.Array:
    """Mean along ``axis`` with the fixed summation order of :func:`ordered_sum`."""
    return ordered_sum(x, axis) / jnp.shape(x)[axis]


def perp(v: jax.Array) -> jax.Array:
    """Rotate a planar vector (..., 2) by +90 degrees: (x, y) -> (-y, x)."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


# --------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------


def atomic_write(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it over ``path``.

    A crash mid-write leaves the old file (or none), never a truncated one.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def set_aside_earlier(folder: Path, names: tuple[str, ...], log=print, label: str | None = None) -> Path | None:
    """Move the files ``names`` an earlier run left in ``folder`` into ``folder/earlier/<label>/``
    (``label``: the time, made unique), so that a new run never replaces them silently; ``log``
    says where they went. Returns that folder, or None when there was nothing to keep."""
    import time

    folder = Path(folder)
    present = [n for n in names if (folder / n).exists() or (folder / n).is_symlink()]
    if not present:
        return None
    label = label or time.strftime("%Y%m%d-%H%M%S")
    target = folder / "earlier" / label
    k = 1
    while target.exists():
        k += 1
        target = folder / "earlier" / f"{label}-{k}"
    target.mkdir(parents=True)
    for name in present:
        os.replace(folder / name, target / name)
    log(f"{folder}: kept the earlier run's {', '.join(present)} in {target}")
    return target


def write_json(path: str | Path, obj, indent: int = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (folders created); returns the path."""
    import json

    path = Path(path)
    atomic_write(path, lambda f: f.write(json.dumps(obj, indent=indent).encode()))
    return path


def format_rate(steps_per_s: float) -> str:
    """``"3.71 M steps/s"`` or ``"62.8 K steps/s"``."""
    if steps_per_s >= 1e6:
        return f"{steps_per_s / 1e6:.2f} M steps/s"
    return f"{steps_per_s / 1e3:.1f} K steps/s"


# --------------------------------------------------------------------------------------------------
# Cotangent fences (reverse mode on XLA's CPU backend)
# --------------------------------------------------------------------------------------------------

_FENCE_GATE: contextvars.ContextVar = contextvars.ContextVar("jaxmobman_fence_gate", default=None)


@contextlib.contextmanager
def cotangent_fences(gate: jax.Array):
    """Turn :func:`cotangent_fence` on while a function is traced inside this block.

    ``gate`` is a boolean scalar, the same for every scenario and unknown to XLA until the program
    runs: derive it from the differentiated parameters, not from a constant (XLA would fold the
    fence away). Where it is false the fenced tangents are NaN: make it false only where the
    gradient is not finite anyway (:func:`jaxmobman.tuning.batch_loss` uses "every parameter is
    finite").
    """
    token = _FENCE_GATE.set(gate)
    try:
        yield
    finally:
        _FENCE_GATE.reset(token)


def cotangent_fence(tree: Any) -> Any:
    """``tree`` unchanged; differentiated inside :func:`cotangent_fences`, its tangents (in reverse
    mode, its cotangents) pass through a ``lax.cond``, so XLA computes each of them once.

    XLA's CPU fusion recomputes a value in every kernel that reads it. In the reverse pass a
    cotangent read by many others (those of the pseudo-inverse's entries) was so recomputed in
    kernels of a thousand operations each; the conditional makes it a buffer. The values, and the
    program outside differentiation, are the same; an ``optimization_barrier`` does not do this
    (XLA's CPU pipeline removes it before fusing). Non-float leaves pass as they are.
    """
    gate = _FENCE_GATE.get()
    if gate is None:
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    floats = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)]
    if not floats:
        return tree
    fenced = _fence([leaves[i] for i in floats], gate)
    for i, x in zip(floats, fenced):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


@jax.custom_jvp
def _fence(xs: list, gate: jax.Array) -> list:
    return xs


@_fence.defjvp
def _fence_jvp(primals, tangents):
    (xs, gate), (ts, _) = primals, tangents
    # Two branches that both passed their operand through would be folded away by JAX; the other
    # one, taken only where the gate is false, makes the tangents NaN (linear in them, so that the
    # cotangents are NaN too in reverse mode).
    return xs, jax.lax.cond(gate, lambda t: t, lambda t: [x * jnp.nan for x in t], ts)
