"""The persistent compilation cache: a second run of the same sweep compiles nothing new and gives
the same bits; two processes share one folder; it can be turned off."""

import json

import numpy as np
import pytest
from cli_helpers import finish, start

from jaxmobman.eval.sweep import load_sweep

SWEEP = ["sweep", "--n", "16", "--horizon", "60", "--seed", "2", "--no-progress"]


def _entries(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith("-cache")) if folder.exists() else []


def test_a_second_sweep_loads_every_program_from_the_cache_and_off_writes_nothing(tmp_path):
    cache, unused = tmp_path / "cache", tmp_path / "unused"
    first = start([*SWEEP, "--out", str(tmp_path / "cold"), "--compile-cache", str(cache)])
    # Beside it, a run with the cache turned off although the environment names a folder.
    off = start(
        [*SWEEP, "--out", str(tmp_path / "off"), "--no-compile-cache"], {"JAXMOBMAN_COMPILE_CACHE": str(unused)}
    )
    for rc, out in map(finish, (first, off)):
        assert rc == 0, out
    assert _entries(unused) == []
    cold = _entries(cache)
    assert cold, "the first run wrote no compiled program"
    # Two processes at once on the warm folder (reads and writes go through JAX's file lock).
    runs = [start([*SWEEP, "--out", str(tmp_path / f"warm{i}"), "--compile-cache", str(cache)]) for i in (1, 2)]
    for rc, out in map(finish, runs):
        assert rc == 0, out
    assert _entries(cache) == cold  # nothing compiled anew
    _, m_cold = load_sweep(tmp_path / "cold")
    for name in ("off", "warm1", "warm2"):
        _, m = load_sweep(tmp_path / name)
        for field in m_cold:
            np.testing.assert_array_equal(m_cold[field], m[field], err_msg=f"{name}: {field}")
    summary = json.loads((tmp_path / "warm1" / "summary.json").read_text())
    assert summary["n"] == 16


def test_a_folder_that_cannot_be_written_is_refused(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    bad = start([*SWEEP, "--out", str(tmp_path / "c"), "--compile-cache", str(blocked)])
    rc, out = finish(bad)
    assert rc == 2 and "--compile-cache" in out and not (tmp_path / "c" / "summary.json").exists()


@pytest.mark.slow  # two sweeps in fresh processes
def test_a_folder_filled_without_a_size_limit_is_used(tmp_path):
    # JAX without a size limit writes programs without access-time files; with the limit its
    # eviction reads them and, missing, failed every write: nothing was ever cached there.
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "jit_other-0123-cache").write_bytes(b"a program compiled elsewhere")
    rc, out = finish(start([*SWEEP, "--out", str(tmp_path / "run"), "--compile-cache", str(cache)]))
    assert rc == 0, out
    assert "Error writing persistent compilation cache" not in out
    assert len(_entries(cache)) > 1 and (cache / "jit_other-0123-atime").exists()


@pytest.mark.slow  # three fresh processes tracing and loading
def test_a_traced_program_is_kept_and_loaded_without_tracing_again(tmp_path, monkeypatch):
    import jax

    import jaxmobman as jm
    from jaxmobman.eval.metrics import Metrics
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.runtime import program_cache
    from jaxmobman.sim.batching import vmap_chunk

    monkeypatch.setattr(program_cache, "folder", lambda: tmp_path / program_cache.FOLDER)
    robot, gains, config = jm.Robot(), jm.Gains(), jm.GeneratorConfig(horizon=30)
    static = (jm.KinematicPlant(), jm.PaperController(), config.dt)
    args = (jm.random_scenarios(jax.random.key(3), 4, config, robot), robot, gains)
    fn = vmap_chunk(sweep_function(*static), 2)
    tree = jax.tree.structure(Metrics(*([0] * len(Metrics._fields))))
    first = program_cache.load_or_export("sweep", static, fn, args, tree)(*args)
    (entry,) = (tmp_path / program_cache.FOLDER).iterdir()

    exports = _count_exports(monkeypatch)
    # Called again in this process, it is the same program; in a new process (the memo cleared)
    # it is read from the folder.
    assert program_cache.load_or_export("sweep", static, fn, args, tree) is program_cache.load_or_export(
        "sweep", static, fn, args, tree
    )
    program_cache._LOADED.clear()
    again = program_cache.load_or_export("sweep", static, fn, args, tree)(*args)
    assert exports == []  # loaded, not traced
    for a, b, c in zip(jax.tree.leaves(first), jax.tree.leaves(again), jax.tree.leaves(fn(*args))):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)  # the same bits as the program traced in this process
    # Another configuration is another entry; an entry cut short is written again.
    other = (jm.KinematicPlant(substeps=4), *static[1:])
    assert program_cache.key("sweep", other, args) != program_cache.key("sweep", static, args)
    entry.write_bytes(entry.read_bytes()[:100])
    program_cache._LOADED.clear()
    mended = program_cache.load_or_export("sweep", static, fn, args, tree)(*args)
    assert exports == [1]
    np.testing.assert_array_equal(jax.tree.leaves(mended)[0], jax.tree.leaves(first)[0])
    assert entry.stat().st_size > 100


def test_a_configuration_is_described_exactly_or_not_at_all():
    import jaxmobman as jm
    from jaxmobman.runtime.program_cache import describe

    assert describe(jm.Robot()) == describe(jm.Robot())
    nudged = jm.Robot(link_lengths=(0.5, 0.4 + 1e-7))  # beyond what an array's repr prints
    assert describe(nudged) != describe(jm.Robot())

    class Foreign:  # a type of another module: its code is not in the key
        pass

    assert describe((jm.PaperController(), Foreign())) is None


def _count_exports(monkeypatch):
    import jax

    real_export, exports = jax.export.export, []

    def counted(*a, **k):
        exports.append(1)
        return real_export(*a, **k)

    monkeypatch.setattr(jax.export, "export", counted)
    return exports


@pytest.mark.slow
def test_the_tuning_validation_program_is_kept_and_gives_the_traced_bits(tmp_path, monkeypatch):
    import jax

    import jaxmobman as jm
    from jaxmobman.runtime import program_cache
    from jaxmobman.tune import loss as tune_loss
    from jaxmobman.tune import problem as tune_problem

    robot, gains = jm.Robot(), jm.Gains()
    scenarios = jm.random_scenarios(jax.random.key(5), 6, jm.GeneratorConfig(horizon=40), robot)
    problem = tune_problem.Problem(loss=tune_loss.LossConfig(w_speed=0.7))  # a problem no other test evaluates
    traced, traced_metrics = tune_problem.evaluate_with_metrics(problem, robot, gains, scenarios, chunk_size=4)
    monkeypatch.setattr(program_cache, "folder", lambda: tmp_path / program_cache.FOLDER)
    kept, kept_metrics = tune_problem.evaluate_with_metrics(problem, robot, gains, scenarios, chunk_size=4)
    assert [p.name.split("-")[0] for p in (tmp_path / program_cache.FOLDER).iterdir()] == ["validation"]
    program_cache._LOADED.clear()  # as in a new process
    exports = _count_exports(monkeypatch)
    loaded, loaded_metrics = tune_problem.evaluate_with_metrics(problem, robot, gains, scenarios, chunk_size=4)
    assert exports == []  # loaded, not traced
    assert traced == kept == loaded
    for field in traced_metrics._fields:
        a = getattr(traced_metrics, field)
        np.testing.assert_array_equal(a, getattr(kept_metrics, field), err_msg=field)
        np.testing.assert_array_equal(a, getattr(loaded_metrics, field), err_msg=field)


@pytest.mark.slow
def test_the_tuning_gradient_program_is_kept_and_gives_the_traced_bits(tmp_path, monkeypatch):
    import jax

    import jaxmobman as jm
    from jaxmobman.runtime import program_cache
    from jaxmobman.tune import loss as tune_loss
    from jaxmobman.tune import params as tune_params
    from jaxmobman.tune import problem as tune_problem

    robot, base = jm.Robot(), jm.Gains()
    scenarios = jm.random_scenarios(jax.random.key(6), 4, jm.GeneratorConfig(horizon=30), robot)
    problem = tune_problem.Problem(loss=tune_loss.LossConfig(w_speed=0.7))
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS)
    traced = tune_problem.split_loss_and_grad(problem, robot, base, theta, scenarios, 2)
    monkeypatch.setattr(program_cache, "folder", lambda: tmp_path / program_cache.FOLDER)
    kept = tune_problem.split_loss_and_grad(problem, robot, base, theta, scenarios, 2)
    program_cache._LOADED.clear()
    exports = _count_exports(monkeypatch)
    loaded = tune_problem.split_loss_and_grad(problem, robot, base, theta, scenarios, 2)
    assert exports == []
    for a, b, c in zip(jax.tree.leaves(traced), jax.tree.leaves(kept), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_one_call_clears_every_program_the_process_holds():
    import jax

    import jaxmobman as jm
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.runtime import programs
    from jaxmobman.sim.batching import map_chunks
    from jaxmobman.tune import problem  # noqa: F401  (registers its programs)

    robot, gains = jm.Robot(), jm.Gains()
    scenarios = jm.random_scenarios(jax.random.key(0), 4, jm.GeneratorConfig(horizon=20))
    fn = sweep_function(jm.KinematicPlant(), jm.PaperController(), scenarios.dt)
    map_chunks(fn, scenarios, 4, shared=(robot, gains))
    held = programs.sizes()
    expected = ("jaxmobman.eval.sweep.sweep_function", "jaxmobman.sim.batching.compile_for")
    assert all(held[name] > 0 for name in expected), held
    assert {"jaxmobman.tune.problem.validation_fn", "jaxmobman.sim.scenario.draw_program"} <= held.keys()
    programs.clear()
    assert set(programs.sizes().values()) == {0}
