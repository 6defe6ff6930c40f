"""A tuning run's checkpoint, stored as data: ``DIR/checkpoint.npz``, never a pickle.

One uncompressed .npz archive, written atomically, holding

- ``checkpoint.json`` (a uint8 array): the run's settings, history, counters, the state of its
  NumPy random generator (``bit_generator.state``: a few integers) and the JSON-able parts of the
  method's loop state (the iteration, step scale, CMA-ES losses per generation, ...);
- one array per leaf of each array-valued part of the loop state (the parameters, an optax state),
  named ``loop.<part>.<path>`` after the leaf's path in its pytree.

It is read back with :func:`jaxmobman.runtime.safe_files.read_npz` (headers checked, no objects, bounded),
and a part's leaves are put back into a template pytree the method builds afresh (its optimiser's
``init``), checked leaf by leaf: names, shapes and dtypes must match, so nothing from the file
decides what object is built. A CMA-ES state is not stored: it is rebuilt by replaying the
generations' recorded losses through a fresh ``cma.CMAEvolutionStrategy`` with the run's seed,
and checked against the saved mean (:func:`jaxmobman.tune.methods.cmaes_steps`).

A ``checkpoint.pkl`` (what earlier versions wrote) is refused, never opened: unpickling a file runs
whatever code its author put in it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxmobman.runtime.files import atomic_write
from jaxmobman.runtime.safe_files import FileError, npz_bytes, parse_json, read_npz

#: The checkpoint's file name in a tuning folder.
CHECKPOINT = "checkpoint.npz"
#: What earlier versions wrote (a pickle): refused.
LEGACY_CHECKPOINT = "checkpoint.pkl"
#: The most bytes of arrays a checkpoint may hold (a tuning state is kilobytes).
MAX_CHECKPOINT_BYTES = 256 << 20
_META = "checkpoint.json"
_FORMAT = 1


class CheckpointError(FileError):
    """A checkpoint that cannot be resumed from (the message names the file and why)."""


class SavedTree:
    """Leaves of one array-valued part of the loop state, as read from a checkpoint, waiting for
    the template pytree (:func:`restore`) that gives them their structure."""

    def __init__(self, part: str, source: str, names: list[str], arrays: dict[str, np.ndarray]):
        self.part, self.source, self.names, self.arrays = part, source, names, arrays


def _leaf_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("key", "idx", "name"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return ".".join(parts)


def _is_json_part(value: Any) -> bool:
    if isinstance(value, bool | int | float | str) or value is None:
        return True
    if isinstance(value, list | tuple):
        return all(_is_json_part(v) for v in value)
    return False


def refuse_legacy(folder: Path) -> None:
    """Raise :class:`CheckpointError` when ``folder`` holds a pickled checkpoint (never opened)."""
    legacy = Path(folder) / LEGACY_CHECKPOINT
    if legacy.exists() or legacy.is_symlink():
        raise CheckpointError(
            f"{legacy}: a pickled checkpoint (earlier jaxmobman); pickles can run code when read, so it is not "
            f"opened: delete it and rerun without --resume to start over"
        )


def save(path: Path, meta: dict, loop: dict) -> None:
    """Write the checkpoint: ``meta`` (JSON-able) and the loop state, its JSON-able parts into the
    document and every other part's leaves as arrays."""
    arrays: dict[str, np.ndarray] = {}
    loop_json: dict[str, Any] = {}
    trees: dict[str, list[str]] = {}
    for part, value in loop.items():
        if _is_json_part(value):
            loop_json[part] = value
            continue
        if isinstance(value, SavedTree):  # read from a checkpoint and not restored: saved as it was
            arrays.update(value.arrays)
            trees[part] = list(value.names)
            continue
        leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(value))[0]
        names = []
        for leaf_path, leaf in leaves:
            name = f"loop.{part}" + (f".{_leaf_name(leaf_path)}" if leaf_path else "")
            arrays[name] = np.asarray(leaf)
            names.append(name)
        trees[part] = names
    document = {"format": _FORMAT, **meta, "loop": loop_json, "loop_trees": trees}
    text = json.dumps(document).encode()
    arrays[_META] = np.frombuffer(text, np.uint8)
    atomic_write(Path(path), lambda f: f.write(npz_bytes(arrays)))


def load(path: Path) -> tuple[dict, dict]:
    """``(meta, loop)`` of a checkpoint; the loop's array-valued parts as :class:`SavedTree`.

    Raises:
      CheckpointError: the file is not a checkpoint of this format (named, with the reason).
    """
    source = str(path)
    arrays = read_npz(path, MAX_CHECKPOINT_BYTES, error=CheckpointError, what="a tuning checkpoint (.npz)")
    raw = arrays.pop(_META, None)
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise CheckpointError(f"{source}: no {_META} document in it; not a jaxmobman tuning checkpoint")
    # NaN and infinities are data here (a diverged loss in the history), not refused.
    document = parse_json(raw.tobytes(), source, "a tuning checkpoint", CheckpointError, allow_constants=True)
    if not isinstance(document, dict) or document.get("format") != _FORMAT:
        raise CheckpointError(f"{source}: checkpoint format {_short_format(document)}; expected {_FORMAT}")
    loop = document.pop("loop", None)
    trees = document.pop("loop_trees", None)
    if not isinstance(loop, dict) or not isinstance(trees, dict):
        raise CheckpointError(f"{source}: the loop state is missing or not an object")
    for part, names in trees.items():
        if not (isinstance(names, list) and all(isinstance(n, str) and n in arrays for n in names)):
            raise CheckpointError(f"{source}: the arrays of loop part {part!r} are missing")
        loop[part] = SavedTree(part, source, names, {n: arrays[n] for n in names})
    return document, loop


def _short_format(document: Any) -> str:
    return repr(document.get("format")) if isinstance(document, dict) else f"of a {type(document).__name__}"


def restore(loop: dict, templates: dict[str, Any]) -> None:
    """Replace each :class:`SavedTree` in ``loop`` named in ``templates`` by the template pytree
    with the saved leaves, checked against it (names, shapes, dtypes), in place. Parts not named
    stay as they are (and are saved again as they were)."""
    for part, template in templates.items():
        saved = loop.get(part)
        if not isinstance(saved, SavedTree):
            continue
        leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
        names = [f"loop.{part}" + (f".{_leaf_name(p)}" if p else "") for p, _ in leaves]
        if names != saved.names:
            raise CheckpointError(
                f"{saved.source}: loop part {part!r} holds {_few(saved.names)}; this run's method expects {_few(names)}"
            )
        values = []
        for name, (_, leaf) in zip(names, leaves):
            got = saved.arrays[name]
            want = np.asarray(leaf)
            if got.shape != want.shape or got.dtype != want.dtype:
                raise CheckpointError(
                    f"{saved.source}: {name} is {got.shape} {got.dtype}; expected {want.shape} {want.dtype}"
                )
            values.append(jax.numpy.asarray(got) if isinstance(leaf, jax.Array) else got)
        loop[part] = jax.tree_util.tree_unflatten(treedef, values)


def _few(names: list[str], limit: int = 4) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def generator_state(rng: np.random.Generator) -> dict:
    """The state of a NumPy generator as JSON-able data."""
    return rng.bit_generator.state


def generator_from_state(state: Any, source: str) -> np.random.Generator:
    """A PCG64 generator in ``state`` (as :func:`generator_state` gave), checked."""
    if not (isinstance(state, dict) and state.get("bit_generator") == "PCG64"):
        raise CheckpointError(f"{source}: the random generator's state is not a PCG64 state")
    bits = np.random.PCG64()
    try:
        bits.state = state
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise CheckpointError(f"{source}: the random generator's state is not valid ({exc})") from None
    return np.random.Generator(bits)


__all__ = [
    "CHECKPOINT",
    "LEGACY_CHECKPOINT",
    "CheckpointError",
    "load",
    "refuse_legacy",
    "restore",
    "save",
]
