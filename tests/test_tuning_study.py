"""The tuning study's aggregate: intervals over seeds, pooled success, the gradient's reach."""

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from jaxmobman.eval.metrics import wilson_interval
from jaxmobman.studies.common import first_reached, paired_difference, t_interval
from jaxmobman.studies.gradient_spread import format_spread, gradient_spread, precision_gap
from jaxmobman.studies.pareto import format_pareto
from jaxmobman.studies.transfer import format_controllers, format_controllers_seeds, pool_controllers
from jaxmobman.studies.tuning_seeds import check_study, format_study, run_study, summarize_study

ROOT = Path(__file__).resolve().parent.parent


def _run(seed, losses, cmaes_rollouts=1000, grad_curve=()):
    table = {
        m: {"loss": loss, "success_rate": rate, "rollouts": rollouts}
        for m, (loss, rate, rollouts) in zip(("defaults", "grad", "cmaes", "random"), losses)
    }
    table["cmaes"]["rollouts"] = cmaes_rollouts
    curve = [{"rollouts": r, "test_loss": loss} for r, loss in grad_curve]
    return {"set": "s", "iterations": 10, "seed": seed, "result": {"table": table}, "curves": {"grad": curve}}


def test_t_interval_is_students():
    mean, lo, hi = t_interval([1.0, 2.0, 4.0])
    half = stats.t.ppf(0.975, 2) * np.std([1.0, 2.0, 4.0], ddof=1) / math.sqrt(3)
    assert mean == pytest.approx(7 / 3) and lo == pytest.approx(7 / 3 - half) and hi == pytest.approx(7 / 3 + half)
    assert t_interval([5.0]) == (5.0, 5.0, 5.0)


def test_reached_is_the_first_point_at_or_below_the_target():
    curve = [{"rollouts": 0, "test_loss": 3.0}, {"rollouts": 64, "test_loss": 2.0}, {"rollouts": 128, "test_loss": 1.0}]
    assert first_reached(curve, 2.0) == 64 and first_reached(curve, 0.5) is None


def test_summary_pools_success_and_pairs_the_loss_difference_by_seed():
    n_test = 100
    runs = [
        _run(0, [(1.0, 0.90, 0), (0.6, 0.95, 320), (0.7, 0.93, 1600), (0.9, 0.91, 1600)], 1600, [(0, 1.0), (160, 0.7)]),
        _run(1, [(2.0, 0.80, 0), (1.5, 0.85, 320), (1.4, 0.86, 1600), (1.9, 0.81, 1600)], 1600, [(0, 2.0), (320, 1.5)]),
    ]
    study = summarize_study(runs, {"s": ("W",)}, n_test)
    row = study["rows"][0]
    grad = row["methods"]["grad"]
    assert grad["test_loss"] == [0.6, 1.5] and grad["test_loss_mean"] == pytest.approx(1.05)
    assert grad["success_rate"] == pytest.approx(0.90)  # (95 + 85) / 200
    assert grad["success_ci95"] == pytest.approx(list(wilson_interval(180, 200)))
    reach_list = row["grad_vs_cmaes"]
    reach = {s["seed"]: s for s in reach_list}
    assert reach[0]["grad_rollouts_to_reach_cmaes"] == 160 and reach[0]["fraction_of_cmaes_rollouts"] == 0.1
    assert reach[1]["grad_rollouts_to_reach_cmaes"] is None  # 1.5 never reaches CMA-ES's 1.4
    diff = row["grad_minus_cmaes_test_loss"]
    assert diff["mean"] == pytest.approx(0.0)  # -0.1 and +0.1
    assert diff["ci95"][0] < 0 < diff["ci95"][1]
    text = format_study(study)
    assert "seed 0: 0.100" in text and "seed 1: not reached" in text
    assert "grad_clip" not in text and "grad_clip_vs_cmaes" not in row
    # The clipped gradient run, where there is one, is compared with CMA-ES the same way.
    for run, loss, curve in zip(runs, (0.65, 1.3), ([(0, 1.0), (320, 0.69)], [(0, 2.0), (96, 1.3)])):
        run["result"]["table"]["grad_clip"] = {"loss": loss, "success_rate": 0.9, "rollouts": 320}
        run["curves"]["grad_clip"] = [{"rollouts": r, "test_loss": v} for r, v in curve]
    row = summarize_study(runs, {"s": ("W",)}, n_test)["rows"][0]
    assert row["grad_vs_cmaes"] == reach_list
    clip = {s["seed"]: s for s in row["grad_clip_vs_cmaes"]}
    assert clip[0]["fraction_of_cmaes_rollouts"] == 0.2 and clip[1]["grad_rollouts_to_reach_cmaes"] == 96
    assert row["grad_clip_minus_cmaes_test_loss"]["mean"] == pytest.approx((-0.05 - 0.1) / 2)
    text = format_study({"rows": [row], "n_test": n_test})
    assert "grad_clip - CMA-ES held-out loss, paired by seed: -0.0750" in text and "seed 1: 0.060" in text


def test_study_curves_draw_each_methods_mean_over_seeds_where_their_validations_align():
    from jaxmobman.viz.plots import study_curves_figure

    table = [(1.0, 1.0, 320), (1.5, 1.0, 1600), (1.8, 1.0, 1600)]  # grad, CMA-ES, random
    runs = [
        _run(0, [(2.0, 1.0, 0), *table], grad_curve=[(0, 2.0), (320, 1.0)]),
        _run(1, [(4.0, 1.0, 0), *table], grad_curve=[(0, 4.0), (320, 1.0)]),
    ]
    runs[1]["curves"]["cmaes"] = [{"rollouts": 0, "test_loss": 4.0}, {"rollouts": 800, "test_loss": 3.5}]
    runs[0]["curves"]["cmaes"] = [{"rollouts": 0, "test_loss": 2.0}, {"rollouts": 640, "test_loss": 1.5}]
    fig = study_curves_figure(runs)
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    # Over the defaults' loss of each seed: 1 and 1 at the start, 0.5 and 0.25 after 320 rollouts.
    mean = lines["grad (mean of 2 seeds)"]
    assert list(mean.get_xdata()) == [0, 320] and np.allclose(mean.get_ydata(), [1.0, 0.375])
    # CMA-ES's seeds were validated at other rollouts: no mean is drawn, the name stays in the legend.
    assert "cmaes" in lines and len(lines["cmaes"].get_xdata()) == 0
    assert "cmaes (mean of 2 seeds)" not in lines


def test_gradient_spread_against_the_raw_gradients():
    rng = np.random.default_rng(1)
    grads = np.array([1.0, 0.5, 0.0]) + 0.3 * rng.normal(size=(40, 3))
    grads[7] = [0.0, 0.0, 100.0]  # one scenario carries most of the gradient, elsewhere
    spread = gradient_spread(grads, 8, (0.5,), draws=50)
    norms = np.linalg.norm(grads, axis=1)
    assert spread["top_share"]["1"] == pytest.approx(norms[7] ** 2 / np.sum(norms**2))
    assert spread["norm_quantiles"]["100"] == pytest.approx(norms[7])
    assert spread["norm_quantiles"]["50"] == pytest.approx(np.median(norms))
    mean, clip = spread["estimators"]["mean"], spread["estimators"]["clip 0.5"]
    assert mean["cosine_with_mean"] == pytest.approx(1.0)
    # The heavy scenario sets the mean's direction: a minibatch without it points elsewhere,
    # the clipped estimate does not depend on it.
    assert mean["minibatch_cosine"][0] < 0.5 < clip["minibatch_cosine"][1]
    assert clip["cosine_with_mean"] < 0.99
    whole = gradient_spread(grads, 40, (0.5,), draws=3)  # the minibatch is the whole set
    for e in whole["estimators"].values():
        assert e["minibatch_cosine"] == pytest.approx([1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="batch_size = 41"):
        gradient_spread(grads, 41)


def test_precision_gap_separates_scenarios_on_another_trajectory():
    g64 = np.ones((4, 2))
    g32 = g64 * np.array([1.0, 1.001, 1.0, 3.0])[:, None]
    losses64 = np.zeros(4)
    losses32 = np.array([0.0, 1e-7, 0.0, 0.5])  # scenario 3 switched elsewhere
    gap = precision_gap(losses32, g32, losses64, g64)
    assert gap["flipped"] == 1
    assert gap["relative_error_same_trajectory"][3] == pytest.approx(0.001)
    assert gap["relative_error_flipped"] == pytest.approx([2.0] * 4)
    assert gap["mean_gradient_relative_error"] == pytest.approx(0.50025)  # (1 + 1.001 + 1 + 3) / 4 - 1
    spread = gradient_spread(g32, 2, (0.5,), draws=2)
    text = format_spread({"spread": spread, "precision": gap})
    assert "1 of 4 scenarios on another trajectory" in text and "max 2" in text


def _experiment(script: str):
    """``experiments/<script>`` as a module (its ``main(argv)`` is run in this process)."""
    spec = importlib.util.spec_from_file_location(f"experiments_{script[:-3]}", ROOT / "experiments" / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _refusal(script: str, *flags: str, capsys) -> str:
    """The error ``experiments/<script>`` prints for ``flags``, after checking it exits with 2."""
    with pytest.raises(SystemExit) as info:
        _experiment(script).main(list(flags))
    err = capsys.readouterr().err
    assert info.value.code == 2, (flags, info.value.code, err[-2000:])
    return err


@pytest.mark.parametrize(
    "script, flags, expected",
    [
        ("tune_compare.py", ("--seeds", "a,b"), ("--seeds", "integers")),
        ("tune_compare.py", ("--sets", "W,gain_of_nothing"), ("fields of Gains",)),
        (
            "tune_compare.py",
            ("--clip-scenarios", "2"),
            ("--clip-scenarios = 2.0: expected 0 (off) or a quantile in (0, 1]",),
        ),
        (
            "tune_compare.py",
            ("--switch-correction", "-0.5"),
            ("--switch-correction = -0.5: expected 0 (off) or a quantile in (0, 1]",),
        ),
        ("tune_compare.py", ("--seeds", "0,1,0"), ("--seeds = (0, 1, 0): expected distinct integers >= 0",)),
        ("tune_compare.py", ("--iterations", "0"), ("--iterations = (0,): expected distinct integers >= 1",)),
        ("tune_compare.py", ("--sets", ";"), ("expected at least one parameter set",)),
        (
            "scenario_gradients.py",
            ("--quantiles", "0.5,2"),
            ("--quantiles = '0.5,2': expected comma-separated numbers in (0, 1]",),
        ),
        ("scenario_gradients.py", ("--n", "8", "--batch-size", "16"), ("--batch-size = 16: expected <= --n = 8",)),
        ("tune_controllers.py", ("--mujoco-iterations", "-1"), ("--mujoco-iterations = -1",)),
        ("tune_controllers.py", ("--mujoco-parameters", "W,nothing"), ("--mujoco-parameters",)),
        (
            "tune_controllers.py",
            ("--mujoco-w-saturation", "nan"),
            ("--mujoco-w-saturation = nan: expected a finite number >= 0",),
        ),
        ("tune_controllers.py", ("--seeds", "0,1,0"), ("--seeds = (0, 1, 0): expected distinct integers >= 0",)),
        ("tune_controllers.py", ("--seeds", "0,x"), ("--seeds = '0,x': expected comma-separated integers",)),
        ("tune_controllers.py", ("--seeds", "0,1", "--seed", "3"), ("expected either --seed or --seeds",)),
        ("tune_controllers.py", ("--seeds", "0,1", "--pareto"), ("expected a single --seed with --pareto",)),
    ],
)
def test_experiment_refuses_bad_flags(script, flags, expected, capsys):
    error = _refusal(script, *flags, capsys=capsys)
    for text in expected:
        assert text in error


def test_a_study_refuses_seeds_or_budgets_its_intervals_would_count_twice():
    check_study((0, 1), (10, 20), {"W": ("W",), "all": ("W", "K")})  # a study it runs
    for seeds, iterations, sets, message in (
        ((0, 0), (10,), None, "seeds = (0, 0): expected distinct integers >= 0"),
        ((-1,), (10,), None, "seeds = (-1,): expected distinct integers >= 0"),
        ((), (10,), None, "seeds = (): expected distinct integers >= 0, at least one"),
        ((0,), (10, 10), None, "iterations = (10, 10): expected distinct integers >= 1"),
        ((0,), (0,), None, "iterations = (0,): expected distinct integers >= 1"),
        ((0,), (10,), {}, "expected at least one parameter set"),
        ((0,), (10,), {"W": ()}, "parameter_sets['W'] = (): expected at least one field"),
        ((0,), (10,), {"W,K": ("W", "K"), "W_K": ("W", "K")}, "share the folder 'W_K'"),
    ):
        with pytest.raises(ValueError, match=re.escape(message)):
            run_study("unused", seeds=seeds, iterations=iterations, parameter_sets=sets)


@pytest.mark.slow  # about two minutes: every method's programs compiled at a tiny size
def test_study_runs_end_to_end_and_resumes(tmp_path):
    args = [sys.executable, str(ROOT / "experiments" / "tune_compare.py"), "--out", str(tmp_path), "--seeds", "0"]
    args += ["--iterations", "2", "--sets", "W,K,alpha_max", "--n-train", "8", "--n-val", "8", "--n-test", "16"]
    args += [
        "--horizon",
        "60",
        "--batch-size",
        "4",
        "--validate-every",
        "1",
        "--no-progress",
        "--clip-scenarios",
        "0.5",
        "--switch-correction",
        "0.9",
    ]
    # Two devices (the default suite's other commands run on one, tests/conftest.py): the minibatch
    # halves of the tuning run on a device each, compiled on a thread each.
    env = dict(os.environ, JAXMOBMAN_HOST_DEVICES="2")
    first = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    row = json.loads((tmp_path / "study.json").read_text())["rows"][0]
    assert {"grad_clip", "grad_switch"} <= set(row["methods"]) and "grad_switch_vs_cmaes" in row
    # The switch-corrected run spends three rollouts a scenario a step: counted, not hidden.
    assert row["methods"]["grad_switch"]["rollouts"] == [3 * r for r in row["methods"]["grad"]["rollouts"]]
    for name in ("study.json", "study_curves.png", "W_K_alpha_max/it2/seed0/held_out_curves.json"):
        assert (tmp_path / name).exists(), name
    before = (tmp_path / "study.json").read_text()
    again = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (tmp_path / "study.json").read_text() == before  # the finished runs are read back, not redone


@pytest.mark.slow  # compiles the scenario gradients in float32 and float64
def test_scenario_gradients_experiment_runs(tmp_path):
    args = [sys.executable, str(ROOT / "experiments" / "scenario_gradients.py"), "--out", str(tmp_path)]
    args += ["--n", "4", "--horizon", "60", "--batch-size", "2", "--parameters", "W,K", "--float64"]
    run = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["spread"]["n"] == 4 and set(report["spread"]["estimators"]) == {"mean", "clip 0.5", "clip 0.9"}
    assert report["precision"]["mean_gradient_relative_error"] < 1e-2
    assert (tmp_path / "scenario_gradients.png").exists() and "on another trajectory" in run.stdout


def test_paired_counts_and_the_controllers_table():
    paired = paired_difference(np.array([1, 1, 0, 0, 1]), np.array([1, 0, 1, 1, 1]))
    assert paired == {"only_defaults": 1, "only_tuned": 2, "both": 2}
    cell = {"n": 5, "success_rate": 0.6, "success_ci95": list(wilson_interval(3, 5))}
    entry = {
        f"{tier}_{label}": dict(cell, **({"loss": 1.0} if tier == "kinematic" else {}))
        for tier in ("kinematic", "mujoco")
        for label in ("defaults", "tuned")
    }
    entry.update(kinematic_paired=paired, mujoco_paired=paired)
    text = format_controllers({"n_test": 5, "n_mujoco": 5, "controllers": {"qp": entry}})
    assert "only defaults 1, only tuned 2" in text and "1.0000 -> 1.0000" in text
    assert "fine-tuned" not in text
    entry.update(
        mujoco_fine_tuned=dict(cell, success_rate=0.8, loss=0.5),
        mujoco_fine_paired={"only_defaults": 0, "only_tuned": 1, "both": 3},
        mujoco_fine_vs_tuned={"only_defaults": 2, "only_tuned": 3, "both": 1},
    )
    entry["mujoco_defaults"]["loss"] = 2.0
    text = format_controllers({"n_test": 5, "n_mujoco": 5, "controllers": {"qp": entry}})
    assert "fine-tuned on C MuJoCo    0.8000" in text and "2.0000 -> 0.5000" in text
    assert "only defaults 0, only fine-tuned 1" in text and "only kinematic-tuned 2, only fine-tuned 3" in text


def _controllers_result(seed, n, successes, losses, fine=False):
    """A :func:`tune_controllers` table of one controller from raw per-scenario successes
    (``{cell: bool array}``) and losses (``{cell: float}``)."""
    cells = ["kinematic_defaults", "kinematic_tuned", "mujoco_defaults", "mujoco_tuned"]
    cells += ["mujoco_fine_tuned"] if fine else []
    entry = {"parameters": ["W"]}
    for cell in cells:
        ok = np.asarray(successes[cell], bool)
        entry[cell] = {
            "n": ok.size,
            "success_rate": float(ok.mean()),
            "success_ci95": list(wilson_interval(int(ok.sum()), ok.size)),
            "collision_rate": float((~ok).mean()),
            "loss": losses[cell],
        }
    entry["kinematic_paired"] = paired_difference(successes["kinematic_defaults"], successes["kinematic_tuned"])
    entry["mujoco_paired"] = paired_difference(successes["mujoco_defaults"], successes["mujoco_tuned"])
    if fine:
        entry["mujoco_fine_paired"] = paired_difference(successes["mujoco_defaults"], successes["mujoco_fine_tuned"])
        entry["mujoco_fine_vs_tuned"] = paired_difference(successes["mujoco_tuned"], successes["mujoco_fine_tuned"])
    generator = {"horizon": 60, "layout": "corridor", "aggressiveness": 1.0, "n_obstacles": 8}
    return {"seed": seed, "n_test": n, "n_mujoco": len(successes["mujoco_defaults"]), "generator": generator,
            "iterations": 2, "mujoco_iterations": int(fine), "controllers": {"qp": entry}}  # fmt: skip


def test_pooling_controllers_over_seeds_matches_the_raw_scenarios():
    rng = np.random.default_rng(0)
    cells = ["kinematic_defaults", "kinematic_tuned", "mujoco_defaults", "mujoco_tuned", "mujoco_fine_tuned"]
    raw = [{c: rng.random(n) < 0.7 for c in cells} for n in (40, 60)]
    for seed in raw:  # the C MuJoCo cells are each seed's first 10 scenarios
        for c in cells[2:]:
            seed[c] = seed[c][:10]
    losses = [{c: float(rng.random()) for c in cells} for _ in raw]
    results = [_controllers_result(i, len(r["kinematic_defaults"]), r, x, fine=i == 0) for i, (r, x) in
               enumerate(zip(raw, losses))]  # fmt: skip
    pooled = pool_controllers(results)
    entry = pooled["controllers"]["qp"]
    assert pooled["seeds"] == [0, 1] and pooled["n_test"] == 100 and pooled["n_mujoco"] == 20
    for cell in cells[:4]:
        ok = np.concatenate([r[cell] for r in raw])
        assert entry[cell]["n"] == ok.size and entry[cell]["success_rate"] == ok.mean()
        assert entry[cell]["success_ci95"] == list(wilson_interval(int(ok.sum()), ok.size))
        assert math.isclose(entry[cell]["collision_rate"], (~ok).mean())
        assert entry[cell]["loss_per_seed"] == [x[cell] for x in losses]
        assert math.isclose(entry[cell]["loss"], np.mean([x[cell] for x in losses]))
    for tier in ("kinematic", "mujoco"):
        a = np.concatenate([r[f"{tier}_defaults"] for r in raw])
        b = np.concatenate([r[f"{tier}_tuned"] for r in raw])
        assert entry[f"{tier}_paired"] == paired_difference(a, b)
        change = [x[f"{tier}_tuned"] - x[f"{tier}_defaults"] for x in losses]
        half = stats.t.ppf(0.975, 1) * np.std(change, ddof=1) / math.sqrt(2)
        assert entry[f"{tier}_loss_change"]["per_seed"] == change
        assert np.allclose(entry[f"{tier}_loss_change"]["ci95"], [np.mean(change) - half, np.mean(change) + half])
    # the fine-tuned cell only one seed has is left out, not pooled from that seed alone
    assert "mujoco_fine_tuned" not in entry and "mujoco_fine_loss_change" not in entry
    both = pool_controllers([_controllers_result(i, len(r["kinematic_defaults"]), r, x, fine=True) for i, (r, x) in
                             enumerate(zip(raw, losses))])  # fmt: skip
    fine = both["controllers"]["qp"]
    assert fine["mujoco_fine_tuned"]["n"] == 20
    change = [x["mujoco_fine_tuned"] - x["mujoco_tuned"] for x in losses]  # fine-tuned against kinematic-tuned
    assert fine["mujoco_fine_vs_tuned_loss_change"]["per_seed"] == change
    assert fine["mujoco_fine_vs_tuned"] == paired_difference(*(np.concatenate([r[c] for r in raw]) for c in cells[3:]))
    text = format_controllers_seeds(both)
    assert "seeds 0, 1 pooled" in text and "fine-tuned on C MuJoCo" in text and "mujoco_fine" in text
    assert "100 kinematic scenarios over 2 seeds, the first 10 of each seed's on C MuJoCo" in text
    with pytest.raises(ValueError, match="expected at least one"):
        pool_controllers([])


@pytest.mark.slow  # about a minute and a half: one controller tuned on two seeds at a tiny size
def test_tune_controllers_over_seeds_pools_them(tmp_path):
    args = [sys.executable, str(ROOT / "experiments" / "tune_controllers.py"), "--out", str(tmp_path)]
    args += ["--controllers", "paper", "--iterations", "2", "--batch-size", "4", "--n-train", "8", "--n-val", "8"]
    args += ["--n-test", "16", "--n-mujoco", "8", "--horizon", "60", "--validate-every", "1", "--no-progress"]
    run = subprocess.run([*args, "--seeds", "3,5"], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    seeds = [json.loads((tmp_path / f"seed{s}" / "controllers.json").read_text()) for s in (3, 5)]
    assert [r["seed"] for r in seeds] == [3, 5]
    pooled = json.loads((tmp_path / "controllers_seeds.json").read_text())
    # The written pool counts every scenario of both seeds once (the pooling itself is checked
    # against the raw scenarios in test_pooling_controllers_over_seeds_matches_the_raw_scenarios).
    for key in ("kinematic_defaults", "kinematic_tuned"):
        entries = [r["controllers"]["paper"][key] for r in seeds]
        pool = pooled["controllers"]["paper"][key]
        assert pool["n"] == sum(e["n"] for e in entries) == 32
        successes = sum(round(e["success_rate"] * e["n"]) for e in entries)
        assert pool["success_rate"] == pytest.approx(successes / pool["n"])
    assert (tmp_path / "controllers_seeds.png").exists() and "paired by seed" in run.stdout


@pytest.mark.slow  # about three minutes: two controllers tuned and evaluated on both tiers at a tiny size
def test_tune_controllers_runs_end_to_end(tmp_path):
    args = [sys.executable, str(ROOT / "experiments" / "tune_controllers.py"), "--out", str(tmp_path)]
    args += ["--controllers", "paper,qp", "--iterations", "2", "--batch-size", "4", "--n-train", "8", "--n-val", "8"]
    args += ["--n-test", "16", "--n-mujoco", "8", "--horizon", "60", "--validate-every", "1", "--no-progress"]
    args += ["--mujoco-iterations", "1"]
    run = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    import json

    result = json.loads((tmp_path / "controllers.json").read_text())
    for name in ("paper", "qp"):
        entry = result["controllers"][name]
        assert entry["kinematic_defaults"]["n"] == 16 and entry["mujoco_tuned"]["n"] == 8
        assert entry["mujoco_fine_tuned"]["n"] == 8 and "loss" in entry["mujoco_defaults"]
        history = json.loads((tmp_path / name / "mujoco" / "history.json").read_text())
        assert history["tier"] == "mujoco" and history["config"]["method"] == "cmaes"
        # fine-tuning starts from the kinematic-tuned gains
        assert history["initial_gains"] == json.loads((tmp_path / name / "gains.json").read_text())
    assert "qp_task_weight" in result["controllers"]["qp"]["parameters"]
    assert (tmp_path / "controllers.png").exists()


def test_pareto_table_lists_every_point():
    point = {"unsafe_rate": 0.01, "unsafe_ci95": [0.005, 0.02], "min_clearance_p05": 0.3, "success_rate": 0.98}
    rows = [
        dict(point, label="defaults", speed_ratio=0.7),
        dict(point, label="w_speed=4", speed_ratio=0.8, w_speed=4.0),
    ]
    text = format_pareto({"n_test": 100, "points": {"paper": rows}})
    assert "w_speed=4" in text and "0.8000" in text and "[0.0050, 0.0200]" in text


@pytest.mark.slow  # about a minute: one controller tuned for two weightings at a tiny size
def test_pareto_fronts_run_end_to_end(tmp_path):
    import json

    args = [sys.executable, str(ROOT / "experiments" / "tune_controllers.py"), "--pareto", "--out", str(tmp_path)]
    args += ["--controllers", "paper", "--speed-weights", "0.25,4", "--iterations", "2", "--batch-size", "4"]
    args += ["--n-train", "8", "--n-val", "8", "--n-test", "16", "--horizon", "60", "--validate-every", "1"]
    run = subprocess.run([*args, "--no-progress"], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads((tmp_path / "pareto.json").read_text())
    assert [r["label"] for r in result["points"]["paper"]] == ["defaults", "w_speed=0.25", "w_speed=4"]
    assert (tmp_path / "pareto.png").exists()
    bad = subprocess.run([*args, "--speed-weights", "x"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "--speed-weights" in bad.stderr
