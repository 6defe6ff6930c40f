"""The vectorisable sines and cosines (jaxmobman.core.trig) against float64, and the sweep without libm calls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.core import trig


@pytest.mark.parametrize("limit", [1.0, 10.0, 1e4])
def test_sincos_is_within_1e_7_of_float64(limit, rng):
    x = rng.uniform(-limit, limit, 1_000_000).astype(np.float32)
    s, c = jax.jit(trig.sincos)(x)
    assert s.dtype == c.dtype == jnp.float32
    exact = x.astype(np.float64)
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(exact))) <= 1e-7
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(exact))) <= 1e-7


def test_sincos_at_special_points():
    x = jnp.asarray([0.0, -0.0, 1e-30, -1e-20, np.pi / 2, np.pi, -np.pi / 2], jnp.float32)
    s, c = trig.sincos(x)
    np.testing.assert_array_equal(s[:4], x[:4])  # sin x = x below rounding
    np.testing.assert_array_equal(c[:4], 1.0)
    np.testing.assert_allclose(s[4:], np.sin(np.asarray(x[4:], np.float64)), atol=1e-7)
    np.testing.assert_allclose(c[4:], np.cos(np.asarray(x[4:], np.float64)), atol=1e-7)
    bad_s, bad_c = trig.sincos(jnp.asarray([np.nan, np.inf, -np.inf], jnp.float32))
    assert np.isnan(bad_s).all() and np.isnan(bad_c).all()  # as the C library's


def test_derivatives_are_the_exact_ones(rng):
    x = jnp.asarray(rng.uniform(-20, 20, 64), jnp.float32)
    np.testing.assert_array_equal(jax.vmap(jax.grad(trig.sin))(x), trig.cos(x))
    np.testing.assert_array_equal(jax.vmap(jax.grad(trig.cos))(x), -trig.sin(x))
    np.testing.assert_array_equal(jax.vmap(jax.jacfwd(trig.sin))(x), trig.cos(x))
    second = jax.vmap(jax.grad(jax.grad(trig.sin)))(x)  # the rule is differentiable again
    np.testing.assert_array_equal(second, -trig.sin(x))


def test_float64_takes_the_c_library(x64, rng):
    x = jnp.asarray(rng.uniform(-20, 20, 1000))
    s, c = trig.sincos(x)
    assert s.dtype == jnp.float64
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))
    a = jnp.linspace(-3.0, 3.0, 6001)
    np.testing.assert_allclose(trig.sin_over(a), np.sinc(np.asarray(a) / np.pi), rtol=1e-14, atol=0)


def test_sin_over_is_smooth_and_finite_at_zero(rng):
    a = np.concatenate([rng.uniform(-3, 3, 10000), [0.0, 0.5, -0.5, np.nextafter(0.5, 0), 1e-30]]).astype(np.float32)
    value = trig.sin_over(jnp.asarray(a))
    exact = np.sinc(a.astype(np.float64) / np.pi)
    np.testing.assert_allclose(value, exact, rtol=2e-7, atol=0)
    grad = jax.vmap(jax.grad(trig.sin_over))(jnp.asarray(a))
    assert np.isfinite(grad).all() and grad[-5] == 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        exact_grad = np.where(a == 0, 0.0, (np.cos(a.astype(np.float64)) - exact) / a.astype(np.float64))
    np.testing.assert_allclose(grad, exact_grad, atol=1e-6)  # continuous across the switch at |a| = 0.5


def test_the_sweep_program_calls_no_sine_or_cosine():
    """XLA's CPU backend makes each sine or cosine a scalar libm call inside its kernel; the sweep
    program of the default controller has none (jaxmobman.core.trig)."""
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.sim.batching import vmap_chunk

    robot, config = jm.Robot(), jm.GeneratorConfig(horizon=20)
    scenarios = jm.random_scenarios(jax.random.key(0), 2, config, robot)
    for controller in (jm.PaperController(), jm.PaperController.original()):
        fn = vmap_chunk(sweep_function(jm.KinematicPlant(), controller, config.dt), 2)
        text = fn.lower(scenarios, robot, jm.Gains()).as_text()
        assert "stablehlo.sine" not in text and "stablehlo.cosine" not in text
        assert "stablehlo.multiply" in text  # the program is there
