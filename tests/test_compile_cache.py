"""The persistent compilation cache: a second run of the same sweep compiles nothing new and gives
the same bits; two processes share one folder; it can be turned off."""

import json

import numpy as np
from cli_helpers import finish, start

from jaxmobman.sweep import load_sweep

SWEEP = ["sweep", "--n", "16", "--horizon", "60", "--seed", "2", "--no-progress"]


def _entries(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith("-cache")) if folder.exists() else []


def test_a_second_sweep_loads_every_program_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = start([*SWEEP, "--out", str(tmp_path / "cold"), "--compile-cache", str(cache)])
    rc, out = finish(first)
    assert rc == 0, out
    cold = _entries(cache)
    assert cold, "the first run wrote no compiled program"
    # Two processes at once on the warm folder (reads and writes go through JAX's file lock).
    runs = [start([*SWEEP, "--out", str(tmp_path / f"warm{i}"), "--compile-cache", str(cache)]) for i in (1, 2)]
    for rc, out in map(finish, runs):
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
    off = start([*SWEEP, "--out", str(tmp_path / "a"), "--no-compile-cache"], {"JAXMOBMAN_COMPILE_CACHE": str(cache)})
    rc, out = finish(off)
    assert rc == 0, out
    assert _entries(cache) == []
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    bad = start([*SWEEP, "--out", str(tmp_path / "c"), "--compile-cache", str(blocked)])
    rc, out = finish(bad)
    assert rc == 2 and "--compile-cache" in out and not (tmp_path / "c" / "summary.json").exists()
