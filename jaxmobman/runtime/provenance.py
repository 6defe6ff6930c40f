"""What made a result: the command, the commit, the machine and the date, stamped on every record
the documentation renders (``docs/records/``, the ``record`` directive of ``docs/_ext/records.py``)."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path


def commit(root: str | Path | None = None) -> str:
    """The source tree's commit (``git describe --always --dirty``), or ``"unknown"`` outside a clone."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what :mod:`platform` knows of it."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def machine() -> str:
    """One line: the cores this process may use, the CPU model, and JAX's backend and devices."""
    import jax

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cores} cores ({cpu_model()}), JAX {jax.__version__} on {jax.default_backend()} x{jax.device_count()}"


def command(argv: list[str] | None = None, program: str | None = None) -> str:
    """The command line that is running, as a user would type it (``program`` replaces argv[0])."""
    argv = list(sys.argv if argv is None else argv)
    head = program if program is not None else os.path.basename(argv[0]) if argv else ""
    return " ".join([head, shlex.join(argv[1:])]).strip()


def stamp(record: dict, command_line: str | None = None) -> dict:
    """``record`` with its ``command``, ``commit``, ``machine`` and ``date`` (UTC) added in front."""
    return {
        "command": command_line if command_line is not None else command(),
        "commit": commit(),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **record,
    }


def write_record(path: str | Path, data: dict, program: str, argv: list[str] | None = None) -> Path:
    """Write ``data`` stamped (:func:`stamp`) as the record ``path``, atomically; ``program`` and
    ``argv`` (default: this process's arguments) are the command it is stamped with."""
    from jaxmobman.runtime.files import write_json

    line = command(["", *(sys.argv[1:] if argv is None else argv)], program=program)
    return write_json(path, stamp(data, line), indent=1)
