"""The persistent compilation cache: a second run of the same sweep compiles nothing new and gives
the same bits; two processes share one folder; it can be turned off."""

import json

import numpy as np
from cli_helpers import finish, start

from jaxmobman.sweep import load_sweep

SWEEP = ["sweep", "--n", "16", "--horizon", "60", "--seed", "2", "--no-progress"]


def _entries(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith("-cache")) if folder.exists() else []


def test_a_second_sweep_loads_every_program_from_the_cache_and_off_writes_nothing(tmp_path):
    cache, unused = tmp_path / "cache", tmp_path / "unused"
    first = start([*SWEEP, "--out", str(tmp_path / "cold"), "--compile-cache", str(cache)])
    # Beside it, a run with the cache turned off although the environment names a folder.
    off = start(
        [*SWEEP, "--out", str(tmp_path / "off"), "--no-compile-cache"], {"JAXMOBMAN_COMPILE_CACHE": str(unused)}
    )
    for rc, out in map(finish, (first, off)):
        assert rc == 0, out
    assert _entries(unused) == []
    cold = _entries(cache)
    assert cold, "the first run wrote no compiled program"
    # Two processes at once on the warm folder (reads and writes go through JAX's file lock).
    runs = [start([*SWEEP, "--out", str(tmp_path / f"warm{i}"), "--compile-cache", str(cache)]) for i in (1, 2)]
    for rc, out in map(finish, runs):
        assert rc == 0, out
    assert _entries(cache) == cold  # nothing compiled anew
    _, m_cold = load_sweep(tmp_path / "cold")
    for name in ("off", "warm1", "warm2"):
        _, m = load_sweep(tmp_path / name)
        for field in m_cold:
            np.testing.assert_array_equal(m_cold[field], m[field], err_msg=f"{name}: {field}")
    summary = json.loads((tmp_path / "warm1" / "summary.json").read_text())
    assert summary["n"] == 16


def test_a_folder_that_cannot_be_written_is_refused(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    bad = start([*SWEEP, "--out", str(tmp_path / "c"), "--compile-cache", str(blocked)])
    rc, out = finish(bad)
    assert rc == 2 and "--compile-cache" in out and not (tmp_path / "c" / "summary.json").exists()


def test_a_folder_filled_without_a_size_limit_is_used(tmp_path):
    # JAX without a size limit writes programs without access-time files; with the limit its
    # eviction reads them and, missing, failed every write: nothing was ever cached there.
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "jit_other-0123-cache").write_bytes(b"a program compiled elsewhere")
    rc, out = finish(start([*SWEEP, "--out", str(tmp_path / "run"), "--compile-cache", str(cache)]))
    assert rc == 0, out
    assert "Error writing persistent compilation cache" not in out
    assert len(_entries(cache)) > 1 and (cache / "jit_other-0123-atime").exists()
