"""A sweep as two jax.distributed processes on loopback, one device each, gathered over JAX's
collectives: bitwise the single-process sweep, with no folder shared."""

import socket

import numpy as np
import pytest
from cli_helpers import finish, start

from jaxmobman.apps.cli import main
from jaxmobman.eval.sweep import load_sweep

ONE_DEVICE = {"JAXMOBMAN_HOST_DEVICES": "1"}
SWEEP = ["sweep", "--n", "40", "--horizon", "120", "--seed", "9", "--chunk-size", "8", "--no-progress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # three sweeps over jax.distributed
def test_two_processes_give_the_single_process_results_bitwise(tmp_path):
    port = _free_port()
    coordinator = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    job = [
        start([*SWEEP, "--out", str(tmp_path / f"host{i}"), *coordinator, "--process-id", str(i)], ONE_DEVICE)
        for i in (0, 1)
    ]
    single = start([*SWEEP, "--out", str(tmp_path / "single")], ONE_DEVICE)
    for rc, out in map(finish, [*job, single]):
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
def test_bad_distributed_flags_are_refused_by_name(tmp_path, flags, message, capsys):
    # In this process: each is refused while the flags are read, before JAX is set up or any work.
    with pytest.raises(SystemExit) as info:
        main([*SWEEP, "--out", str(tmp_path / "x"), *flags])
    err = capsys.readouterr().err
    assert info.value.code == 2 and message in err, err[-2000:]
    assert not (tmp_path / "x").exists()
