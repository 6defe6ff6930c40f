import json
import re

import jax
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.eval.metrics import Metrics


def test_generators_deterministic_per_key_and_chunking():
    cfg = jm.GeneratorConfig(horizon=400, n_obstacles=8)
    a = jm.random_scenarios(jax.random.key(3), 6, cfg)
    b = jm.random_scenarios(jax.random.key(3), 6, cfg)
    c = jm.random_scenarios(jax.random.key(3), 3, cfg, start=3)
    for x, y, z in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), jax.tree_util.tree_leaves(c)):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x[3:], z)


@pytest.mark.parametrize("layout", ["uniform", "clusters", "corridor"])
def test_generators_respect_their_bounds(layout):
    robot = jm.Robot()
    cfg = jm.GeneratorConfig(horizon=500, n_obstacles=10, layout=layout, max_speed=0.6)
    sc = jm.random_scenarios(jax.random.key(0), 64, cfg)
    jm.validate_scenarios(sc, robot)
    dist = np.linalg.norm(np.asarray(sc.obstacles) - np.asarray(sc.q0)[:, None, 2:4], axis=-1)
    assert dist.min() >= cfg.free_radius * 0.999
    assert np.linalg.norm(np.asarray(sc.joystick), axis=-1).max() <= cfg.max_speed + 1e-5
    lim = np.asarray(robot.joint_limits)
    assert np.all((np.asarray(sc.q0)[:, :2] > lim[:, 0]) & (np.asarray(sc.q0)[:, :2] < lim[:, 1]))


def test_scenario_file_round_trip(tmp_path):
    sc = jm.random_scenarios(jax.random.key(0), 4, jm.GeneratorConfig(horizon=50))
    path = jm.save_scenarios(tmp_path / "s.npz", sc)
    back = jm.load_scenarios(path)
    for x, y in zip(jax.tree_util.tree_leaves(sc), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(x, y)
    assert back.dt == sc.dt


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _good(n=2, t=20, k=3):
    return dict(
        joystick=np.zeros((n, t, 2), np.float32),
        dt=np.float64(0.01),
        obstacles=np.full((n, k, 2), 5.0, np.float32),
        obstacle_mask=np.ones((n, k), bool),
        q0=np.tile(np.array([0.6, -1.2, 0, 0, 0, 0, 0], np.float32), (n, 1)),
    )


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: a.update(joystick=np.zeros((2, 20, 3), np.float32)), r"joystick has shape \(2, 20, 3\)"),
        (lambda a: a["joystick"].__setitem__((1, 4, 0), np.nan), r"joystick\[1, 4, 0\] = nan"),
        (lambda a: a["obstacles"].__setitem__((1, 2, 1), np.inf), r"obstacles\[1, 2, 1\] = inf"),
        (lambda a: a.update(dt=np.float64(0.0)), r"dt = 0: expected a control period"),
        (lambda a: a["q0"].__setitem__((1, 1), 3.0), r"q0\[1, 1\] = 3 rad is outside the joint limits"),
        (lambda a: a["obstacles"].__setitem__((1, 0), [0.1, 0.0]), r"scenario 1 starts in collision"),
        (lambda a: a.update(q0=np.zeros((2, 6), np.float32)), r"q0 has shape \(2, 6\)"),
        (lambda a: a.update(obstacle_mask=np.ones((2, 3), np.int32)), r"obstacle_mask has dtype int32"),
        (lambda a: a.pop("obstacles"), r"missing array 'obstacles'"),
    ],
)
def test_bad_scenario_files_get_clear_errors(tmp_path, change, match):
    arrays = _good()
    change(arrays)
    path = _write(tmp_path / "bad.npz", **arrays)
    with pytest.raises(jm.ScenarioError, match=match):
        jm.load_scenarios(path)


def test_cli_sweep_writes_files_and_repeats_identically(tmp_path, capsys):
    args = ["sweep", "--n", "6", "--seed", "2", "--horizon", "150", "--chunk-size", "4", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "success rate" in out
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    for key in (
        "n",
        "seed",
        "tier",
        "success_rate",
        "success_ci95",
        "collision_rate",
        "joint_limit_violation_rate",
        "actuator_limit_violation_rate",
        "max_abs_u_ratio",
        "tracking_rmse_mean",
        "tracking_rmse_p95",
        "min_clearance_p05",
        "speed_ratio_mean",
        "env_steps",
        "wall_s",
        "env_steps_per_s",
        "version",
        "gains",
    ):
        assert key in sa, key
    for key in ("success_rate", "collision_rate", "tracking_rmse_mean", "min_clearance_p05"):
        assert sa[key] == sb[key]
    m = np.load(tmp_path / "a" / "metrics.npz")
    assert m["success"].shape == (6,)
    assert not (tmp_path / "a" / "chunks").exists()


def test_cli_sweep_replays_a_scenario_file_and_saves_scenarios(tmp_path):
    # A random sweep draws its scenarios on each device; the saved scenarios, replayed from the
    # file, give every metric bit for bit (two chunks, one padded).
    saved = tmp_path / "sc.npz"
    common = ["--chunk-size", "4", "--no-progress"]
    random_run = ["sweep", "--n", "6", "--horizon", "300", "--aggressiveness", "1", "--out", str(tmp_path / "a")]
    random_run += ["--extent", "2.5", "--obstacle-fill", "0.25"]
    assert main([*random_run, *common, "--save-scenarios", str(saved)]) == 0
    drawn = jm.load_scenarios(saved)
    reach = np.linalg.norm(np.asarray(drawn.obstacles) - np.asarray(drawn.q0)[:, None, 2:4], axis=-1)
    assert 1.0 <= reach.min() and reach.max() <= 2.5 * (1 + 1e-6)  # free radius 1 m, --extent 2.5 m (default 4)
    assert 0 < np.asarray(drawn.obstacle_mask).mean() < 0.5  # --obstacle-fill 0.25 of the 72 slots (default 0.8)
    assert main(["sweep", "--scenarios", str(saved), "--out", str(tmp_path / "b"), *common]) == 0
    a = np.load(tmp_path / "a" / "metrics.npz")
    b = np.load(tmp_path / "b" / "metrics.npz")
    for name in Metrics._fields:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["sweep", "--n", "0", "--out", "X"], r"--n = 0: expected an integer in \[1, 2147483647\]"),
        (["sweep", "--n", "4", "--out", "/proc/forbidden/x"], "--out /proc/forbidden/x: cannot write there"),
        (["sweep", "--n", "4", "--out", "X", "--gains", "missing.json"], "not found; expected a gains file"),
        (["sweep", "--n", "4", "--out", "X", "--tier", "bullet"], "invalid choice: bullet"),
        (["sweep", "--n", "4", "--out", "X", "--aggressiveness", "2"], r"aggressiveness = 2\.0: expected in \[0, 1\]"),
        (["sweep", "--n", "4", "--out", "X", "--obstacle-fill", "-0.1"], r"--obstacle-fill = -0\.1: expected in \["),
        (["sweep", "--n", "4", "--out", "X", "--extent", "0.5"], r"--extent = 0\.5: expected > free_radius = 1\.0"),
    ],
)
def test_cli_bad_flags_get_clear_errors(tmp_path, capsys, monkeypatch, argv, match):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert re.search(match, capsys.readouterr().err.replace("'", ""))


def test_cli_bad_gains_file(tmp_path, capsys):
    bad = tmp_path / "g.json"
    gains = jm.Gains().to_dict()
    gains["K"] = [1.0, -1.0, 1.0, 1.0]
    bad.write_text(json.dumps(gains))
    with pytest.raises(SystemExit):
        main(["sweep", "--n", "2", "--out", str(tmp_path / "o"), "--gains", str(bad)])
    assert "Gains.K" in capsys.readouterr().err


def test_cli_reproduce_writes_figures_and_trajectory(tmp_path):
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    for name in ("speed_setpoint.png", "planar_view.png", "constraints.png", "trajectory.npz", "report.json"):
        assert (tmp_path / name).stat().st_size > 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["obstacle_avoidance_spans"] >= 3 and not report["collision"]
    assert report["spans_with_filtered_speed_below_commanded"] >= 3
    assert report["max_accel_ratio"] <= 1.0 + 1e-5
    # The 2006 form alongside, with its own figures: slowed in every span, within speed limits.
    old = report["2006_form"]
    assert not any(old["controller"]["fixes"].values()) and all(report["controller"]["fixes"].values())
    assert old["spans_with_filtered_speed_below_commanded"] == old["obstacle_avoidance_spans"] >= 3
    assert not old["collision"] and (tmp_path / "2006" / "speed_setpoint.png").stat().st_size > 0


def test_resume_after_interruption_equals_uninterrupted_run(tmp_path, monkeypatch):
    from jaxmobman.eval import sweep

    cfg = sweep.SweepConfig(n=10, seed=4, chunk_size=4, generator=jm.GeneratorConfig(horizon=120))
    sweep.run_sweep(cfg, tmp_path / "full", progress=False)

    real_runner = sweep.chunk_runner
    calls = []

    def interrupted_runner(*args, **kwargs):
        run = real_runner(*args, **kwargs)

        def wrapped(chunk, *shared):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt  # killed half way, during the second chunk
            return run(chunk, *shared)

        return wrapped

    monkeypatch.setattr(sweep, "chunk_runner", interrupted_runner)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(cfg, tmp_path / "cut", progress=False)
    assert len(list((tmp_path / "cut" / "chunks").glob("chunk_*.npz"))) == 1
    assert not (tmp_path / "cut" / "summary.json").exists()

    counted = []

    def counting_runner(*args, **kwargs):
        run = real_runner(*args, **kwargs)

        def wrapped(chunk, *shared):
            counted.append(1)
            return run(chunk, *shared)

        return wrapped

    monkeypatch.setattr(sweep, "chunk_runner", counting_runner)
    summary = sweep.run_sweep(cfg, tmp_path / "cut", resume=True, progress=False)
    assert len(counted) == 2  # only the two missing chunks of three
    full = np.load(tmp_path / "full" / "metrics.npz")
    cut = np.load(tmp_path / "cut" / "metrics.npz")
    for name in full.files:
        np.testing.assert_array_equal(full[name], cut[name])
    assert summary["success_rate"] == json.loads((tmp_path / "full" / "summary.json").read_text())["success_rate"]


def test_resume_refuses_a_different_configuration(tmp_path, monkeypatch):
    from jaxmobman.eval import sweep

    cfg = sweep.SweepConfig(n=6, seed=1, chunk_size=3, generator=jm.GeneratorConfig(horizon=60))
    chunks = tmp_path / "chunks"
    chunks.mkdir()
    (chunks / "manifest.json").write_text(json.dumps({"run_id": "someone-else"}))
    with pytest.raises(ValueError, match="different configuration"):
        sweep.run_sweep(cfg, tmp_path, resume=True, progress=False)


def test_sweep_in_parts_equals_the_whole_sweep(tmp_path, capsys):
    args = ["sweep", "--n", "10", "--horizon", "120", "--chunk-size", "3", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    assert main([*args, "--part", "1/2", "--out", str(tmp_path / "parts")]) == 0
    assert not (tmp_path / "parts" / "summary.json").exists()  # part 0 has not run yet
    assert main([*args, "--part", "0/2", "--out", str(tmp_path / "parts")]) == 0
    whole, parts = np.load(tmp_path / "whole" / "metrics.npz"), np.load(tmp_path / "parts" / "metrics.npz")
    for name in whole.files:
        np.testing.assert_array_equal(whole[name], parts[name], err_msg=name)
    with pytest.raises(SystemExit):
        main([*args, "--part", "2/2", "--out", str(tmp_path / "bad")])
    assert "expected 0 <= I < P" in capsys.readouterr().err


def test_the_command_line_defaults_are_the_library_settings(capsys):
    from jaxmobman.apps.cli import build_parser
    from jaxmobman.eval.sweep import DEFAULT_N
    from jaxmobman.tune.config import N_TEST, TuneConfig
    from jaxmobman.tune.loss import LossConfig

    parser = build_parser()
    sweep, tune = parser.parse_args(["sweep", "--out", "x"]), parser.parse_args(["tune", "--out", "x"])
    gen, config = jm.GeneratorConfig(), TuneConfig()
    assert (sweep.horizon, sweep.obstacles, sweep.layout) == (gen.horizon, gen.n_obstacles, gen.layout)
    assert (sweep.aggressiveness, sweep.obstacle_fill, sweep.extent) == (
        gen.aggressiveness,
        gen.obstacle_fill,
        gen.extent,
    )
    assert sweep.n is None  # DEFAULT_N random scenarios, or every scenario of a file
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", "--help"])
    assert f"(default {DEFAULT_N}, or every scenario of --scenarios)" in " ".join(capsys.readouterr().out.split())
    for name in (
        "method",
        "iterations",
        "batch_size",
        "n_train",
        "n_val",
        "horizon",
        "seed",
        "learning_rate",
        "popsize",
        "sigma0",
        "validate_every",
        "patience",
        "clip_scenarios",
        "switch_correction",
    ):
        assert getattr(tune, name) == getattr(config, name), name
    assert tune.parameters == ",".join(config.parameters) and tune.n_test == N_TEST
    assert tune.w_saturation == LossConfig().w_saturation
