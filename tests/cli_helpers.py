"""The ``jaxmobman`` command in a subprocess, for the tests that need several at once."""

import os
import subprocess
import sys


def start(args: list[str], env: dict | None = None) -> subprocess.Popen:
    """``python -m jaxmobman.cli *args`` in the background (stdout and stderr together); ``env``
    adds to this process's environment, less any ``XLA_FLAGS``."""
    env = dict(os.environ, **(env or {}))
    env.pop("XLA_FLAGS", None)
    command = [sys.executable, "-m", "jaxmobman.cli", *args]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, timeout: float = 1100) -> tuple[int, str]:
    """Wait for a command of :func:`start`: ``(exit status, output)``; killed past ``timeout`` (just
    under the slow group's case timeout: a sweep of a few scenarios took over 300 s on two cores
    shared with three other suites, and was killed while compiling)."""
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out
