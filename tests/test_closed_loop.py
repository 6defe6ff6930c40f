import jax
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.closed_loop import _rollout_jit, map_chunks
from jaxmobman.metrics import scenario_metrics, summarize, wilson_interval

PLANT, CTRL = jm.KinematicPlant(), jm.PaperController()


def small_batch(n=8, horizon=300, seed=0):
    return jm.random_scenarios(jax.random.key(seed), n, jm.GeneratorConfig(horizon=horizon, n_obstacles=6))


def test_rollout_returns_trajectory_with_every_field():
    sc = small_batch(1)[0]
    traj = jm.rollout(PLANT, CTRL, jm.Robot(), jm.Gains(), sc)
    t = sc.horizon
    assert traj.q.shape == (t, 7) and traj.xi.shape == (t, 2) and traj.u_cmd.shape == (t, 4)
    assert traj.xi_dot_f.shape == (t, 2) and traj.xi_dot_raw.shape == (t, 2) and traj.u_applied.shape == (t, 4)
    assert traj.alpha.shape == (t,) and traj.active.shape == (t,) and traj.beta.shape == (t,)
    assert traj.potential.shape == (t,)
    assert all(np.all(np.isfinite(x)) for x in traj if x.dtype != bool)


def test_rollout_does_not_recompile_for_new_values():
    robot, gains = jm.Robot(), jm.Gains()
    a, b = small_batch(2)[0], small_batch(2, seed=5)[1]
    jm.rollout(PLANT, CTRL, robot, gains, a)
    before = _rollout_jit._cache_size()
    jm.rollout(PLANT, CTRL, robot, gains.replace(W=(3.0, 3.0)), b)
    assert _rollout_jit._cache_size() == before


def test_batch_rollout_equals_single_rollouts():
    robot, gains = jm.Robot(), jm.Gains()
    batch = small_batch(3)
    trajs = jm.batch_rollout(PLANT, CTRL, robot, gains, batch)
    for i in range(3):
        single = jm.rollout(PLANT, CTRL, robot, gains, batch[i])
        np.testing.assert_allclose(trajs.q[i], single.q, atol=1e-5)


def test_map_chunks_is_independent_of_chunk_size():
    robot, gains = jm.Robot(), jm.Gains()
    batch = small_batch(7, horizon=200)

    def fn(sc):
        return scenario_metrics(robot, jm.rollout(PLANT, CTRL, robot, gains, sc), sc.dt)

    a = map_chunks(fn, batch, chunk_size=7)
    b = map_chunks(fn, batch, chunk_size=3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_summary_rates_agree_with_per_scenario_metrics():
    robot, gains = jm.Robot(), jm.Gains()
    batch = small_batch(6, horizon=300)
    trajs = jm.batch_rollout(PLANT, CTRL, robot, gains, batch)
    m = jax.vmap(lambda t: scenario_metrics(robot, t, batch.dt))(trajs)
    s = summarize(jax.tree_util.tree_map(np.asarray, m))
    assert s["n"] == 6
    assert s["success_rate"] == pytest.approx(float(np.mean(m.success)))
    assert s["collision_rate"] == pytest.approx(float(np.mean(m.collision)))
    assert s["success_ci95"] == list(wilson_interval(int(np.sum(m.success)), 6))
    assert s["max_abs_u_ratio"] <= 1.0 + 1e-5


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)


def test_metrics_detect_collision_and_joint_limit_violation():
    robot = jm.Robot()
    sc = small_batch(1)[0]
    traj = jm.rollout(PLANT, CTRL, robot, jm.Gains(), sc)
    bad = traj._replace(
        clearance=traj.clearance.at[10].set(-0.01),
        q=traj.q.at[20, 1].set(2.6),
    )
    m = scenario_metrics(robot, bad, sc.dt)
    assert bool(m.collision) and bool(m.joint_limit_violation) and not bool(m.success)
    assert float(m.max_joint_excess) == pytest.approx(0.1, abs=1e-5)


@pytest.mark.parametrize("form", ["default", "2006"])
def test_paper_mission_avoids_obstacles_with_commands_within_limits(form):
    robot, gains = jm.Robot(), jm.Gains()
    sc = jm.paper_scenario()
    controller = CTRL if form == "default" else jm.PaperController.original()
    traj = jm.rollout(PLANT, controller, robot, gains, sc)
    m = scenario_metrics(robot, traj, sc.dt)
    assert float(m.min_clearance) > 0.0
    assert float(m.max_abs_u_ratio) <= 1.0 + 1e-5
    from jaxmobman.plots import active_spans

    spans = active_spans(np.asarray(traj.active), 0)
    assert len(spans) >= 3
    raw = np.linalg.norm(np.asarray(traj.xi_dot_raw), axis=1)
    filt = np.linalg.norm(np.asarray(traj.xi_dot_f), axis=1)
    slowed = [np.mean(raw[a:b] - filt[a:b]) > 0.01 for a, b in spans]
    if form == "2006":
        assert all(slowed)  # K_f falls with the potential: the operator is slowed in every span
    else:
        # Only the motion towards an obstacle is slowed: where the operator drives past one, not.
        assert sum(slowed) >= 3
        assert float(m.min_clearance) >= float(gains.obstacle_stop) - 0.01
        assert float(m.max_accel_ratio) <= 1.0 + 1e-5
