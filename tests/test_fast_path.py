"""The fast (scalar-unrolled) controller against the matrix reference, and bitwise reproducibility."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.controllers.paper import ReferenceController
from jaxmobman.core.numerics import ordered_sum
from jaxmobman.eval.sweep import load_sweep
from jaxmobman.model.kinematics import arm_terms, jbar_columns, weighted_pinv_rows
from jaxmobman.sim.scenario import GeneratorConfig

PLANT = jm.KinematicPlant()


def test_scalar_pinv_equals_matrix_pinv(x64, rng):
    robot = jm.Robot()
    for q in [np.zeros(7), np.r_[0.0, np.pi, np.zeros(5)], *rng.uniform(-3, 3, (20, 7))]:
        q = jnp.asarray(q)
        mx = jnp.asarray(rng.uniform(0.5, 2.0, 4))
        rows = weighted_pinv_rows(jbar_columns(arm_terms(robot, q)), mx, 0.05, 0.05)
        expected = jm.weighted_pinv(jm.jacobian_bar(robot, q), mx, 0.05, 0.05)
        np.testing.assert_allclose(np.array(rows, dtype=float), expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("layout, form", [("uniform", "default"), ("corridor", "default"), ("uniform", "2006")])
def test_fast_controller_gives_the_reference_trajectories(x64, key, layout, form):
    robot = jm.Robot()
    gains = jm.Gains(Mx=(1.0, 2.0, 0.5, 1.5), K=(1.2, 0.8, 1.0, 1.1))
    batch = jm.random_scenarios(key, 6, GeneratorConfig(horizon=400, layout=layout, aggressiveness=0.8))
    make = (lambda cls: cls()) if form == "default" else (lambda cls: cls.original())
    fast = jm.batch_rollout(PLANT, make(jm.PaperController), robot, gains, batch)
    ref = jm.batch_rollout(PLANT, make(ReferenceController), robot, gains, batch)
    assert int(np.sum(np.asarray(ref.active) == 0)) > 100  # obstacle avoidance is exercised
    for name in fast._fields:
        a, b = np.asarray(getattr(fast, name)), np.asarray(getattr(ref, name))
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=name)


def test_ordered_sum_is_a_sum_and_independent_of_batching(rng):
    x = jnp.asarray(rng.normal(size=(37, 5)).astype(np.float32))
    summed = jax.jit(ordered_sum)  # op by op, its slices and sums took 15 s to dispatch here
    np.testing.assert_allclose(summed(x), np.sum(np.asarray(x, np.float64), axis=0), rtol=1e-5)
    per_column = jnp.stack([summed(x[:, j]) for j in range(5)])
    np.testing.assert_array_equal(jax.jit(jax.vmap(ordered_sum, in_axes=1))(x), per_column)
    assert float(ordered_sum(jnp.zeros((0,)))) == 0.0


def _sweep(tmp_path, name, devices, chunk):
    out = tmp_path / name
    env = dict(os.environ, JAXMOBMAN_HOST_DEVICES=str(devices))
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", "jaxmobman.cli", "sweep", "--n", "40", "--horizon", "400", "--seed", "5"]
    cmd += ["--chunk-size", str(chunk), "--out", str(out), "--no-progress"]
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=600)
    return load_sweep(out)  # (summary, metrics), the pair checked to be of one run


@pytest.mark.slow  # three sweeps in processes of their own; the chunking alone: tests/test_closed_loop.py
def test_results_are_bitwise_independent_of_device_count_and_chunk_size(tmp_path):
    s1, m1 = _sweep(tmp_path, "one", 1, 32)
    s2, m2 = _sweep(tmp_path, "two", 2, 16)
    assert (s1["devices"], s2["devices"]) == (1, 2)
    assert m1.keys() == m2.keys()
    for name in m1:
        np.testing.assert_array_equal(m1[name], m2[name], err_msg=name)
    for name in ("success_rate", "collision_rate", "tracking_rmse_mean", "min_clearance_p05", "alpha_mean"):
        assert s1[name] == s2[name], name
