"""The NumPy baselines of the benchmark compute the same trajectories as jaxmobman; the bench runs."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.scenario import GeneratorConfig

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks import numpy_controller as nc


@pytest.mark.parametrize("form", [nc.rollout_unrolled, nc.rollout_matrix])
def test_numpy_baselines_match_jaxmobman_in_float64(x64, key, form):
    robot, gains, plant, ctrl = jm.Robot(), jm.Gains(), jm.KinematicPlant(), jm.PaperController.original()
    batch = jm.random_scenarios(key, 16, GeneratorConfig(horizon=600, aggressiveness=0.8), robot)
    traj = jm.batch_rollout(plant, ctrl, robot, gains, batch)
    assert int(np.sum(np.asarray(traj.active) == 0)) > 50  # obstacle avoidance is exercised
    params = nc.Params.from_jaxmobman(robot, gains, plant, ctrl, np.float64)
    arrays = [np.asarray(x) for x in (batch.joystick, batch.obstacles, batch.obstacle_mask, batch.q0)]
    q, u = form(params, *arrays, batch.dt, record=True)
    np.testing.assert_allclose(q, traj.q, atol=1e-9)
    np.testing.assert_allclose(u, traj.u_cmd, atol=1e-9)


def test_bench_quick_writes_a_record_with_its_ratios(tmp_path):
    from jaxmobman.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    for key in (
        "env_steps_per_s",
        "numpy_env_steps_per_s",
        "numpy_matrix_env_steps_per_s",
        "python_loop_env_steps_per_s",
        "ratio_vs_numpy",
        "ratio_default_vs_2006",
        "controllers",
        "compile_s",
        "peak_rss_mb",
        "machine",
    ):
        assert key in record, key
    assert record["env_steps_per_s"] > 0 and record["compile_s"] > 0
    # The NumPy baseline is the 2006 form's arithmetic: the ratio compares it with the same controller.
    same = record["controllers"]["paper-2006"]["env_steps_per_s"]
    assert record["ratio_vs_numpy"] == pytest.approx(same / record["numpy_env_steps_per_s"])
    assert record["env_steps_per_s"] == record["controllers"]["paper"]["env_steps_per_s"]
    assert record["machine"]["cores"] >= 1
