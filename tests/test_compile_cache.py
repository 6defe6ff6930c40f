"""The persistent compilation cache: a second run of the same sweep compiles nothing new and gives
the same bits; two processes share one folder; it can be turned off."""

import json
import os
import subprocess
import sys

import numpy as np

from jaxmobman.sweep import load_sweep

SWEEP = ["sweep", "--n", "16", "--horizon", "60", "--seed", "2", "--no-progress"]


def _run(args, env=None):
    env = dict(os.environ, **(env or {}))
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen(
        [sys.executable, "-m", "jaxmobman.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _finish(proc) -> tuple[int, str]:
    out, _ = proc.communicate(timeout=300)
    return proc.returncode, out


def _entries(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith("-cache")) if folder.exists() else []


def test_a_second_sweep_loads_every_program_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = _run([*SWEEP, "--out", str(tmp_path / "cold"), "--compile-cache", str(cache)])
    rc, out = _finish(first)
    assert rc == 0, out
    cold = _entries(cache)
    assert cold, "the first run wrote no compiled program"
    # Two processes at once on the warm folder (reads and writes go through JAX's file lock).
    runs = [_run([*SWEEP, "--out", str(tmp_path / f"warm{i}"), "--compile-cache", str(cache)]) for i in (1, 2)]
    for rc, out in map(_finish, runs):
        assert rc == 0, out
    assert _entries(cache) == cold  # nothing compiled anew
    _, m_cold = load_sweep(tmp_path / "cold")
    for i in (1, 2):
        _, m_warm = load_sweep(tmp_path / f"warm{i}")
        for name in m_cold:
            np.testing.assert_array_equal(m_cold[name], m_warm[name], err_msg=name)
    summary = json.loads((tmp_path / "warm1" / "summary.json").read_text())
    assert summary["n"] == 16


def test_the_cache_can_be_turned_off_and_a_bad_folder_is_refused(tmp_path):
    cache = tmp_path / "cache"
    off = _run([*SWEEP, "--out", str(tmp_path / "a"), "--no-compile-cache"], {"JAXMOBMAN_COMPILE_CACHE": str(cache)})
    rc, out = _finish(off)
    assert rc == 0, out
    assert _entries(cache) == []
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    bad = _run([*SWEEP, "--out", str(tmp_path / "c"), "--compile-cache", str(blocked)])
    rc, out = _finish(bad)
    assert rc == 2 and "--compile-cache" in out and not (tmp_path / "c" / "summary.json").exists()
