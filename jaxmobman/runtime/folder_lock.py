"""A lock on an output folder, so that two writers never mix their results in it.

The lock is a file created exclusively (``O_CREAT | O_EXCL``, which also works on a shared file
system across hosts) holding who holds it: process id, host, start time and what it runs. A lock
left by a process that died on this host is taken over (with a message); one held from another
host is refused with the holder named, and the message says which file to remove if that holder
is gone.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path


class FolderLockError(ValueError):
    """The folder is held by another writer (the message names it)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: A lock file is written right after it is created; one still empty or unreadable after this
#: many seconds was left by a writer killed in between (or is not a lock), and is taken over.
UNWRITTEN_LOCK_S = 10.0
#: The most bytes of a lock file read (a holder's record is about a hundred).
MAX_LOCK_BYTES = 64 * 1024


def read_holder(lock: Path) -> dict:
    """What a lock file says of its holder ({} if missing, unreadable or not a JSON object)."""
    from jaxmobman.runtime.safe_files import read_json

    try:
        holder = read_json(lock, MAX_LOCK_BYTES, "a lock file")
    except ValueError:
        return {}
    return holder if isinstance(holder, dict) else {}


def _age(lock: Path) -> float | None:
    """Seconds since ``lock`` was last written (None if it is gone)."""
    try:
        return max(0.0, time.time() - lock.stat().st_mtime)
    except OSError:
        return None


def is_live(holder: dict) -> bool:
    """Whether the holder may still run: always for another host (it cannot be checked from here)."""
    if holder.get("host") != socket.gethostname():
        return True
    pid = holder.get("pid")
    return isinstance(pid, int) and _alive(pid)


def describe(holder: dict) -> str:
    parts = [f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}"]
    if holder.get("since"):
        parts.append(f"since {holder['since']}")
    if holder.get("run_id"):
        parts.append(f"run {holder['run_id']}")
    return ", ".join(parts)


@contextlib.contextmanager
def hold(lock: Path, what: dict | None = None, log: Callable[[str], None] = print) -> Iterator[dict]:
    """Hold ``lock`` (a file path) for the duration of the ``with`` block.

    Raises:
      FolderLockError: when another live writer holds it, naming the holder.
    """
    lock = Path(lock)
    lock.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    me.update(what or {})
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if lock.is_symlink() or not lock.is_file():
                raise FolderLockError(f"{lock}: is not a lock file (a folder, link or device); remove it") from None
            holder = read_holder(lock)
            if holder and not is_live(holder):
                log(f"{lock}: taking over the lock of a writer that is gone ({describe(holder)})")
                lock.unlink(missing_ok=True)
                continue
            if not holder:  # being written right now by another process, or left empty: look again
                time.sleep(0.05)
                holder = read_holder(lock)
            if not holder:
                age = _age(lock)
                if age is None:  # removed meanwhile: try again
                    continue
                if age >= UNWRITTEN_LOCK_S:
                    log(
                        f"{lock}: taking over a lock file that is empty or unreadable after {age:.0f} s "
                        "(its writer was stopped before it wrote it)"
                    )
                    lock.unlink(missing_ok=True)
                    continue
                raise FolderLockError(
                    f"{lock}: a lock file that is empty or unreadable, written {age:.1f} s ago: another sweep may be "
                    f"starting here; if none is, remove {lock} (one older than {UNWRITTEN_LOCK_S:g} s is taken over)"
                ) from None
            raise FolderLockError(
                f"{lock.parent}: another sweep is writing here ({describe(holder)}); wait for it to finish, "
                f"or remove {lock} if that process is gone"
            ) from None
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(me))
        break
    else:
        raise FolderLockError(
            f"{lock}: could not take the lock (it was removed and made again three times meanwhile: another "
            f"writer is starting here); try again, or remove {lock} if no other sweep runs"
        )
    try:
        yield me
    finally:
        holder = read_holder(lock)
        if (holder.get("pid"), holder.get("host")) == (me["pid"], me["host"]):
            lock.unlink(missing_ok=True)


def live_locks(folder: Path, pattern: str) -> list[tuple[Path, dict]]:
    """The lock files matching ``pattern`` in ``folder`` whose holders may still run."""
    out = []
    for path in sorted(Path(folder).glob(pattern)):
        holder = read_holder(path)
        if holder and is_live(holder):
            out.append((path, holder))
    return out
