"""JAX's persistent compilation cache, on by default for the command line and the notebooks.

A sweep, a tuning run or an MJX tier spends most of a short run compiling (the documentation's
*Performance* guide has the measured times). The cache keeps every
compiled program on disk, keyed by the program, the JAX version, the devices and the XLA flags,
so a second run of the same work loads it instead.

Where it lives, first match wins:

- ``JAXMOBMAN_COMPILE_CACHE``: a folder, or ``off`` to turn the cache off;
- ``JAX_COMPILATION_CACHE_DIR``: JAX's own setting, respected when set;
- ``$XDG_CACHE_HOME/jaxmobman/xla``, else ``~/.cache/jaxmobman/xla``.

The command line takes ``--compile-cache DIR`` and ``--no-compile-cache`` on every command.
Several processes may share one folder: with a size limit (:data:`MAX_BYTES`, least recently used
entries evicted) JAX serialises every read and write of it through a file lock (``filelock``),
so no process reads an entry another is still writing. Deleting the folder is always safe.

A folder JAX filled without a size limit (``JAX_COMPILATION_CACHE_DIR`` used elsewhere) holds its
programs without the access-time files the limit's eviction reads; JAX would then fail every
write to it. :func:`enable` gives such entries an access time first.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

#: The cache's size limit [bytes]; beyond, the least recently used programs are evicted.
MAX_BYTES = 2 << 30

_ENV = "JAXMOBMAN_COMPILE_CACHE"


def default_folder() -> Path | None:
    """The folder the environment names (see the module docstring), or None when it says ``off``."""
    given = os.environ.get(_ENV)
    if given is not None:
        return None if given.strip().lower() in ("off", "0", "no", "false", "") else Path(given).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxmobman" / "xla"


def enable(folder: str | Path | None = None) -> Path | None:
    """Turn the persistent compilation cache on in this process (before JAX compiles anything).

    Args:
      folder: where; None for :func:`default_folder`.

    Returns:
      The folder in use, or None if the cache is off or the folder cannot be written (then
      compilation simply is not cached; nothing fails).
    """
    import jax

    try:
        import filelock  # noqa: F401 (JAX locks the shared folder with it)
    except ImportError:  # a dependency of jaxmobman; without it, sharing the folder would be unsafe
        return None
    folder = default_folder() if folder is None else Path(folder).expanduser()
    if folder is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError:
        return None
    _add_access_times(folder)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every program, even quick ones
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)  # eviction on: reads and writes locked
    return folder


def _add_access_times(folder: Path) -> None:
    """Give every entry of ``folder`` without one an access time (now), in JAX's format (the
    nanoseconds as 8 little-endian bytes in ``KEY-atime`` beside ``KEY-cache``)."""
    for entry in folder.glob("*-cache"):
        atime = entry.with_name(entry.name.removesuffix("-cache") + "-atime")
        if not atime.exists():
            try:
                atime.write_bytes(time.time_ns().to_bytes(8, "little"))
            except OSError:
                pass  # another process's eviction may have removed the entry meanwhile


def disable() -> None:
    """Turn the persistent compilation cache off in this process."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
