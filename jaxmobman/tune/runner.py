"""The tuning run: configuration, checkpointed loop, held-out evaluation."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.flatten_util
import numpy as np

from jaxmobman.controllers import controller_record
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.runtime.files import set_aside_earlier, write_json
from jaxmobman.sim.scenario import GeneratorConfig, Scenario, random_scenarios
from jaxmobman.tune import checkpoint as tuning_checkpoint
from jaxmobman.tune.config import N_TEST, TuneConfig
from jaxmobman.tune.loss import LossConfig
from jaxmobman.tune.methods import cmaes_steps, grad_steps, random_steps, smoothed_steps
from jaxmobman.tune.params import gains_to_theta, theta_to_gains, tuned_numbers
from jaxmobman.tune.problem import GRADIENT_METHODS, NOT_DIFFERENTIABLE, Problem, evaluate

# --------------------------------------------------------------------------------------------------
# The tuning loop
# --------------------------------------------------------------------------------------------------


def consecutive_sets(
    seed: int, sizes: tuple[int, ...], generator: GeneratorConfig, robot: Robot, start: int = 0
) -> tuple[Scenario, ...]:
    """Sets of ``sizes`` scenarios from consecutive index ranges of ``seed``'s scenario stream,
    the first from index ``start``."""
    key, sets = jax.random.key(seed), []
    for n in sizes:
        sets.append(random_scenarios(key, n, generator, robot, start=start))
        start += n
    return tuple(sets)


def scenario_sets(config: TuneConfig, robot: Robot, generator: GeneratorConfig | None = None):
    """Training and validation sets: disjoint index ranges of the scenario stream of ``seed``."""
    generator = generator or GeneratorConfig(horizon=config.horizon)
    return consecutive_sets(config.seed, (config.n_train, config.n_val), generator, robot)


def held_out_set(seed: int, n_train: int, n_val: int, n_test: int, generator: GeneratorConfig, robot: Robot):
    """The held-out set: the ``n_test`` scenarios of ``seed``'s stream after the training and
    validation sets."""
    return consecutive_sets(seed, (n_test,), generator, robot, start=n_train + n_val)[0]


#: The files a tuning run writes in its folder (a new run keeps an earlier run's in ``earlier/``).
TUNING_OUTPUTS = (
    tuning_checkpoint.CHECKPOINT,
    tuning_checkpoint.LEGACY_CHECKPOINT,
    "gains.json",
    "history.json",
    "summary.json",
    "summary_defaults.json",
)
#: Parts of a method's loop state that the checkpoint does not store: they are rebuilt on resume
#: (the CMA-ES object, by replaying its generations' losses).
REBUILT_LOOP_PARTS = ("es",)


def tune(
    config: TuneConfig,
    out: str | Path,
    robot: Robot | None = None,
    base: Gains | None = None,
    problem: Problem | None = None,
    train: Scenario | None = None,
    val: Scenario | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    resume: bool = False,
) -> dict:
    """Tune the gains; write ``out/gains.json`` (best so far) and ``out/history.json`` as it goes.

    The best gains are those of the lowest validation loss (exact rollouts, surrogate loss); the
    exact metrics of each validation are in the history. At every validation the whole state of
    the run (parameters, optimiser state, CMA-ES losses, random generator, history) is written
    atomically to ``out/checkpoint.npz``, as data (:mod:`jaxmobman.tune.checkpoint`; no pickle);
    ``resume=True`` continues from it, so an interrupted run ends as if it had not been
    interrupted. Without ``resume``, an earlier run's files in ``out`` are moved to
    ``out/earlier/<time>/`` (said in ``log``), never overwritten. Returns the final history record.
    """
    robot = Robot() if robot is None else robot
    base = Gains() if base is None else base
    problem = Problem() if problem is None else problem
    if config.method in GRADIENT_METHODS and problem.gradient_mode is None:
        raise ValueError(
            f"--method {config.method} differentiates the rollout and the {problem.tier} tier is not "
            f"differentiable: {NOT_DIFFERENTIABLE}"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / tuning_checkpoint.CHECKPOINT
    resumed = None  # read and checked before any work
    if not resume:
        set_aside_earlier(out, TUNING_OUTPUTS, log)
    else:
        tuning_checkpoint.refuse_legacy(out)
        if checkpoint.exists() or checkpoint.is_symlink():
            resumed = read_checkpoint(checkpoint, config, problem)
    if train is None or val is None:
        train, val = scenario_sets(config, robot)
    theta = gains_to_theta(base, config.parameters)
    most = problem.plant.capabilities.max_tangent_batch
    if config.method in GRADIENT_METHODS and problem.gradient_mode == "forward" and most is not None:
        numbers = tuned_numbers(config.parameters)
        per_call = config.batch_size // config.splits * numbers
        if per_call > most:
            fits = max(1, most // numbers) * config.splits
            raise ValueError(
                f"--batch-size {config.batch_size} with {numbers} tuned numbers on the {problem.tier} tier: each "
                f"forward-mode gradient call would take {per_call} scenario-tangent pairs, above the {most} it is "
                f"run with (its capabilities' max_tangent_batch); use --batch-size {fits} or fewer --parameters"
            )
    rng = np.random.default_rng(config.seed)
    history: dict[str, Any] = {
        "config": config.to_dict(),
        "loss_config": dataclasses.asdict(problem.loss),
        "controller": controller_record(problem.exact_controller),
        "tier": problem.tier,
        "initial_gains": base.to_dict(),
        "records": [],
        "best": None,
        "skipped_steps": 0,
        "status": "running",
    }
    state = {"rollouts": 0, "best_loss": math.inf, "stale": 0, "elapsed": 0.0, "t0": time.perf_counter()}
    loop: dict[str, Any] = {"it": 0}  # the method's own state, filled in by its loop
    if resumed is not None:
        rng, history, loop, saved_state = resumed
        state.update(saved_state, t0=time.perf_counter())
        log(f"resuming {config.method} tuning at iteration {loop['it']} of {config.iterations}")
    meta = {"config": config.to_dict(), "loss_config": dataclasses.asdict(problem.loss), "tier": problem.tier}

    def validate(iteration: int, theta_now: dict, train_loss: float | None, adjust=None) -> bool:
        """Validate ``theta_now``, record it and checkpoint the run; ``adjust(improved)`` may
        change the loop's state first (so a resumed run continues from what was saved)."""
        gains = theta_to_gains(base, theta_now)
        summary = evaluate(problem, robot, gains, val)
        record = {
            "iteration": iteration,
            "rollouts": state["rollouts"],
            "wall_s": state["elapsed"] + time.perf_counter() - state["t0"],
            "train_loss": train_loss,
            "val_loss": summary["loss"],
            "val_success_rate": summary["success_rate"],
            "val_success_ci95": summary["success_ci95"],
            "val_collision_rate": summary["collision_rate"],
            "val_tracking_rmse_mean": summary["tracking_rmse_mean"],
            "val_speed_ratio_mean": summary["speed_ratio_mean"],
            "gains": gains.to_dict(),  # every field (a tuned parent moves its untuned thresholds)
        }
        history["records"].append(record)
        improved = math.isfinite(summary["loss"]) and summary["loss"] < state["best_loss"]
        if improved:
            state["best_loss"] = summary["loss"]
            state["stale"] = 0
            history["best"] = record
            write_gains(out / "gains.json", gains)
        else:
            state["stale"] += 1
        if adjust is not None:
            adjust(improved)
        write_record(out / "history.json", history)
        loop["it"] = iteration
        save_checkpoint()
        return config.patience > 0 and state["stale"] >= config.patience

    def save_checkpoint() -> None:
        saved_state = dict(state, elapsed=state["elapsed"] + time.perf_counter() - state["t0"])
        saved_state.pop("t0")
        snapshot = {**meta, "rng": tuning_checkpoint.generator_state(rng), "history": history, "state": saved_state}
        tuning_checkpoint.save(checkpoint, snapshot, {k: v for k, v in loop.items() if k not in REBUILT_LOOP_PARTS})

    if history["status"] in ("done", "stopped early"):
        return history
    if loop["it"] == 0:
        validate(0, theta, None)
    bar = progress_bar(config.iterations, progress, config.method)
    if bar is not None:
        bar.update(loop["it"])
    step = {"grad": grad_steps, "smoothed": smoothed_steps, "cmaes": cmaes_steps, "random": random_steps}
    step = step[config.method]
    stopped_early = step(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop)
    if bar is not None:
        bar.close()
    history["status"] = "stopped early" if stopped_early else "done"
    history["rollouts"] = state["rollouts"]
    write_record(out / "history.json", history)
    save_checkpoint()
    return history


def read_checkpoint(checkpoint: Path, config: TuneConfig, problem: Problem) -> tuple:
    """``(rng, history, loop, state)`` of a checkpoint of this very run, checked.

    Raises:
      ValueError: the checkpoint is of another configuration.
      tuning_checkpoint.CheckpointError: it is not a complete checkpoint (named, with why).
    """
    saved, loop = tuning_checkpoint.load(checkpoint)
    same_config = _same_settings(saved.get("config", {}), config.to_dict(), TuneConfig().to_dict())
    same_loss = _same_settings(
        saved.get("loss_config", {}), dataclasses.asdict(problem.loss), dataclasses.asdict(LossConfig())
    )
    same_tier = saved.get("tier", "kinematic") == problem.tier
    if not (same_config and same_loss and same_tier):
        raise ValueError(
            f"--resume: {checkpoint} belongs to a tuning run with another configuration; "
            "rerun without --resume to start over (the earlier run is then kept in earlier/)"
        )
    rng = tuning_checkpoint.generator_from_state(saved.get("rng"), str(checkpoint))
    history, state = saved.get("history"), saved.get("state")
    numbers = {"rollouts", "best_loss", "stale", "elapsed"}
    problems = [
        (not isinstance(history, dict) or not isinstance(history.get("records"), list), "history"),
        (type(loop.get("it")) is not int or not 0 <= loop["it"] <= config.iterations, "loop.it"),
        (
            not isinstance(state, dict)
            or set(state) != numbers
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in state.values()),
            "state",
        ),
    ]
    bad = [name for wrong, name in problems if wrong]
    if bad:
        raise tuning_checkpoint.CheckpointError(f"{checkpoint}: not a complete tuning checkpoint (bad {bad[0]})")
    return rng, history, loop, state


def _same_settings(saved: dict, now: dict, defaults: dict) -> bool:
    """Whether a checkpoint's settings are the run's: a setting the checkpoint lacks (added to
    the code since) counts as its default value, so such runs still resume. Compared as JSON (the
    checkpoint's form: tuples are lists there)."""
    import json

    now, defaults = json.loads(json.dumps(now)), json.loads(json.dumps(defaults))
    if not isinstance(saved, dict):
        return False
    return all(saved.get(k, defaults.get(k)) == now.get(k, defaults.get(k)) for k in set(saved) | set(now))


def held_out(
    config: TuneConfig,
    out: str | Path,
    robot: Robot | None = None,
    base: Gains | None = None,
    problem: Problem | None = None,
    n_test: int = N_TEST,
) -> dict:
    """Evaluate ``out/gains.json`` and the starting gains on a held-out set (exact metrics, on
    ``problem``'s tier).

    The held-out scenarios are the next ``n_test`` of the seed's stream after the training and
    validation sets. Writes ``out/summary.json`` (tuned) and ``out/summary_defaults.json``.
    """
    robot = Robot() if robot is None else robot
    base = Gains() if base is None else base
    problem = Problem() if problem is None else problem
    out = Path(out)
    generator = GeneratorConfig(horizon=config.horizon)
    test = held_out_set(config.seed, config.n_train, config.n_val, n_test, generator, robot)
    tuned = Gains.load(out / "gains.json")
    results = {}
    for name, gains, file in (("defaults", base, "summary_defaults.json"), ("tuned", tuned, "summary.json")):
        summary = evaluate(problem, robot, gains, test)
        summary.update(
            seed=config.seed,
            tier=problem.tier,
            controller=controller_record(problem.exact_controller),
            horizon=config.horizon,
            gains=gains.to_dict(),
            n_test=n_test,
        )
        write_record(out / file, summary)
        results[name] = summary
    return results


def write_gains(path: Path, gains: Gains) -> None:
    data = gains.to_dict()
    if not all(np.all(np.isfinite(np.asarray(v))) for v in data.values()):
        raise FloatingPointError(f"refusing to write non-finite gains to {path}: {data}")
    write_record(path, data)


def write_record(path: Path, data: Any) -> None:
    write_json(path, data, indent=1)


def progress_bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="it", desc=f"tune {desc}", dynamic_ncols=True)
