"""The testbed's controllers on the same robot and scenarios: limits checked on raw trajectories."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from user import wall  # a user's constraint and controller, defined outside the package (tests/user/)

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.eval.metrics import LIMIT_SLACK, scenario_metrics

QP_CONTROLLERS = ("qp", "paper-qp")


@pytest.fixture(scope="module")
def scenarios():
    cfg = jm.GeneratorConfig(horizon=500, aggressiveness=0.9, obstacle_fill=1.0, extent=3.0)
    return jm.random_scenarios(jax.random.key(5), 32, cfg)


@pytest.fixture(scope="module")
def trajectories(scenarios):
    robot, gains = jm.Robot(), jm.Gains()
    return {
        name: jm.batch_rollout(jm.KinematicPlant(), jm.make_controller(name), robot, gains, scenarios)
        for name in QP_CONTROLLERS
    }


@pytest.mark.parametrize("name", QP_CONTROLLERS)
def test_qp_controllers_keep_every_limit_on_the_raw_trajectory(trajectories, scenarios, name):
    robot = jm.Robot()
    traj = trajectories[name]
    u = np.asarray(traj.u_cmd, np.float64)
    assert np.all(np.isfinite(u))
    u_max, du_max = np.asarray(robot.u_max), np.asarray(robot.u_dot_max) * scenarios.dt
    assert np.max(np.abs(u) / u_max) <= 1.0 + 1e-6
    change = np.abs(np.diff(u, axis=1, prepend=0.0 * u[:, :1]))  # from rest: the first command counts
    assert np.max(change / du_max) <= 1.0 + LIMIT_SLACK
    assert float(jnp.min(traj.clearance)) > 0.0
    qb, limits = np.asarray(traj.q[..., :2]), np.asarray(robot.joint_limits)
    assert np.all((qb >= limits[:, 0]) & (qb <= limits[:, 1]))
    # The metrics say the same as the raw trajectory.
    m = jax.jit(jax.vmap(lambda t: scenario_metrics(robot, t, scenarios.dt)))(traj)
    assert not np.any(np.asarray(m.accel_violation)) and not np.any(np.asarray(m.collision))
    np.testing.assert_allclose(np.asarray(m.max_abs_u_ratio), np.max(np.abs(u) / u_max, axis=(1, 2)), rtol=1e-6)


def _push_into_obstacle(horizon=500):
    """The operator drives the end-effector east at full stick; an obstacle stands in the
    platform's way 0.9 m ahead."""
    q0 = jnp.asarray([0.3, -0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    joystick = jnp.tile(jnp.asarray([0.5, 0.0]), (horizon, 1))
    obstacles = jnp.asarray([[0.9, 0.0]])
    return jm.Scenario(joystick, obstacles, jnp.ones((1,), bool), q0, 0.01)


@pytest.mark.parametrize("name", QP_CONTROLLERS)
def test_a_damper_stops_the_platform_short_of_the_obstacle(name):
    robot, gains = jm.Robot(), jm.Gains()
    traj = jm.rollout(jm.KinematicPlant(), jm.make_controller(name), robot, gains, _push_into_obstacle())
    assert float(jnp.min(traj.clearance)) > 0.5 * float(gains.obstacle_stop)


def test_paper_qp_is_the_paper_command_where_nothing_binds():
    """In free space, with a gentle operator, no bound is active: the certified command is the
    paper's (the QP's minimiser is the paper's eq. 3 with the same pseudo-inverse weight)."""
    robot, gains = jm.Robot(), jm.Gains()
    t = jnp.arange(400) * 0.01
    joystick = 0.08 * jnp.stack([jnp.cos(0.5 * t), jnp.sin(0.7 * t)], axis=-1)
    sc = jm.Scenario(joystick, jnp.full((1, 2), 50.0), jnp.zeros((1,), bool), jnp.asarray([0.5, -1.0, 0, 0, 0, 0, 0.0]))
    paper = jm.rollout(jm.KinematicPlant(), jm.PaperController(), robot, gains, sc)
    certified = jm.rollout(jm.KinematicPlant(), jm.PaperQP(), robot, gains, sc)
    assert float(jnp.max(jnp.abs(paper.u_cmd - certified.u_cmd))) < 2e-3
    assert not bool(jnp.any(certified.infeasible))


def test_a_user_constraint_is_kept_and_named():
    """A constraint defined outside the package (tests/user/wall.py) bounds the QP's inputs, and
    the trajectory records it under its name."""
    robot, gains = jm.Robot(), jm.Gains()
    sc = _push_into_obstacle(400)
    sc = jm.Scenario(sc.joystick, jnp.full((1, 2), 50.0), jnp.zeros((1,), bool), sc.q0, sc.dt)
    free = jm.rollout(jm.KinematicPlant(), jm.WholeBodyQP(), robot, gains, sc)
    walled = jm.rollout(jm.KinematicPlant(), wall.controller, robot, gains, sc)
    edge = wall.WallConstraint().wall_x - float(robot.platform_radius)
    assert float(jnp.max(free.q[:, 2])) > edge  # without it the platform crosses the wall
    assert float(jnp.max(walled.q[:, 2])) < edge
    assert walled.indicators.shape[-1] == 5
    assert jm.controllers.constraint_names(wall.controller)[3] == "wall"


@pytest.mark.parametrize("attribute", ["controller", "paper"])  # the QP, and the paper's arbitration with the wall
def test_a_user_controller_runs_through_jaxmobman_sweep(tmp_path, attribute):
    out = tmp_path / "sweep"
    spec = f"{Path(wall.__file__)}:{attribute}"
    assert main(["sweep", "--n", "4", "--horizon", "80", "--controller", spec, "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"]["constraints"][3] == "wall"
    assert "wall" in summary["active_fraction"] and summary["n"] == 4


@pytest.mark.parametrize(
    "spec, message",
    [
        ("nope", "expected a name of"),
        ("json:nothing_here", "has no attribute"),
        ("no_such_module_xyz:thing", "cannot import"),
        ("json:dumps", "calling it failed"),
        ("math:pi", "missing method"),
    ],
)
def test_bad_controller_flags_are_refused_by_name(tmp_path, capsys, spec, message):
    with pytest.raises(SystemExit):
        main(["sweep", "--n", "2", "--controller", spec, "--out", str(tmp_path / "o")])
    assert message in capsys.readouterr().err


def test_fix_flags_belong_to_the_paper_controller(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--n", "2", "--controller", "qp", "--disable", "soft_start", "--out", str(tmp_path / "o")])
    assert "belong to the paper's controller" in capsys.readouterr().err
    assert jm.make_controller("paper-qp", paper=jm.PaperController(soft_start=False)).paper.soft_start is False


def test_every_plant_follows_the_protocol_and_models_the_robot_it_is_given():
    robot = jm.Robot()
    for tier in jm.plants.TIERS:
        assert isinstance(jm.plants.make_plant(tier, robot), jm.Plant), tier
    other = jm.Robot(link_lengths=(0.6, 0.4))
    physical = jm.plants.make_plant("mujoco", robot)
    with pytest.raises(ValueError, match="models another robot"):
        jm.rollout(physical, jm.PaperController(), other, jm.Gains(), jm.paper_scenario())
    for controller in (jm.make_controller(name) for name in jm.CONTROLLERS):
        assert isinstance(controller, jm.Controller)


def test_the_comparison_table_has_a_cell_per_column_and_each_rate_with_its_interval():
    from jaxmobman.studies.compare import TABLE_RATES, comparison_table

    def summary(k):
        s = {"speed_ratio_mean": 0.8, "tracking_rmse_mean": 1e-3 * k, "tracking_rmse_p95": 2e-3 * k}
        s.update(max_accel_ratio_p95=0.9, min_clearance_min=0.05, infeasible_fraction_mean=0.0, env_steps_per_s=5e6)
        for rate in TABLE_RATES:
            s[f"{rate}_rate"], s[f"{rate}_ci95"] = 0.01 * k, [0.005 * k, 0.02 * k]
        return s

    rows = [{"label": name, "summary": summary(k)} for k, name in enumerate(("paper", "qp"), start=1)]
    paired = {"paper": 1e-3, "qp": 7e-3}
    lines = comparison_table(rows, paired=paired).splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    assert len(lines) == 2 + len(rows) and lines[1] == "|" + "---|" * len(head)
    for line, row in zip(lines[2:], rows, strict=True):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == len(head) and cells[0] == row["label"]
        s = row["summary"]
        for i, rate in enumerate(TABLE_RATES, start=1):
            assert cells[i] == f"{s[f'{rate}_rate']:.4f} [{s[f'{rate}_ci95'][0]:.4f}, {s[f'{rate}_ci95'][1]:.4f}]"
        assert cells[head.index("tracking RMSE, all succeed [mm]")] == f"{1000 * paired[row['label']]:.3f}"
