import jax
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.eval.metrics import BLOCK_STEPS, rollout_metrics, scenario_metrics, summarize, wilson_interval
from jaxmobman.sim.batching import map_chunks
from jaxmobman.sim.rollout import rollout_jit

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
    before = rollout_jit._cache_size()
    jm.rollout(PLANT, CTRL, robot, gains.replace(W=(3.0, 3.0)), b)
    assert rollout_jit._cache_size() == before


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
    m = jax.jit(jax.vmap(lambda t: scenario_metrics(robot, t, batch.dt)))(trajs)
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
    from jaxmobman.viz.plots import active_spans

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


def _random_rows(rng, steps, n_constraints=4):
    """A trajectory of random rows. The positions are multiples of 1/64 (their errors and norms
    are exact in any order of operations); alpha is random, so its sums depend on their order."""

    def dyadic(*shape):
        return (rng.integers(-64, 64, shape) / 64).astype(np.float32)

    return jm.Trajectory(
        q=dyadic(steps, 7) * 4,
        xi=dyadic(steps, 2),
        xi_ref=dyadic(steps, 2),
        xi_dot_raw=dyadic(steps, 2),
        xi_dot_f=dyadic(steps, 2),
        u_cmd=dyadic(steps, 4),
        u_applied=dyadic(steps, 4),
        u_ratio_raw=rng.uniform(0.5, 1.01, steps).astype(np.float32),
        accel_ratio_raw=rng.uniform(0.5, 1.01, steps).astype(np.float32),
        alpha=rng.uniform(0, 1, steps).astype(np.float32),
        active=rng.integers(0, n_constraints, steps).astype(np.int32),
        beta=np.ones(steps, np.float32),
        potential=np.zeros(steps, np.float32),
        potentials=np.zeros((steps, n_constraints), np.float32),
        indicators=np.zeros((steps, n_constraints), np.float32),
        clearance=rng.uniform(-0.01, 2, steps).astype(np.float32),
        k_f=np.ones(steps, np.float32),
        saturated=rng.uniform(size=steps) < 0.1,
        infeasible=rng.uniform(size=steps) < 0.1,
    )


@pytest.mark.parametrize("steps", [2000, 100, 64, 20])
def test_metrics_of_blocks_combine_into_the_metrics_of_the_whole_run_exactly(rng, steps):
    """The reductions rollout_metrics streams, block by block of BLOCK_STEPS rows (and a shorter
    last one), combine into scenario_metrics of the whole run bit for bit: extremes, counts,
    the commands' changes across block edges and the pairwise sums (alpha's, order-sensitive)."""
    from jaxmobman.eval.metrics import finish_metrics, partial_metrics

    robot = jm.Robot()
    traj = _random_rows(rng, steps)
    whole = jax.jit(scenario_metrics, static_argnums=2)(robot, traj, 0.01)  # both compiled, as in a sweep
    parts, prev = [], (np.zeros(4, np.float32), np.zeros(4, np.float32))
    for start in range(0, steps, BLOCK_STEPS):
        rows = jax.tree.map(lambda x, start=start: x[start : start + BLOCK_STEPS], traj)
        parts.append(partial_metrics(robot, rows, *prev, 0.01))
        prev = (rows.u_cmd[-1], rows.u_applied[-1])
    blocked = jax.jit(finish_metrics, static_argnums=1)(jax.tree.map(lambda *xs: np.stack(xs), *parts), steps)
    for name, a, b in zip(whole._fields, whole, blocked):
        np.testing.assert_array_equal(a, b, err_msg=name)
    # A wrong combination would show: the pairwise sum of alpha is not the running sum.
    running = np.float32(0)
    for a in traj.alpha:
        running = np.float32(running + a)
    if steps == 2000:
        assert float(whole.alpha_mean) != float(running / steps)


def test_streamed_metrics_are_those_of_the_rollout():
    """rollout_metrics (no trajectory kept) against scenario_metrics of the stored rollout, over
    three blocks and a shorter last one: the same flags; the float metrics the same up to the last
    bits XLA may round differently in two programs (a last-bit change of a command, ~6e-8, is
    ~6e-6 of an acceleration ratio once differenced over dt = 0.01 s). And every streamed metric
    against its definition on the raw trajectory, in float64 NumPy (from rest before the first step)."""
    robot, gains = jm.Robot(), jm.Gains()
    batch = jm.random_scenarios(jax.random.key(3), 8, jm.GeneratorConfig(horizon=100, aggressiveness=1.0))
    streamed = jax.jit(jax.vmap(lambda sc: rollout_metrics(PLANT, CTRL, robot, gains, sc)))(batch)
    trajectories = jm.batch_rollout(PLANT, CTRL, robot, gains, batch)
    stored = jax.jit(jax.vmap(lambda t: scenario_metrics(robot, t, batch.dt)))(trajectories)
    for name, a, b in zip(stored._fields, stored, streamed):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype == bool:
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=name)
    assert not np.all(np.asarray(stored.alpha_mean) == 1.0)  # a run that did not stand still
    # Every streamed metric against the raw trajectory, in float64 NumPy.
    t = {k: np.asarray(v, np.float64) for k, v in trajectories._asdict().items()}
    m = {k: np.asarray(v, np.float64) for k, v in streamed._asdict().items()}
    u_max, u_dot_max = np.asarray(robot.u_max, np.float64), np.asarray(robot.u_dot_max, np.float64)
    limits = np.asarray(robot.joint_limits, np.float64)
    from_rest = lambda u: np.diff(u, axis=1, prepend=0.0 * u[:, :1]) / batch.dt / u_dot_max  # noqa: E731
    accel, applied = np.abs(from_rest(t["u_cmd"])), np.abs(from_rest(t["u_applied"]))
    err = np.linalg.norm(t["xi_ref"] - t["xi"], axis=-1)
    excess = np.maximum(np.maximum(limits[:, 0] - t["q"][..., :2], t["q"][..., :2] - limits[:, 1]), 0.0)
    raw, filt = np.linalg.norm(t["xi_dot_raw"], axis=-1).sum(1), np.linalg.norm(t["xi_dot_f"], axis=-1).sum(1)
    expected = {
        "min_clearance": t["clearance"].min(1),
        "max_joint_excess": excess.max((1, 2)),
        "max_abs_u_ratio": (np.abs(t["u_cmd"]) / u_max).max((1, 2)),
        "max_u_ratio_raw": t["u_ratio_raw"].max(1),
        "guard_fraction": (t["u_ratio_raw"] > 1 + 1e-5).mean(1),
        "accel_guard_fraction": (t["accel_ratio_raw"] > 1 + 1e-5).mean(1),
        "max_accel_ratio": accel.max((1, 2)),
        "accel_violation_fraction": (accel.max(-1) > 1 + 1e-5).mean(1),
        "max_applied_accel_ratio": applied.max((1, 2)),
        "torque_saturation_fraction": t["saturated"].mean(1),
        "infeasible_fraction": t["infeasible"].mean(1),
        "tracking_rmse": np.sqrt((err**2).mean(1)),
        "tracking_max": err.max(1),
        "alpha_mean": t["alpha"].mean(1),
        "speed_ratio": np.where(raw > 0, filt / np.where(raw > 0, raw, 1.0), 1.0),
        "active_fraction": (t["active"][..., None] == np.arange(m["active_fraction"].shape[-1])).mean(1),
    }
    for name, value in expected.items():
        np.testing.assert_allclose(m[name], value, rtol=1e-5, atol=1e-6, err_msg=name)
    # The flags, from the raw trajectory too (success: no collision, no joint out of its limits, no
    # command above its rated speed, the tracking error below 5 cm at every step).
    flags = {
        "collision": t["clearance"].min(1) <= 0,
        "joint_limit_violation": excess.max((1, 2)) > 0,
        "actuator_limit_violation": (np.abs(t["u_cmd"]) / u_max).max((1, 2)) > 1 + 1e-5,
        "accel_violation": accel.max((1, 2)) > 1 + 1e-5,
        "tracking_failure": err.max(1) >= 0.05,
    }
    flags["success"] = ~(
        flags["collision"]
        | flags["joint_limit_violation"]
        | flags["actuator_limit_violation"]
        | flags["tracking_failure"]
    )
    for name, value in flags.items():
        np.testing.assert_array_equal(m[name].astype(bool), value, err_msg=name)
    assert np.any(expected["accel_violation_fraction"] > 0) or np.any(
        expected["max_accel_ratio"] > 0.5
    )  # not all at rest
