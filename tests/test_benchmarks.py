"""The NumPy baselines of the benchmark compute the same trajectories as jaxmobman; the bench runs."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.apps.bench import numpy_controller as nc
from jaxmobman.sim.scenario import GeneratorConfig

ROOT = Path(__file__).resolve().parent.parent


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


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The package as a wheel installs it (not editable): built from this tree, installed into a
    folder of its own, imported from there (``PYTHONPATH``) in a process started outside the tree."""
    import shutil
    import subprocess

    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"  # a copy, so the build leaves nothing in this tree
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    shutil.copytree(ROOT / "jaxmobman", source / "jaxmobman", ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp), str(source)], check=True)
    (wheel,) = tmp.glob("jaxmobman-*.whl")
    site = tmp / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True)
    return site


def _run_installed(installed, cwd, args):
    """``jaxmobman *args`` from the installed copy (asserting it is that copy, not this tree)."""
    import os
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(installed)}
    # The console command's own entry (main, then a quick exit): its output must still come out whole.
    code = "import jaxmobman; print(jaxmobman.__file__); jaxmobman.apps.cli.entry()"
    run = subprocess.run(
        [sys.executable, "-c", "import jaxmobman.cli; " + code, *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.splitlines()[0].startswith(str(installed))  # the installed copy, not this tree
    return run


@pytest.mark.packaging
def test_a_normal_install_runs_a_sweep_and_ships_its_files(installed, tmp_path):
    run = _run_installed(
        installed, tmp_path, ["sweep", "--n", "4", "--horizon", "20", "--out", str(tmp_path / "sweep")]
    )
    assert "success rate" in run.stdout and "summary.json" in run.stdout  # all of it, through the quick exit
    assert json.loads((tmp_path / "sweep" / "summary.json").read_text())["n"] == 4
    shipped = {p.name for p in (installed / "jaxmobman" / "apps" / "teleop" / "static").iterdir()}
    assert shipped == {p.name for p in (ROOT / "jaxmobman" / "apps" / "teleop" / "static").iterdir()}  # the live page


@pytest.mark.packaging
@pytest.mark.slow  # about 75 s: the bench compiles the sweep program of every controller
def test_bench_runs_from_a_normal_install_and_writes_a_record_with_its_ratios(installed, tmp_path):
    out = tmp_path / "bench.json"
    _run_installed(installed, tmp_path, ["bench", "--quick", "--out", str(out)])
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
    for name in jm.CONTROLLERS:  # every controller of the testbed, timed beside the paper's
        assert record["controllers"][name]["env_steps_per_s"] > 0
    assert record["controllers"]["qp"]["ratio_vs_paper"] == pytest.approx(
        record["controllers"]["qp"]["env_steps_per_s"] / record["env_steps_per_s"]
    )


def _gradient_cuts():
    """``benchmarks/gradient_cuts.py`` as a module (the scripts import ``benchmarks`` from the root)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from benchmarks import gradient_cuts

    return gradient_cuts


def test_gradient_cuts_refuse_an_unknown_or_repeated_cut_and_undo_their_patch(capsys):
    from jaxmobman.controllers import paper

    gc = _gradient_cuts()

    with pytest.raises(SystemExit):
        gc.main(["--cuts", "bounds,plant"])
    err = capsys.readouterr().err
    assert "--cuts" in err and "'plant'" in err and "input_gradients" in err  # the flag, the value, the choices
    with pytest.raises(ValueError, match="distinct"):
        gc.check_cuts(["bounds", "bounds"])
    originals = (paper.make_context, paper.PaperController.input_bounds)
    for name in ("context", "bounds"):
        with gc.cut(name):
            assert (paper.make_context, paper.PaperController.input_bounds) != originals
        assert (paper.make_context, paper.PaperController.input_bounds) == originals


@pytest.mark.slow  # about 60 s: three gradient programs compile
def test_a_gradient_cut_changes_the_gradient_not_the_loss():
    record = _gradient_cuts().run(n=8, horizon=50, repeats=2, cuts=("pseudo_inverse",), log=lambda _: None)
    r = record["pseudo_inverse"]
    assert r["gradient_changed"]  # J̄*'s dependence on q carries a cotangent in 2.5 s of driving
    assert r["loss_relative_change"] < 1e-5  # the values are the same, to rounding
    assert np.isfinite(r["speedup_mean"]) and r["speedup_mean"] > 0 and r["over_forward"] > 0
    assert record["gradient"]["over_forward"] > 0 and record["forward"]["s"] > 0


def test_the_hostile_probe_table_reads_its_records_by_case_and_hides_scratch_paths():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from benchmarks import hostile_probe

    before = {
        "a case": {"outcome": "traceback", "last_line": "KeyError: 'x' in /tmp/tmpab12/case03/run", "peak_mb": 900}
    }
    after = {"a case": {"outcome": "exit 2", "last_line": "jaxmobman: error: /tmp/tmpcd/case03/run: refused"}}
    lines = hostile_probe.table(before, after).splitlines()
    assert lines[0] == "| case | before | after |" and len(lines) == 3
    assert (
        lines[2]
        == "| a case | traceback: KeyError: 'x' in run (peak_mb=900) | exit 2: jaxmobman: error: run: refused |"
    )
    # The committed records hold every case of both runs.
    records = ROOT / "docs" / "records" / "hardening"
    cases = [json.loads((records / f"probe_{side}.json").read_text())["cases"] for side in ("before", "after")]
    assert list(cases[0]) == list(cases[1]) and len(cases[0]) >= 28
