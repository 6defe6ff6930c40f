"""Atomic writes, JSON records, earlier results set aside."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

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
