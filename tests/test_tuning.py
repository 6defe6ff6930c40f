"""Gain tuning: gradients of the surrogate loss, the optimiser loop, the baselines, the CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.runtime.safe_files import npz_bytes, read_npz
from jaxmobman.sim.scenario import GeneratorConfig, Scenario
from jaxmobman.tune import checkpoint as tuning_checkpoint
from jaxmobman.tune import loss as tune_loss
from jaxmobman.tune import methods as tune_methods
from jaxmobman.tune import params as tune_params
from jaxmobman.tune import problem as tune_problem
from jaxmobman.tune import runner as tune_runner
from jaxmobman.viz.plots import tuning_curves_figure

EXACT = tune_problem.Problem()  # exact arbitration derivative (the default)


def _batch(key, n, horizon, **kw):
    return jm.random_scenarios(key, n, GeneratorConfig(horizon=horizon, **kw))


@pytest.mark.slow
def test_check_grads_of_the_loss_on_short_rollouts(x64, key):
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 3, 40)
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS + tune_params.OPTIONAL_PARAMETERS)
    check_grads(
        jax.jit(lambda th: tune_problem.batch_loss(EXACT, robot, base, th, batch)),
        (theta,),
        order=1,
        modes=("rev",),
        eps=1e-6,
    )


@pytest.mark.slow  # 2000 float64 steps; the default suite checks the controller step's gradients (test_control.py)
def test_autodiff_matches_finite_differences_over_a_full_length_rollout(x64):
    robot, base = jm.Robot(), jm.Gains()
    # One 20 s scenario (2000 steps), operator active, obstacles far: no switch of the active
    # constraint, so the loss is smooth in the gains.
    t = np.arange(2000) * 0.01
    joystick = np.stack([0.25 * np.cos(0.4 * t), 0.25 * np.sin(0.7 * t)], axis=1)
    sc = Scenario(
        joystick=jnp.asarray(joystick[None]),
        obstacles=jnp.asarray([[[30.0, 30.0]]]),
        obstacle_mask=jnp.ones((1, 1), bool),
        q0=jnp.asarray([[0.4, 1.2, 0.0, 0.0, 0.3, 0.0, 0.0]]),
    )
    params = tune_params.DEFAULT_PARAMETERS + tune_params.OPTIONAL_PARAMETERS
    theta = tune_params.gains_to_theta(base, params)
    loss, grad = tune_problem.loss_and_grad(EXACT, robot, base, theta, sc)
    flat = tune_params.flatten_theta(theta, params)
    g = tune_params.flatten_theta(grad, params)
    f = jax.jit(lambda th: tune_problem.batch_loss(EXACT, robot, base, th, sc))
    eps = 1e-6
    for i in range(flat.size):
        e = np.zeros_like(flat)
        e[i] = eps
        up = float(f(tune_params.unflatten_theta(flat + e, theta, params)))
        down = float(f(tune_params.unflatten_theta(flat - e, theta, params)))
        fd = (up - down) / (2 * eps)
        assert abs(fd - g[i]) <= 1e-3 * max(abs(fd), 1e-3 * abs(float(loss))), (i, fd, g[i])


@pytest.mark.slow  # the relaxation is off by default
def test_straight_through_relaxation_keeps_the_forward_values(key):
    robot, gains = jm.Robot(), jm.Gains()
    batch = _batch(key, 4, 400, aggressiveness=0.9)
    exact = jm.batch_rollout(jm.KinematicPlant(), jm.PaperController(), robot, gains, batch)
    relaxed = jm.batch_rollout(jm.KinematicPlant(), jm.PaperController(switch_temperature=0.02), robot, gains, batch)
    for a, b in zip(exact, relaxed):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="switch_temperature"):
        jm.PaperController(switch_temperature=-1.0)


@pytest.mark.slow  # a gradient through whole rollouts from singular starts; tests/test_control.py checks each step's
def test_no_nan_gradient_at_singular_or_touching_states():
    robot, base = jm.Robot(), jm.Gains()
    q0 = jnp.asarray(
        [
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # arm stretched: w_arm = 0
            [0.0, np.pi, 0.0, 0.0, 0.0, 0.0, 0.0],  # arm folded
            [2.5, -2.5, 0.0, 0.0, 0.0, 0.0, 0.0],  # at both joint limits
            [0.5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # platform touching the obstacle
        ]
    )
    # One obstacle in each field's first slot, the other 11 masked: the shapes of the CLI test's
    # minibatch halves (2 scenarios x 100 steps x 12 slots), computed as the CLI computes them (the
    # halves' gradient program, tune_problem.on_devices), so both compile one program.
    first = jnp.asarray([[3.0, 3.0], [3.0, 3.0], [3.0, 3.0], [0.35, 0.0]])[:, None, :]
    obstacles = jnp.concatenate([first, jnp.full((4, 11, 2), 30.0)], axis=1)
    sc = Scenario(
        joystick=jnp.tile(jnp.asarray([0.3, 0.1]), (4, 100, 1)),
        obstacles=obstacles,
        obstacle_mask=jnp.arange(12)[None, :].repeat(4, 0) == 0,
        q0=q0,
    )
    names = tune_problem.all_parameters()  # every gain the paper's controller reads
    theta = tune_params.gains_to_theta(base, names)
    for loss, grad in tune_problem.on_devices(tune_problem.Problem(), robot, base, theta, sc, 2, per_scenario=False):
        assert np.isfinite(float(loss))
        flat = tune_params.flatten_theta(grad, names)
        assert np.all(np.isfinite(flat))
        assert np.count_nonzero(flat) > 10  # the gains reach the loss


def test_cotangent_fences_change_no_value_and_show_only_under_differentiation():
    from jaxmobman.core.fences import cotangent_fence, cotangent_fences

    def f(x, gate=None):
        def inner(x):
            s, c = cotangent_fence((jnp.sin(x), jnp.cos(x)))
            return jnp.sum(s * c + s**2)

        if gate is None:
            return inner(x)
        with cotangent_fences(gate):
            return inner(x)

    def fenced(x):
        return f(x, jnp.all(jnp.isfinite(x)))

    x = jnp.linspace(0.1, 1.0, 5)
    value, grad = jax.value_and_grad(f)(x)
    f_value, f_grad = jax.value_and_grad(fenced)(x)
    np.testing.assert_array_equal(value, f_value)
    np.testing.assert_allclose(grad, f_grad, rtol=1e-6)
    np.testing.assert_allclose(jax.jvp(f, (x,), (jnp.ones_like(x),))[1], jax.jvp(fenced, (x,), (jnp.ones_like(x),))[1])
    # A conditional in the derivative's program only; outside cotangent_fences, nothing at all.
    assert "cond[" in str(jax.make_jaxpr(jax.grad(fenced))(x))
    assert "cond[" not in str(jax.make_jaxpr(fenced)(x))
    assert "cond[" not in str(jax.make_jaxpr(jax.grad(f))(x))
    # A false gate gives NaN tangents (the gate is "the parameters are finite").
    assert np.all(np.isnan(jax.grad(lambda x: f(x, jnp.any(x > 10.0)))(x)))


def test_the_tuning_gradient_fences_the_values_many_kernels_read(key):
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 2, 3)
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS)

    def conds(problem):
        return str(
            jax.make_jaxpr(jax.grad(lambda th: tune_problem.batch_loss(problem, robot, base, th, batch)))(theta)
        ).count("cond[")

    # Five fences a step, a cond each in the plain scan's gradient: the pseudo-inverse, the
    # constraints' context, the tangential command's inputs and its result, and the two terms the
    # alpha scaling reads (under the checkpoint each shows twice: linearised and recomputed).
    assert conds(tune_problem.Problem(fence_cotangents=False)) == 0
    assert conds(tune_problem.Problem(checkpoint=False)) == 5
    assert conds(tune_problem.Problem()) == 10


@pytest.mark.slow
def test_the_fenced_gradient_is_the_unfenced_one(x64, key):
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 3, 40)
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS)
    fenced = tune_problem.loss_and_grad(tune_problem.Problem(), robot, base, theta, batch)
    unfenced = tune_problem.loss_and_grad(tune_problem.Problem(fence_cotangents=False), robot, base, theta, batch)
    np.testing.assert_allclose(fenced[0], unfenced[0], rtol=1e-12)
    for name in theta:
        np.testing.assert_allclose(fenced[1][name], unfenced[1][name], rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.slow
def test_train_step_compiles_once(key):
    robot, base = jm.Robot(), jm.Gains()
    problem = tune_problem.Problem(loss=tune_loss.LossConfig(w_speed=0.5))  # a problem no other test compiles
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS)
    a, b = _batch(key, 4, 50), _batch(jax.random.key(7), 4, 50)
    tune_problem.loss_and_grad(problem, robot, base, theta, a)
    size = tune_problem.loss_and_grad._cache_size()
    moved = jax.tree.map(lambda x: x + 0.1, theta)
    tune_problem.loss_and_grad(problem, robot, base, moved, b)
    assert tune_problem.loss_and_grad._cache_size() == size


# Tuning end to end (files, resume, held-out) runs in the default suite through
# test_cli_tune_writes_gains_history_and_held_out_summaries; that each method lowers the held-out
# loss is checked with the slow cases.
@pytest.mark.slow
@pytest.mark.parametrize("method", ["grad", "smoothed", "cmaes", "random"])
def test_tuning_lowers_the_held_out_loss(tmp_path, method):
    config = tune_runner.TuneConfig(
        method=method, iterations=12, batch_size=16, n_train=32, n_val=32, horizon=300, validate_every=4, popsize=4
    )
    history = tune_runner.tune(config, tmp_path, progress=False)
    records = history["records"]
    assert [r["iteration"] for r in records] == [0, 4, 8, 12]
    assert records[-1]["rollouts"] == (12 * 16 if method == "grad" else 12 * 16 * 4)
    results = tune_runner.held_out(config, tmp_path, n_test=64)
    assert results["tuned"]["loss"] < results["defaults"]["loss"]
    saved = jm.Gains.load(tmp_path / "gains.json")  # loadable by `jaxmobman sweep --gains`
    assert np.all(np.isfinite(np.asarray(saved.W)))
    assert json.loads((tmp_path / "history.json").read_text())["status"] == "done"
    tuning_curves_figure({method: history}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_cli_tune_writes_gains_history_and_held_out_summaries(tmp_path, capsys):
    args = ["tune", "--out", str(tmp_path), "--iterations", "2", "--n-train", "8", "--n-val", "8", "--n-test", "8"]
    args += ["--batch-size", "4", "--horizon", "100", "--validate-every", "1", "--no-progress", "--parameters", "all"]
    assert main(args) == 0
    assert "held-out success rate" in capsys.readouterr().out
    history = json.loads((tmp_path / "history.json").read_text())
    assert tuple(history["config"]["parameters"]) == tune_problem.all_parameters(
        tune_problem.Problem()
    )  # every gain the law reads
    for name in ("gains.json", "history.json", "summary.json", "summary_defaults.json"):
        assert (tmp_path / name).exists(), name
    summary = json.loads((tmp_path / "summary_defaults.json").read_text())
    # The held-out set is the 8 scenarios after the training and validation ones: evaluating the
    # defaults there again gives the file's figures.
    robot = jm.Robot()
    test = jm.random_scenarios(jax.random.key(0), 8, jm.GeneratorConfig(horizon=100), robot, start=16)
    again = tune_problem.evaluate(tune_problem.Problem(exact=jm.PaperController()), robot, jm.Gains(), test)
    assert summary["n"] == 8 and summary["success_rate"] == again["success_rate"]
    assert summary["tracking_rmse_mean"] == pytest.approx(again["tracking_rmse_mean"], rel=1e-6)
    with pytest.raises(SystemExit):
        main(["tune", "--out", str(tmp_path / "x"), "--parameters", "W,M_x"])
    assert "parameters" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["tune", "--out", str(tmp_path / "x"), "--clip-scenarios", "1.5"])
    assert "--clip-scenarios = 1.5" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["tune", "--out", str(tmp_path / "x"), "--switch-correction", "2"])
    assert "--switch-correction = 2.0" in capsys.readouterr().err


def test_non_finite_gradient_skips_the_step_and_never_writes_nan(tmp_path, monkeypatch):
    def bad(problem, robot, base, theta, batch):
        return jnp.asarray(jnp.nan), jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), theta)

    monkeypatch.setattr(tune_problem, "loss_and_grad", bad)
    # The sizes of the CLI test below, so the validation program is compiled once for both.
    config = tune_runner.TuneConfig(iterations=3, batch_size=4, n_train=8, n_val=8, horizon=100, validate_every=1)
    with pytest.warns(RuntimeWarning, match="step skipped"):
        history = tune_runner.tune(config, tmp_path, progress=False)
    assert history["skipped_steps"] == 3
    assert jm.Gains.load(tmp_path / "gains.json").to_dict() == jm.Gains().to_dict()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.pop("K"), "missing gains"),
        (lambda d: d.update(W=[-1.0, 4.0]), "W"),
        (lambda d: d.update(alpha_max=float("nan")), "alpha_max"),
    ],
)
def test_tune_rejects_bad_gains_files(tmp_path, capsys, change, match):
    data = jm.Gains().to_dict()
    change(data)
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(data))
    with pytest.raises(SystemExit):
        main(["tune", "--out", str(tmp_path / "out"), "--gains", str(path)])
    assert match in capsys.readouterr().err


def test_tune_config_errors_name_the_field():
    with pytest.raises(ValueError, match="method"):
        tune_runner.TuneConfig(method="adam")
    with pytest.raises(ValueError, match="parameters"):
        tune_runner.TuneConfig(parameters=("W", "M_x"))
    with pytest.raises(ValueError, match="batch_size"):
        tune_runner.TuneConfig(batch_size=64, n_train=32)
    assert dataclasses.replace(tune_runner.TuneConfig(), parameters=("W",)).parameters == ("W",)
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="clip_scenarios"):
            tune_runner.TuneConfig(clip_scenarios=bad)
    with pytest.raises(ValueError, match=r"clip_scenarios.*cmaes"):
        tune_runner.TuneConfig(method="cmaes", clip_scenarios=0.5)
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="switch_correction"):
            tune_runner.TuneConfig(switch_correction=bad)
    with pytest.raises(ValueError, match=r"switch_correction.*smoothed"):
        tune_runner.TuneConfig(method="smoothed", switch_correction=0.9)


def test_smoothed_gradient_estimates_the_gradient():
    rng = np.random.default_rng(0)
    a, x = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -0.2])

    def loss(y):  # a quadratic: the smoothed gradient equals the true one, 2 a * y
        return np.sum(a * y**2, axis=-1)

    eps = rng.normal(size=(20000, 3))
    g = tune_methods.smoothed_gradient(loss(x + 0.1 * eps), loss(x - 0.1 * eps), eps, 0.1)
    np.testing.assert_allclose(g, 2 * a * x, atol=0.03)
    # Across a step of the loss (a switch) it sees the jump, where a derivative sees nothing.
    g = tune_methods.smoothed_gradient(np.heaviside(0.1 * eps[:, 0], 0), np.heaviside(-0.1 * eps[:, 0], 0), eps, 0.1)
    assert g[0] == pytest.approx(1 / (0.1 * np.sqrt(2 * np.pi)), rel=0.05)  # the step's smoothed slope


def test_switch_correction_adds_only_what_the_gradient_misses():
    rng = np.random.default_rng(1)
    n, sigma = 20000, 0.1
    a, x = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -0.2])
    eps = rng.normal(size=(n, 3))

    def quadratic(y):
        return np.sum(a * y**2, axis=-1)

    # A smooth loss: the central difference is the gradient's slope exactly, so nothing is missed.
    slopes = np.broadcast_to(2 * a * x, (n, 3))
    c = tune_problem.switch_correction(quadratic(x + sigma * eps), quadratic(x - sigma * eps), eps, slopes, sigma)
    np.testing.assert_allclose(c, 0.0, atol=1e-12)
    # A step (a switch) half a smoothing radius away, on top of it, of a height of each
    # scenario's own (uniform in [0, 1]): the gradient sees only the quadratic, the correction
    # adds the step's smoothed slope E[height] phi(0.5) / sigma along the first axis (phi the
    # normal density), within 4 standard errors; only the scenarios whose pair straddles the step
    # contribute.
    height = rng.uniform(size=n)

    def step(y):
        return height * np.heaviside(y[:, 0] - (x[0] + 0.5 * sigma), 0)

    plus = quadratic(x + sigma * eps) + step(x + sigma * eps)
    minus = quadratic(x - sigma * eps) + step(x - sigma * eps)
    c = tune_problem.switch_correction(plus, minus, eps, slopes, sigma)
    per = (plus - minus) / (2 * sigma) - np.sum(eps * slopes, axis=1)
    se = np.std(per[:, None] * eps, axis=0) / np.sqrt(n)
    expected = np.array([0.5 * np.exp(-0.125) / np.sqrt(2 * np.pi) / sigma, 0.0, 0.0])
    assert np.all(np.abs(c - expected) < 4 * se), (c, expected, se)
    # Clipped at a quantile, no scenario's missed slope counts for more than that quantile's.
    clipped = tune_problem.switch_correction(plus, minus, eps, slopes, sigma, quantile=0.9)
    limit = np.quantile(np.abs(per), 0.9)
    assert 0 < limit < np.max(np.abs(per))
    np.testing.assert_allclose(clipped, np.mean(np.clip(per, -limit, limit)[:, None] * eps, axis=0), rtol=1e-12)
    assert np.linalg.norm(clipped) < np.linalg.norm(c)


@pytest.mark.slow  # compiles a forward-mode rollout with 33 tangents
def test_scenario_gradients_in_forward_mode_are_those_of_reverse_mode(key):
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 2, 100)
    theta = tune_params.gains_to_theta(base, tune_problem.all_parameters())
    losses, grads = tune_problem.loss_and_scenario_grads(EXACT, robot, base, theta, batch)
    f_losses, f_grads = tune_problem.forward_value_and_grad(
        lambda th: tune_problem.scenario_losses(EXACT, robot, base, th, batch), theta
    )
    np.testing.assert_allclose(f_losses, losses, rtol=1e-5, atol=1e-6)
    for name in theta:
        np.testing.assert_allclose(f_grads[name], grads[name], rtol=1e-3, atol=1e-6)


def test_clipped_mean_bounds_every_scenario_against_the_raw_gradients():
    rng = np.random.default_rng(0)
    grads = {"a": rng.normal(size=(9, 2)) * np.arange(1, 10)[:, None] ** 2, "b": rng.normal(size=(9,))}
    norms = np.sqrt(np.sum(grads["a"] ** 2, axis=1) + grads["b"] ** 2)
    mean, clip = tune_problem.clipped_mean(grads, 0.5)
    assert clip == pytest.approx(np.median(norms))
    # Scenario by scenario: below the clip unchanged, above it scaled to the clip, same direction.
    scaled = {k: [] for k in grads}
    for i in range(9):
        s = min(1.0, clip / norms[i])
        for k in grads:
            scaled[k].append(grads[k][i] * s)
        assert s * norms[i] <= clip * (1 + 1e-12)
    for k in grads:
        np.testing.assert_allclose(mean[k], np.mean(scaled[k], axis=0), rtol=1e-12)
    # The top quantile clips nothing: the plain mean.
    plain, _ = tune_problem.clipped_mean(grads, 1.0)
    for k in grads:
        np.testing.assert_allclose(plain[k], grads[k].mean(0), rtol=1e-12)
    # A zero gradient stays zero (no division by its norm).
    zero = {"a": np.zeros((3, 2)), "b": np.zeros(3)}
    assert all(np.all(v == 0) for v in tune_problem.clipped_mean(zero, 0.5)[0].values())


def edit_checkpoint(path, edit) -> None:
    """Change the JSON document of a tuning checkpoint in place (``edit(document)``)."""
    arrays = read_npz(path, 1 << 28)
    document = json.loads(arrays["checkpoint.json"].tobytes())
    edit(document)
    arrays["checkpoint.json"] = np.frombuffer(json.dumps(document).encode(), np.uint8)
    path.write_bytes(npz_bytes(arrays))


def _small_config(**changes) -> tune_runner.TuneConfig:
    """The tuning tests' sizes (those of the CLI test above, so programs are compiled once)."""
    sizes = dict(iterations=6, batch_size=4, n_train=8, n_val=8, horizon=100, validate_every=2, popsize=4)
    return tune_runner.TuneConfig(**sizes, parameters=tune_problem.all_parameters(), **changes)


def test_backtracking_returns_to_the_best_gains_with_half_the_step(tmp_path):
    # A step far too long makes validations worse; each worse one sends the run back to the best
    # gains so far and halves the step. Sizes of the tests around, so programs are shared.
    config = _small_config(method="grad", learning_rate=3.0, backtrack=True)
    history = tune_runner.tune(config, tmp_path, progress=False)
    losses = [r["val_loss"] for r in history["records"]]
    worse = sum(loss >= min(losses[:i]) for i, loss in enumerate(losses) if i > 0)
    assert worse >= 1, losses
    _, loop = tuning_checkpoint.load(tmp_path / "checkpoint.npz")
    theta = tune_params.gains_to_theta(jm.Gains(), config.parameters)
    tuning_checkpoint.restore(loop, {"theta": theta})
    assert loop["step_scale"] == 0.5**worse
    best = tune_params.gains_to_theta(jm.Gains.load(tmp_path / "gains.json"), config.parameters)
    if losses[-1] >= min(losses[:-1]):  # the run ended on a worse validation: it is back at the best
        for name in config.parameters:
            np.testing.assert_allclose(np.asarray(loop["theta"][name]), np.asarray(best[name]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "method, backtrack, clip, correction",
    [
        ("grad", False, 0.0, 0.0),
        # The backtracking, clipping and correction variants resume through the same loop as plain
        # gradients; the default run keeps the plain one, the slow run each variant.
        pytest.param("grad", True, 0.0, 0.0, marks=pytest.mark.slow),
        pytest.param("grad", False, 0.5, 0.0, marks=pytest.mark.slow),
        pytest.param("grad", False, 0.0, 0.9, marks=pytest.mark.slow),
        ("smoothed", False, 0.0, 0.0),
        ("random", False, 0.0, 0.0),
        pytest.param("cmaes", False, 0.0, 0.0, marks=pytest.mark.slow),
    ],
)
def test_interrupted_tuning_resumes_to_the_uninterrupted_result(
    tmp_path, monkeypatch, method, backtrack, clip, correction
):
    # The sizes and parameters of the CLI test above, so the programs are compiled once for both.
    # Long steps with backtracking, so that the run backtracks.
    lr = 3.0 if backtrack else 0.05
    config = _small_config(
        method=method, backtrack=backtrack, learning_rate=lr, clip_scenarios=clip, switch_correction=correction
    )
    whole = tune_runner.tune(config, tmp_path / "whole", progress=False)
    if method == "grad":  # the corrected gradient's two extra forward rollouts of each scenario are counted
        assert whole["rollouts"] == config.iterations * config.batch_size * (3 if correction else 1)
    calls = {"n": 0}
    name = "split_loss_and_grad" if method == "grad" else "split_population_loss"
    name = "corrected_loss_and_grad" if correction else name
    real = getattr(tune_methods, name)

    def interrupted(*args):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(tune_methods, name, interrupted)
    with pytest.raises(KeyboardInterrupt):
        tune_runner.tune(config, tmp_path / "parts", progress=False)
    monkeypatch.setattr(tune_methods, name, real)
    assert json.loads((tmp_path / "parts" / "history.json").read_text())["status"] == "running"
    resumed = tune_runner.tune(config, tmp_path / "parts", progress=False, resume=True)
    keys = ("iteration", "rollouts", "val_loss", "train_loss", "gains")
    assert [[r[k] for k in keys] for r in resumed["records"]] == [[r[k] for k in keys] for r in whole["records"]]
    assert (tmp_path / "parts" / "gains.json").read_text() == (tmp_path / "whole" / "gains.json").read_text()
    with pytest.raises(ValueError, match="another configuration"):
        tune_runner.tune(dataclasses.replace(config, seed=1), tmp_path / "parts", progress=False, resume=True)
    # A checkpoint written before a setting existed resumes, the setting taking its default.
    edit_checkpoint(tmp_path / "parts" / "checkpoint.npz", lambda doc: doc["loss_config"].pop("w_tolerance"))
    again = tune_runner.tune(config, tmp_path / "parts", progress=False, resume=True)
    assert again["records"] == resumed["records"]


def test_scenario_gradients_average_to_the_batch_gradient_and_are_clipped_over_the_whole_minibatch(key):
    # After the resume tests, whose clipped run compiled the programs this one calls (the same
    # shapes), and the NaN test, which compiled the gradient of a minibatch half (tune_problem.on_devices).
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 4, 100)
    theta = tune_params.gains_to_theta(base, tune_problem.all_parameters())
    losses, grads = tune_problem.split_scenario_grads(EXACT, robot, base, theta, batch, 2)
    loss, grad = tune_problem.on_devices(EXACT, robot, base, theta, batch, 2, per_scenario=False)[0]  # of batch[:2]
    np.testing.assert_allclose(float(np.mean(losses[:2])), float(loss), rtol=1e-6)
    for name in theta:
        assert grads[name].shape == (4, *jnp.shape(theta[name]))
        np.testing.assert_allclose(grads[name][:2].mean(0), grad[name], rtol=1e-4, atol=1e-7)

    loss, grad = tune_problem.split_loss_and_grad(EXACT, robot, base, theta, batch, 2, clip=0.5)
    expected, _ = tune_problem.clipped_mean(grads, 0.5)
    assert float(loss) == pytest.approx(np.mean(losses), rel=1e-6)
    for name in theta:
        np.testing.assert_allclose(grad[name], expected[name], rtol=1e-6, atol=1e-9)

    def flat(g):
        return np.concatenate([np.ravel(g[k]) for k in theta])

    # Clipping happened, and over the four scenarios: not the plain mean, not the slices' clips.
    plain = {k: v.mean(0) for k, v in grads.items()}
    per_slice = [tune_problem.clipped_mean({k: v[i : i + 2] for k, v in grads.items()}, 0.5)[0] for i in (0, 2)]
    sliced = {k: (per_slice[0][k] + per_slice[1][k]) / 2 for k in theta}
    for other in (plain, sliced):
        assert np.linalg.norm(flat(grad) - flat(other)) > 1e-3 * np.linalg.norm(flat(other))


def test_paired_losses_are_each_scenarios_loss_under_its_own_gains(key):
    # The corrected gradient's forward rollouts: scenario i under thetas[i] and thetas[N + i],
    # whatever the slices (sizes of the tests above, so the programs are shared).
    robot, base = jm.Robot(), jm.Gains()
    batch = _batch(key, 4, 100)
    theta = tune_params.gains_to_theta(base, tune_problem.all_parameters())
    names = tuple(theta)
    x = tune_params.flatten_theta(theta, names)
    steps = np.random.default_rng(0).normal(size=(8, x.size)) * 0.1
    points = [tune_params.unflatten_theta(x + d, theta, names) for d in steps]

    def stacked(some):
        return jax.tree.map(lambda *a: jnp.stack(a), *some)

    paired = np.concatenate(
        tune_problem.split_paired_losses(EXACT, robot, base, stacked(points[:4]), stacked(points[4:]), batch, 2)
    )
    assert paired.shape == (8,)
    for j, th in enumerate(points):
        # Every scenario's loss under gains th, by the gradient program the tests above compiled.
        losses, _ = tune_problem.split_scenario_grads(EXACT, robot, base, th, batch, 2)
        # To rounding: another program's kernels (6e-6 relative seen here).
        assert float(paired[j]) == pytest.approx(float(losses[j % 4]), rel=1e-4, abs=1e-8), j
    assert not np.allclose(paired[:4], paired[4:])  # the two sets of gains differ
