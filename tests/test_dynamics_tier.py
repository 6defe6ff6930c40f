"""The dynamics tier: MJX and C MuJoCo plants under the controller, side by side with the kinematic tier."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.apps.cli import main as cli_main
from jaxmobman.eval.sim_to_sim import compare_tiers, platform_slip
from jaxmobman.eval.sweep import sweep_function
from jaxmobman.plants import MJXPlant, MujocoPlant
from jaxmobman.sim.rollout import batch_rollout, traced_rollout
from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

ROBOT = jm.Robot()
# One batch shape for every closed-loop MJX test, so they share one compiled program.
N, T = 8, 300


def _open_loop(plant, u, steps, dt=0.01):
    """Hold ``u`` for ``steps`` control periods from rest at the origin; the final q."""
    q0 = jnp.zeros(7)

    def run(q0):
        state = plant.init(ROBOT, q0)

        def body(state, _):
            state, out = plant.step(ROBOT, state, jnp.asarray(u, jnp.float32), dt)
            return state, out.saturated

        return jax.lax.scan(body, state, None, length=steps)

    state, saturated = jax.jit(run)(q0)
    return np.asarray(state.q), np.asarray(saturated)


@pytest.fixture(scope="module")
def slow_scenarios():
    """Slow, smooth operators (0 to 0.15 m/s and back, eight headings), no obstacles, from a
    settled arm: the kinematic tier first runs 3 s with the joystick at rest, so the null-space
    motion towards the manipulability optimum is over before the operator starts (from an
    unsettled arm it starts at full alpha from rest, and saturates the servos, see the README)."""
    sc = random_scenarios(jax.random.key(7), N, GeneratorConfig(horizon=T), ROBOT)
    t = (np.arange(T) + 0.5) / T
    heading = np.linspace(0, 2 * np.pi, N, endpoint=False)
    speed = 0.15 * np.sin(np.pi * t) ** 2
    joystick = speed[None, :, None] * np.stack([np.cos(heading), np.sin(heading)], -1)[:, None, :]
    sc = dataclasses.replace(
        sc, joystick=jnp.asarray(joystick, sc.joystick.dtype), obstacle_mask=jnp.zeros_like(sc.obstacle_mask)
    )
    still = dataclasses.replace(sc, joystick=jnp.zeros_like(sc.joystick))
    # Under the rank promotion the tiers run with (below), a setting JAX traces with: the kinematic
    # tier's program of this shape is then compiled once, here, for both.
    with jax.numpy_rank_promotion("allow"):
        settled = batch_rollout(jm.KinematicPlant(), jm.PaperController(), ROBOT, jm.Gains(), still)
    return dataclasses.replace(sc, q0=settled.q[:, -1])


@pytest.fixture(scope="module")
def trajectories(slow_scenarios):
    """The same slow scenarios on all three tiers (default gains)."""
    out = {}
    for plant in (jm.KinematicPlant(), MJXPlant(), MujocoPlant()):
        with jax.numpy_rank_promotion("allow"):
            traj = batch_rollout(plant, jm.PaperController(), ROBOT, jm.Gains(), slow_scenarios)
        out[plant.name] = jax.tree_util.tree_map(np.asarray, traj)
    return out


# The MJX case is slow (its compile); the MJCF is one model for both, and MJX runs in this file's
# sweep and tier-agreement tests.
@pytest.mark.parametrize(
    "plant", [pytest.param(MJXPlant(), marks=pytest.mark.slow), MujocoPlant()], ids=["mjx", "mujoco"]
)
def test_equal_wheel_speeds_drive_straight_and_opposite_ones_turn_at_the_kinematic_rate(plant):
    kinematic = jm.KinematicPlant()
    with jax.numpy_rank_promotion("allow"):
        q, _ = _open_loop(plant, [0.0, 0.0, 0.3, 0.0], 200)  # v = 0.3 m/s for 2 s
        q_kin, _ = _open_loop(kinematic, [0.0, 0.0, 0.3, 0.0], 200)
        assert q[2] == pytest.approx(q_kin[2], rel=0.05)  # within 5 % of the kinematic distance
        assert abs(q[3]) < 0.01 and abs(q[4]) < 0.01  # straight
        q, _ = _open_loop(plant, [0.0, 0.0, 0.0, 0.8], 200)  # omega = 0.8 rad/s for 2 s
        q_kin, _ = _open_loop(kinematic, [0.0, 0.0, 0.0, 0.8], 200)
    # Cylinder wheels scrub when turning in place: within 15 % of the kinematic heading change.
    assert q[4] == pytest.approx(q_kin[4], rel=0.15)
    assert np.hypot(q[2], q[3]) < 0.03  # in place


@pytest.mark.mjx
def test_on_slow_scenarios_the_end_effector_paths_of_all_tiers_agree(trajectories):
    kin = trajectories["kinematic"]
    for tier in ("mjx", "mujoco"):
        traj = trajectories[tier]
        assert np.all(np.isfinite(traj.q)) and np.all(np.isfinite(traj.u_cmd))
        dev = np.linalg.norm(traj.xi - kin.xi, axis=-1)
        # 3 s of slow operator motion: the dynamic tier's end-effector stays within 1.5 cm of the
        # kinematic tier's path, and within 3 mm on average (measured: 1.0 cm and 1.8 mm).
        assert dev.max() < 0.015, (tier, dev.max())
        assert dev.mean() < 0.003, (tier, dev.mean())


@pytest.mark.mjx
def test_the_c_mujoco_and_mjx_tiers_give_the_same_trajectories(trajectories):
    mjx_traj, c_traj = trajectories["mjx"], trajectories["mujoco"]
    dev = np.linalg.norm(mjx_traj.xi - c_traj.xi, axis=-1)
    # float32 MJX against float64 C MuJoCo, each closing its own loop for 300 steps.
    assert dev.max() < 5e-3, dev.max()
    assert np.median(dev) < 1e-4, np.median(dev)
    np.testing.assert_allclose(mjx_traj.q[:, :, 4], c_traj.q[:, :, 4], atol=0.02)


def test_the_dynamics_tier_reads_its_pose_back_continuously():
    # A full turn and more: the heading is unwrapped like the kinematic tier's.
    with jax.numpy_rank_promotion("allow"):
        q, _ = _open_loop(MujocoPlant(), [0.0, 0.0, 0.0, 1.0], 800)  # 8 s at 1 rad/s
    assert q[4] > 2 * np.pi


@pytest.mark.slow  # two C MuJoCo sweeps
def test_exceeding_the_wheel_torque_limit_is_reported_in_the_metrics(slow_scenarios):
    weak = MujocoPlant(torque_headroom=0.3)  # the wheels cannot give 30 % of the rated acceleration
    with jax.numpy_rank_promotion("allow"):
        q, saturated = _open_loop(weak, [0.0, 0.0, 0.5, 0.0], 100)
    assert saturated[:20].all()  # accelerating from rest to full speed: saturated
    assert np.isfinite(q).all()
    fn = sweep_function(weak, jm.PaperController(), slow_scenarios.dt)
    metrics = jax.jit(jax.vmap(fn, in_axes=(0, None, None)))(slow_scenarios, ROBOT, jm.Gains())
    strong = sweep_function(MujocoPlant(), jm.PaperController(), slow_scenarios.dt)
    reference = jax.jit(jax.vmap(strong, in_axes=(0, None, None)))(slow_scenarios, ROBOT, jm.Gains())
    assert float(jnp.mean(metrics.torque_saturation_fraction)) > 2 * float(
        jnp.mean(reference.torque_saturation_fraction)
    )
    assert float(jnp.mean(metrics.torque_saturation_fraction)) > 0.01


def test_the_plant_never_hands_the_controller_nan_from_degenerate_starts():
    # Arm stretched (singular), folded, and at its joint limits; an aggressive operator.
    config = GeneratorConfig(horizon=100, aggressiveness=1.0)
    sc = random_scenarios(jax.random.key(3), 4, config, ROBOT)
    q0 = np.asarray(sc.q0).copy()
    q0[0, :2] = (0.0, 0.0)
    q0[1, :2] = (0.0, 2.5)
    q0[2, :2] = (2.5, -2.5)
    q0[3, :2] = (-2.5, 2.5)
    sc = dataclasses.replace(sc, q0=jnp.asarray(q0, sc.q0.dtype))
    traj = batch_rollout(MujocoPlant(), jm.PaperController(), ROBOT, jm.Gains(), sc)
    for field in ("q", "xi", "u_cmd", "u_applied", "alpha"):
        assert np.all(np.isfinite(np.asarray(getattr(traj, field)))), field


def test_bad_settings_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="timestep"):
        MJXPlant(timestep=0.0)
    with pytest.raises(ValueError, match="wheel"):
        MujocoPlant(wheel="square")
    with pytest.raises(ValueError, match="iterations"):
        MJXPlant(iterations=0)
    with pytest.raises(ValueError, match="whole number of physics steps"):
        MujocoPlant(timestep=0.003).substeps(0.01)


@pytest.mark.slow  # two tiers' rollouts; the record of docs/benchmarks/sim-to-sim runs it at size
def test_sim_to_sim_report_on_shared_scenarios(slow_scenarios):
    sc = slow_scenarios[:4]
    report, arrays = compare_tiers(sc, ("kinematic", "mujoco"), log=lambda s: None)
    entry = report["tiers"]["mujoco"]
    assert entry["deviation"]["max_m"] == pytest.approx(float(arrays["mujoco"]["deviation"].max()))
    ok = np.asarray(arrays["mujoco"]["metrics"]["success"], bool)
    ref_ok = np.asarray(arrays["kinematic"]["metrics"]["success"], bool)
    assert entry["outcome_vs_reference"]["both_succeed"] == int(np.sum(ok & ref_ok))
    assert entry["outcome_vs_reference"]["only_this_succeeds"] == int(np.sum(ok & ~ref_ok))
    # Exact rolling in the kinematic tier: its odometry never slips.
    slip_v, slip_w = platform_slip(arrays["kinematic"]["record"], ROBOT, sc.dt)
    assert np.abs(slip_v).max() < 1e-3 and np.abs(slip_w).max() < 1e-2
    # The dynamic tier's commanded speed shows up in the realised one after a lag of a few steps.
    assert 0 <= entry["lag_steps"]["v"] <= 10


# MJX's case is slow (a compile of its own); MJX runs in this file's tier-agreement tests, and the
# command line builds either tier's plant by name (cli.make_plant).
@pytest.mark.parametrize("tier", ["mujoco", pytest.param("mjx", marks=pytest.mark.slow)])
def test_sweep_cli_runs_the_dynamics_tiers(tmp_path, tier):
    out = tmp_path / tier
    rc = cli_main(["sweep", "--tier", tier, "--n", "4", "--horizon", "50", "--chunk-size", "4", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tier"] == tier and summary["n"] == 4
    with np.load(out / "metrics.npz") as data:
        assert data["success"].shape == (4,)
        assert np.all(np.isfinite(data["tracking_rmse"]))


def _tracking_loss_fn(plant, scenario):
    def loss(W):
        gains = dataclasses.replace(jm.Gains(), W=W)
        traj = traced_rollout(plant, jm.PaperController(), ROBOT, gains, scenario)
        return jnp.mean(jnp.sum((traj.xi_ref - traj.xi) ** 2, axis=-1))

    return loss


@pytest.mark.slow
def test_forward_mode_gradients_through_the_mjx_tier_match_finite_differences(x64):
    # Reverse mode cannot go through MJX's constraint solver (a while_loop with a tolerance);
    # forward mode can, with the default solver.
    scenario = random_scenarios(jax.random.key(7), 1, GeneratorConfig(horizon=100), ROBOT)[0]
    loss = _tracking_loss_fn(MJXPlant(), scenario)
    W0 = jnp.asarray(jm.Gains().W, jnp.float64)
    with jax.numpy_rank_promotion("allow"):
        grad = jax.jit(jax.jacfwd(loss))(W0)
        value = jax.jit(loss)
        for i in range(2):
            eps = 1e-4 * W0[i]
            fd = (value(W0.at[i].add(eps)) - value(W0.at[i].add(-eps))) / (2 * eps)
            assert np.isfinite(float(grad[i]))
            assert float(grad[i]) == pytest.approx(float(fd), rel=1e-3)
        with pytest.raises(ValueError, match="Reverse-mode differentiation does not work"):
            jax.grad(loss)(W0)


def test_a_diverged_physics_step_keeps_the_last_finite_state():
    # MJX with a one-iteration solver diverges on this model (benchmarks/dynamics.py); whatever the
    # cause, the plant hands the controller its last finite state and reports the step saturated.
    plant = MujocoPlant()
    state = plant.init(ROBOT, jnp.asarray([0.3, -0.4, 1.0, 2.0, 0.5, 0.0, 0.0]))
    bad = state.qpos.at[0].set(jnp.nan)
    new, out = plant._finish(state, bad, state.qvel + jnp.inf, state.warmstart, jnp.zeros(()))
    assert np.all(np.isfinite(np.asarray(new.q))) and np.all(np.isfinite(np.asarray(out.u_applied)))
    np.testing.assert_allclose(np.asarray(new.q), np.asarray(state.q), atol=1e-6)
    assert bool(out.saturated)
