"""Hostile use of `jaxmobman sweep`: two writers in one --out, mixed files, resuming a finished sweep."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxmobman.apps.cli import main
from jaxmobman.eval.sweep import LOCK_NAME, load_sweep

TINY = ["--n", "4", "--horizon", "60", "--no-progress"]


def _sweep(out, *extra):
    return main(["sweep", *TINY, "--out", str(out), *extra])


def test_a_second_sweep_into_a_busy_folder_is_refused_with_the_holder_named(tmp_path, capsys):
    """A real sweep runs in another process; a second one into the same --out is refused while it
    holds the folder, and the first one's results are whole and its own."""
    out = tmp_path / "d"
    # It holds the folder from before it compiles (several seconds) to its end: time enough.
    args = ["sweep", "--n", "64", "--horizon", "200", "--seed", "3", "--out", str(out), "--no-progress"]
    log = tmp_path / "first.log"
    with open(log, "wb") as sink:
        first = subprocess.Popen([sys.executable, "-m", "jaxmobman.cli", *args], stdout=sink, stderr=sink)
    try:
        deadline = time.time() + 120
        while not (out / LOCK_NAME).exists():
            assert first.poll() is None, log.read_text()
            assert time.time() < deadline
            time.sleep(0.05)
        with pytest.raises(SystemExit):
            _sweep(out, "--seed", "7")
        err = capsys.readouterr().err
        assert "another sweep is writing here" in err and f"pid {first.pid}" in err
    finally:
        assert first.wait(timeout=300) == 0, log.read_text()
    summary, metrics = load_sweep(out)
    assert summary["seed"] == 3 and summary["n"] == 64 and metrics["success"].shape == (64,)
    assert not (out / LOCK_NAME).exists()  # released


def test_a_lock_left_by_a_dead_process_is_taken_over_and_a_live_one_is_not(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        holder = {"pid": sleeper.pid, "host": socket.gethostname(), "since": "earlier", "run_id": "abc"}
        (out / LOCK_NAME).write_text(json.dumps(holder))
        with pytest.raises(SystemExit):
            _sweep(out)
        assert f"pid {sleeper.pid} on {socket.gethostname()}" in capsys.readouterr().err
    finally:
        sleeper.kill()
        sleeper.wait()
    assert _sweep(out) == 0  # the holder is gone: its lock is taken over
    assert "taking over the lock" in capsys.readouterr().out
    # A part of another run may not write while a whole sweep holds the folder, and vice versa.
    (out / ".sweep-part-1-of-2.lock").write_text(json.dumps({**holder, "pid": os.getpid()}))
    with pytest.raises(SystemExit):
        _sweep(out)
    assert "parts of one sweep share a folder" in capsys.readouterr().err


def test_a_mixed_pair_of_summary_and_metrics_is_detected(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert _sweep(a, "--seed", "0") == 0 and _sweep(b, "--seed", "1") == 0
    shutil.copy(b / "metrics.npz", a / "metrics.npz")  # as a kill between the two renames would leave
    with pytest.raises(ValueError, match="from different sweeps"):
        load_sweep(a)
    summary, metrics = load_sweep(b)
    assert summary["run_id"] == str(np.load(b / "metrics.npz")["run_id"]) and "run_id" not in metrics


def test_resume_after_completion_does_nothing(tmp_path, capsys):
    out = tmp_path / "d"
    assert _sweep(out) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert _sweep(out, "--resume") == 0
    assert "already complete" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
