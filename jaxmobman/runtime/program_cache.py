"""Traced programs kept beside the compilation cache, so a warm sweep does not trace its step again.

JAX's persistent compilation cache (:mod:`jaxmobman.runtime.compile_cache`) skips XLA's compilation,
but a program is still traced and lowered in Python before the cache is read: seconds for the MJX
sweep and the gradient of the tuning loss (the *Performance* guide has the measured times). A
sweep's chunk program, the scenario generator and the tuning's programs (gradient,
population losses, validation) are therefore exported once (``jax.export``, StableHLO) into
``<compilation cache>/programs/`` and loaded from there on the next run, which then only reads
the compiled program. Within a process, a program loaded once is the same function afterwards.

An entry is found by a key of everything the traced program depends on: this package's source
(every ``.py`` file of ``jaxmobman``), the versions of JAX, MuJoCo and MJX, the backend, the JAX
settings that change tracing (64-bit, matmul precision), a description of the static
configuration (plant, controller, control period: :func:`describe`) and the shapes and dtypes of
the arguments. A configuration that cannot be described exactly (an object of a type defined
outside this package, a user's controller say) is never cached, nor is a program that export
cannot hold (the C MuJoCo tier's host callbacks): those are traced as before. The
folder follows the compilation cache: none when that is off. Entries are written atomically; an
unreadable one is ignored and written again. Deleting the folder is always safe.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxmobman.runtime import programs
from jaxmobman.runtime.files import atomic_write

#: Subfolder of the compilation cache's folder.
FOLDER = "programs"
_PACKAGE = Path(__file__).resolve().parent


def folder() -> Path | None:
    """Where programs are kept: ``programs/`` in the compilation cache's folder, None when it is off."""
    if not jax.config.jax_enable_compilation_cache or not jax.config.jax_compilation_cache_dir:
        return None
    return Path(jax.config.jax_compilation_cache_dir) / FOLDER


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of every ``.py`` file of the package (paths and contents)."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    from importlib import metadata

    found = []
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            found.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name}=none")
    return ",".join(found)


def describe(obj: Any) -> str | None:
    """An exact text of a static configuration object, or None where it cannot be given.

    Numbers, strings, None, tuples, lists and dicts of them; arrays by dtype, shape and a digest
    of their bytes; dataclasses and named tuples field by field; and objects of this package's
    own types by their attributes. Anything else (a type defined outside this package) gives None.
    """
    if obj is None or isinstance(obj, bool | int | float | str):
        return repr(obj)
    if isinstance(obj, tuple | list):
        parts = [describe(x) for x in obj]
        return None if None in parts else f"{type(obj).__name__}({','.join(parts)})"
    if isinstance(obj, dict):
        items = [(describe(k), describe(v)) for k, v in obj.items()]
        if any(k is None or v is None for k, v in items):
            return None
        return "dict(" + ",".join(f"{k}:{v}" for k, v in sorted(items)) + ")"
    if isinstance(obj, np.ndarray | jax.Array | np.generic):
        array = np.asarray(obj)
        return f"array({array.dtype},{array.shape},{hashlib.sha256(array.tobytes()).hexdigest()[:16]})"
    kind = type(obj)
    if not kind.__module__.startswith("jaxmobman."):
        return None
    if dataclasses.is_dataclass(obj):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    elif hasattr(obj, "_fields"):  # a named tuple
        fields = obj._asdict()
    else:
        fields = dict(vars(obj))
    inner = describe(fields)
    return None if inner is None else f"{kind.__module__}.{kind.__qualname__}{inner}"


def key(name: str, static: tuple, args: tuple) -> str | None:
    """The entry's name for program ``name`` of configuration ``static`` on ``args``, or None
    when ``static`` cannot be described (see :func:`describe`)."""
    text = describe(static)
    if text is None:
        return None
    leaves, tree = jax.tree.flatten(args)
    avals = ",".join(f"{np.dtype(x.dtype)}{tuple(x.shape)}" for x in leaves)
    parts = [
        name,
        source_digest(),
        _versions(),
        jax.default_backend(),
        f"x64={jax.config.jax_enable_x64},precision={jax.config.jax_default_matmul_precision}",
        text,
        str(tree),
        avals,
    ]
    return f"{name}-{hashlib.sha256(chr(0).join(parts).encode()).hexdigest()[:32]}"


def load_or_export(name: str, static: tuple, fn: Callable, args: tuple, out_tree) -> Callable:
    """``fn`` (a jitted function of ``args``' structure) as a program loaded from the folder, or
    exported into it now; ``fn`` itself when there is no folder or ``static`` cannot be described.

    The returned function is jitted (it can be lowered and compiled ahead of time); it takes
    arguments of ``args``' structure (arrays or ``jax.ShapeDtypeStruct``) and returns
    ``out_tree``'s (a ``PyTreeDef`` of ``fn``'s result), on the devices of its arguments.
    """
    where = folder()
    entry = None if where is None else key(name, static, args)
    if entry is None:
        return fn
    path = where / f"{entry}.stablehlo"
    kept = _LOADED.get(path)
    if kept is None:
        kept = _LOADED[path] = _load_or_export(path, fn, args, out_tree)
    return kept


#: The programs this process has loaded or exported, by their entry's path: a program called again
#: (every validation of a tuning run, say) is the same jitted function, compiled once per device.
_LOADED: dict[Path, Callable] = {}
programs.register("jaxmobman.runtime.program_cache.load_or_export", _LOADED.clear, lambda: len(_LOADED))


def _load_or_export(path: Path, fn: Callable, args: tuple, out_tree) -> Callable:
    from jax import export

    exported = None
    if path.exists():
        try:
            exported = export.deserialize(bytearray(path.read_bytes()))
        except Exception:  # unreadable (cut short, another version): written again below
            exported = None
    if exported is None:
        leaves, in_tree = jax.tree.flatten(args)

        def flat(*xs):
            return jax.tree.leaves(fn(*jax.tree.unflatten(in_tree, xs)))

        specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        try:
            exported = export.export(jax.jit(flat))(*specs)
        except Exception:  # a program export cannot hold (host callbacks, say): traced as before
            return fn
        try:
            blob = exported.serialize()
            atomic_write(path, lambda f: f.write(blob))
        except (OSError, ImportError):
            pass  # a folder that cannot be written, or no flatbuffers: the program still runs

    def run(*call_args):
        return jax.tree.unflatten(out_tree, exported.call(*jax.tree.leaves(call_args)))

    return jax.jit(run)
