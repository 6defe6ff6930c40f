"""A sweep as two jax.distributed processes on loopback, one device each, gathered over JAX's
collectives: bitwise the single-process sweep, with no folder shared."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxmobman.sweep import load_sweep

SWEEP = ["sweep", "--n", "40", "--horizon", "120", "--seed", "9", "--chunk-size", "8", "--no-progress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args):
    env = dict(os.environ, JAXMOBMAN_HOST_DEVICES="1")
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen(
        [sys.executable, "-m", "jaxmobman.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _finish(proc) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


def test_two_processes_give_the_single_process_results_bitwise(tmp_path):
    port = _free_port()
    coordinator = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    job = [_start([*SWEEP, "--out", str(tmp_path / f"host{i}"), *coordinator, "--process-id", str(i)]) for i in (0, 1)]
    single = _start([*SWEEP, "--out", str(tmp_path / "single")])
    for rc, out in map(_finish, [*job, single]):
        assert rc == 0, out[-3000:]
    s_job, m_job = load_sweep(tmp_path / "host0")
    s_one, m_one = load_sweep(tmp_path / "single")
    assert s_job["processes"] == 2 and s_one["processes"] == 1 and s_job["n"] == 40
    assert m_job.keys() == m_one.keys()
    for name in m_one:
        np.testing.assert_array_equal(m_job[name], m_one[name], err_msg=name)
    for name in ("success_rate", "collision_rate", "tracking_rmse_mean", "run_id"):
        assert s_job[name] == s_one[name], name
    # Process 1 wrote no results and kept no chunks: nothing on its host but the empty folder.
    assert not (tmp_path / "host1" / "summary.json").exists()
    assert not (tmp_path / "host1" / "chunks").exists() and not (tmp_path / "host0" / "chunks").exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--coordinator", "127.0.0.1:1"], "missing"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "expected HOST:PORT"),
        (
            ["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
            "expected an integer in [0, 2)",
        ),
        (["--part", "0/2", "--num-processes", "2", "--process-id", "0", "--coordinator", "h:1"], "--part and the"),
    ],
)
def test_bad_distributed_flags_are_refused_by_name(tmp_path, flags, message):
    rc, out = _finish(_start([*SWEEP, "--out", str(tmp_path / "x"), *flags]))
    assert rc == 2 and message in out, out[-2000:]
