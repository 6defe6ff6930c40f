"""Tuning on the dynamics tiers: forward-mode gradients (MJX) and the gradient-free methods on C MuJoCo."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.plants import make_plant
from jaxmobman.sim.scenario import GeneratorConfig
from jaxmobman.tune import loss as tune_loss
from jaxmobman.tune import params as tune_params
from jaxmobman.tune import problem as tune_problem
from jaxmobman.tune import runner as tune_runner


def test_forward_mode_gradient_equals_reverse_mode(x64):
    base = jm.Gains()
    names = ("W", "K", "alpha_max", "obstacle_on", "obstacle_stop")  # positive, vector and chained thresholds
    theta = tune_params.gains_to_theta(base, names)

    def fn(th):  # a nonlinear scalar of the gains the parameters give
        g = tune_params.theta_to_gains(base, th)
        smooth = jnp.sum(jnp.sin(g.W)) * jnp.sum(g.K**1.5)
        return smooth + g.alpha_max * jnp.exp(g.obstacle_on) / (1 + g.obstacle_stop**2)

    value, grad = jax.jit(lambda th: tune_problem.forward_value_and_grad(fn, th))(theta)
    value_rev, grad_rev = jax.value_and_grad(fn)(theta)
    assert float(value) == pytest.approx(float(value_rev), rel=1e-12)
    assert set(grad) == set(names)
    for name in names:
        assert grad[name].shape == theta[name].shape
        np.testing.assert_allclose(grad[name], grad_rev[name], rtol=1e-10, atol=1e-14, err_msg=name)
        assert np.all(np.abs(grad[name]) > 0), name  # every parameter moves the value


@pytest.mark.slow  # about a minute and a half: MJX's forward-mode program compiles slowly
def test_mjx_gradient_matches_finite_differences(key):
    robot, base = jm.Robot(), jm.Gains()
    problem = tune_problem.Problem(plant=make_plant("mjx", robot))
    batch = jm.random_scenarios(key, 2, GeneratorConfig(horizon=40, aggressiveness=0.9), robot)
    theta = tune_params.gains_to_theta(base, ("alpha_max",))
    loss, grad = tune_problem.loss_and_grad(problem, robot, base, theta, batch)
    f = jax.jit(lambda th: tune_problem.batch_loss(problem, robot, base, th, batch))
    eps = 1e-2
    up = float(f({"alpha_max": theta["alpha_max"] + eps}))
    down = float(f({"alpha_max": theta["alpha_max"] - eps}))
    assert float(loss) == pytest.approx(float(f(theta)), rel=1e-5)
    fd = (up - down) / (2 * eps)
    assert abs(fd) > 1e-4  # the parameter matters on these scenarios
    assert float(grad["alpha_max"]) == pytest.approx(fd, rel=0.05)


def test_problem_knows_how_each_tier_is_differentiated():
    robot = jm.Robot()
    assert tune_problem.Problem().gradient_mode == "reverse"
    assert tune_problem.Problem(plant=make_plant("mjx", robot)).gradient_mode == "forward"
    mujoco = tune_problem.Problem(plant=make_plant("mujoco", robot))
    assert mujoco.gradient_mode is None and mujoco.tier == "mujoco"
    assert len(mujoco.chunking()[1]) == 1  # C MuJoCo's callbacks from one JAX device
    with pytest.raises(ValueError, match="mujoco tier is not differentiable"):
        tune_runner.tune(
            tune_runner.TuneConfig(method="grad", n_train=4, n_val=4, batch_size=4), "unused", problem=mujoco
        )


def test_mjx_gradients_refuse_a_batch_mjx_stalls_on(tmp_path):
    mjx = tune_problem.Problem(plant=make_plant("mjx", jm.Robot()))
    config = tune_runner.TuneConfig(method="grad", n_train=32, n_val=4, batch_size=32, horizon=10)
    # One call of 32 scenarios x 7 tuned numbers = 224 pairs; 18 x 7 = 126 fit.
    with pytest.raises(ValueError, match=r"--batch-size 32 with 7 tuned numbers on the mjx tier.*224.*--batch-size 18"):
        tune_runner.tune(dataclasses.replace(config, splits=1), tmp_path, problem=mjx)


@pytest.mark.slow  # CMA-ES generations on C MuJoCo
def test_cmaes_tunes_on_the_c_mujoco_tier_and_evaluates_there(tmp_path, capsys):
    out = tmp_path / "mujoco"
    sizes = ["--n-train", "8", "--n-val", "4", "--n-test", "4", "--batch-size", "4", "--horizon", "60"]
    args = ["tune", "--tier", "mujoco", "--method", "cmaes", "--popsize", "3", "--iterations", "1"]
    args += ["--sigma0", "0.1", "--w-saturation", "20", "--validate-every", "1", "--no-progress", "--out", str(out)]
    args += sizes
    assert main(args) == 0
    assert "tier mujoco" in capsys.readouterr().out
    history = json.loads((out / "history.json").read_text())
    assert history["tier"] == "mujoco" and history["rollouts"] == 12  # 3 candidates x 4 scenarios
    assert history["config"]["sigma0"] == 0.1 and history["loss_config"]["w_saturation"] == 20.0
    summary = json.loads((out / "summary_defaults.json").read_text())
    assert summary["tier"] == "mujoco"
    # The held-out figures are C MuJoCo's: evaluating the defaults on its scenarios (after the 8
    # training and 4 validation ones) on that tier gives them, and the kinematic tier does not.
    robot = jm.Robot()
    test = jm.random_scenarios(jax.random.key(0), 4, GeneratorConfig(horizon=60), robot, start=12)
    loss = tune_loss.LossConfig(w_saturation=20.0)
    physical = tune_problem.evaluate(
        tune_problem.Problem(plant=make_plant("mujoco", robot), loss=loss), robot, jm.Gains(), test
    )
    kinematic = tune_problem.evaluate(tune_problem.Problem(loss=loss), robot, jm.Gains(), test)
    assert summary["loss"] == pytest.approx(physical["loss"], rel=1e-6)
    assert summary["loss"] != pytest.approx(kinematic["loss"], rel=1e-3)
    # A checkpoint of one tier does not resume on another.
    with pytest.raises(SystemExit):
        main([*args[:2], "kinematic", *args[3:], "--resume"])
    assert "another configuration" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["tune", "--tier", "mujoco", "--out", str(tmp_path / "grad")])
    assert "--method grad with --tier mujoco" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["tune", "--w-saturation", "-1", "--out", str(tmp_path / "bad")])
    assert "--w-saturation = -1.0" in capsys.readouterr().err
