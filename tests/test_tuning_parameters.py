"""The tuned parameters: every field of Gains through an unconstrained variable that keeps it valid."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.controllers import make_controller
from jaxmobman.tune import loss as tune_loss
from jaxmobman.tune import params as tune_params
from jaxmobman.tune import problem as tune_problem
from jaxmobman.tune import runner as tune_runner


def _concrete(gains: jm.Gains) -> jm.Gains:
    """The gains as a user would load them: every check of Gains runs on concrete values."""
    return jm.Gains.from_dict(gains.to_dict())


def test_theta_round_trips_every_gain():
    base = jm.Gains()
    theta = tune_params.gains_to_theta(base, tune_params.GAIN_FIELDS)
    back = tune_params.theta_to_gains(base, theta)
    for name in tune_params.GAIN_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(back, name)), np.asarray(getattr(base, name)), rtol=1e-5)


@pytest.mark.parametrize("seed", range(5))
def test_every_theta_gives_valid_gains(seed):
    # Far from the defaults in every direction (thresholds' and fractions' logits moved by up to
    # ~15, positive gains by factors up to ~e^6): the orderings stop < on < off <= influence and
    # the fractions in (0, 1] hold, so Gains accepts the values.
    base = jm.Gains()
    theta = tune_params.gains_to_theta(base, tune_params.GAIN_FIELDS)
    rng = np.random.default_rng(seed)

    def spread(name):
        return 5.0 if name in tune_params.BELOW or name in tune_params.FRACTIONS else 2.0

    wild = {k: v + jnp.asarray(rng.normal(0.0, spread(k), np.shape(v)), v.dtype) for k, v in theta.items()}
    gains = _concrete(tune_params.theta_to_gains(base, wild))
    assert float(gains.obstacle_stop) < float(gains.obstacle_on) < float(gains.obstacle_off)
    assert float(gains.obstacle_off) <= float(gains.obstacle_influence)
    assert float(gains.joint_stop) < float(gains.joint_margin_on) < float(gains.joint_margin_off)
    assert float(gains.joint_margin_off) <= float(gains.joint_influence)
    for name in tune_params.FRACTIONS:
        assert 0.0 < float(getattr(gains, name)) <= 1.0


def test_an_untuned_threshold_keeps_its_ratio_to_a_tuned_parent():
    base = jm.Gains()
    theta = tune_params.gains_to_theta(base, ("obstacle_influence",))
    theta["obstacle_influence"] = theta["obstacle_influence"] + jnp.log(0.5)  # halve the influence
    gains = _concrete(tune_params.theta_to_gains(base, theta))
    assert float(gains.obstacle_influence) == pytest.approx(0.5 * float(base.obstacle_influence), rel=1e-5)
    for name in ("obstacle_off", "obstacle_on", "obstacle_stop"):
        assert float(getattr(gains, name)) == pytest.approx(0.5 * float(getattr(base, name)), rel=1e-5)
    assert float(gains.joint_margin_on) == float(base.joint_margin_on)  # another chain: untouched


def test_all_parameters_are_the_gains_each_controller_reads():
    paper = tune_problem.all_parameters(tune_problem.Problem())
    assert "qp_task_weight" not in paper  # the paper's law does not read it
    assert {"W", "K", "alpha_max", "Mx", "obstacle_on", "joint_stop", "tangent_eps"} <= set(paper)
    original = tune_problem.all_parameters(tune_problem.Problem(exact=jm.PaperController.original()))
    assert "obstacle_stop" not in original and "tangent_eps" not in original  # fixes beyond the paper
    qp = tune_problem.all_parameters(tune_problem.Problem(exact=make_controller("qp")))
    assert "qp_task_weight" in qp and "tangential_gain" not in qp
    assert set(tune_problem.all_parameters(tune_problem.Problem(exact=make_controller("paper-qp")))) == set(
        tune_params.GAIN_FIELDS
    )


def test_unknown_parameters_are_refused_with_the_allowed_names():
    with pytest.raises(ValueError, match="fields of Gains"):
        tune_runner.TuneConfig(parameters=("W", "gain_of_nothing"))


def test_the_tolerance_hinge_is_the_relaxed_tracking_test(key):
    robot = jm.Robot()
    batch = jm.random_scenarios(key, 2, jm.GeneratorConfig(horizon=100, aggressiveness=1.0))
    traj = jm.batch_rollout(jm.KinematicPlant(), jm.PaperController(), robot, jm.Gains(), batch)
    one = type(traj)(*(x[0] for x in traj))
    off, on = tune_loss.LossConfig(), tune_loss.LossConfig(w_tolerance=10.0, tracking_margin=0.002)
    extra = float(tune_loss.scenario_loss(one, on, robot)) - float(tune_loss.scenario_loss(one, off, robot))
    err = np.linalg.norm(np.asarray(one.xi_ref) - np.asarray(one.xi), axis=-1)
    t = on.hinge_temperature * (0.05 - 0.002)
    hinge = (t * np.logaddexp(0.0, (err - 0.002) / t) / (0.05 - 0.002)) ** 2
    assert extra == pytest.approx(10.0 * hinge.mean(), rel=1e-3)  # off by default: the loss is unchanged
    with pytest.raises(ValueError, match="tracking_margin"):
        tune_loss.LossConfig(tracking_margin=0.05)
    # The saturation term counts the steps the plant reports at its torque limit.
    saturated = np.zeros(one.saturated.shape, bool)
    saturated[[3, 10, 11, 50]] = True
    hit = one._replace(saturated=jnp.asarray(saturated))
    counted = float(tune_loss.scenario_loss(hit, tune_loss.LossConfig(w_saturation=5.0), robot))
    assert counted - float(tune_loss.scenario_loss(hit, off, robot)) == pytest.approx(5.0 * 4 / 100, rel=1e-5)
    with pytest.raises(ValueError, match="w_saturation"):
        tune_loss.LossConfig(w_saturation=-1.0)
