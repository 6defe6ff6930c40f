"""Study: tuning methods compared on the same problem."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from jaxmobman.tune.methods import cma_popsize
from jaxmobman.tune.params import DEFAULT_PARAMETERS
from jaxmobman.tune.problem import Problem
from jaxmobman.tune.runner import TuneConfig, held_out, tune, write_record


def compare_methods(
    out: str | Path,
    iterations: int = 120,
    batch_size: int = 32,
    popsize: int | None = 8,
    budget_ratio: float = 5.0,
    n_train: int = 512,
    n_val: int = 256,
    n_test: int = 2048,
    horizon: int = 2000,
    seed: int = 0,
    validate_every: int = 10,
    progress: bool = True,
    log: Callable[[str], None] = print,
    parameters: tuple[str, ...] = DEFAULT_PARAMETERS,
    problem: Problem | None = None,
    clip_scenarios: float = 0.0,
    switch_correction: float = 0.0,
) -> dict:
    """Gradient tuning against CMA-ES and random search on the same sets, held-out evaluation.

    The gradient run takes ``iterations`` steps of ``batch_size``; the gradient-free methods get
    ``budget_ratio`` times its rollouts, in generations of ``popsize`` candidates (None: CMA-ES's
    own default for the number of tuned scalars, ``4 + 3 ln n``). Each method's files go to
    ``out/<method>/``; writes ``out/results.json`` (the held-out table, and how many rollouts the
    gradient run needed to reach CMA-ES's best validation loss) and ``out/tuning_curves.png``.
    ``clip_scenarios`` > 0 adds ``grad_clip``: the gradient run with its scenarios' gradients
    clipped at that quantile (``TuneConfig.clip_scenarios``), on the same budget; ``switch_correction``
    > 0 adds ``grad_switch``: the gradient run with the switch correction at that quantile
    (``TuneConfig.switch_correction``), on the same steps (so with 3x the gradient's rollouts).
    Returns the results, with each method's history under ``histories``.
    """
    from jaxmobman.viz.plots import tuning_curves_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    problem = Problem() if problem is None else problem
    if popsize is None:
        popsize = cma_popsize(parameters)
    grad_rollouts = iterations * batch_size
    generations = max(1, round(budget_ratio * grad_rollouts / (batch_size * popsize)))
    common = dict(batch_size=batch_size, n_train=n_train, n_val=n_val, horizon=horizon, seed=seed, popsize=popsize)
    common["parameters"] = tuple(parameters)
    every = max(1, validate_every // 2)
    configs = {"grad": TuneConfig(method="grad", iterations=iterations, validate_every=validate_every, **common)}
    if clip_scenarios:
        configs["grad_clip"] = dataclasses.replace(configs["grad"], clip_scenarios=clip_scenarios)
    if switch_correction:
        configs["grad_switch"] = dataclasses.replace(configs["grad"], switch_correction=switch_correction)
    configs |= {
        "cmaes": TuneConfig(method="cmaes", iterations=generations, validate_every=every, **common),
        "random": TuneConfig(method="random", iterations=generations, validate_every=every, **common),
        # The smoothed gradient (forward rollouts only) gets the gradient-free methods' budget.
        "smoothed": TuneConfig(method="smoothed", iterations=generations, validate_every=every, **common),
    }
    histories, held = {}, {}
    for name, config in configs.items():
        log(f"== {name}: {config.iterations} iterations")
        histories[name] = tune(config, out / name, problem=problem, progress=progress, log=log, resume=True)
        held[name] = held_out(config, out / name, problem=problem, n_test=n_test)

    keys = ("success_rate", "success_ci95", "collision_rate", "tracking_rmse_mean", "speed_ratio_mean", "loss")
    table = {"defaults": {"rollouts": 0, **{k: held["grad"]["defaults"][k] for k in keys}}}
    for name in configs:
        table[name] = {"rollouts": histories[name]["rollouts"], **{k: held[name]["tuned"][k] for k in keys}}
    target = min(r["val_loss"] for r in histories["cmaes"]["records"])
    reached = [r["rollouts"] for r in histories["grad"]["records"] if r["val_loss"] <= target]
    cmaes_total = histories["cmaes"]["rollouts"]
    results = {
        "table": table,
        "n_test": n_test,
        "horizon": horizon,
        "comparison": {
            "cmaes_best_val_loss": target,
            "grad_best_val_loss": min(r["val_loss"] for r in histories["grad"]["records"]),
            "grad_rollouts_to_reach_it": reached[0] if reached else None,
            "cmaes_rollouts": cmaes_total,
            "fraction_of_cmaes_rollouts": (reached[0] / cmaes_total) if reached else None,
            "grad_held_out_loss_at_most_cmaes": table["grad"]["loss"] <= table["cmaes"]["loss"],
            "grad_rollouts_over_cmaes_rollouts": histories["grad"]["rollouts"] / cmaes_total,
        },
    }
    write_record(out / "results.json", results)
    tuning_curves_figure(histories, out / "tuning_curves.png")
    return {**results, "histories": histories}


def format_comparison(results: dict) -> str:
    """The held-out table of :func:`compare_methods` as text."""
    lines = [f"held-out set: {results['n_test']} scenarios x {results['horizon']} steps"]
    lines.append(
        f"{'gains':<10}{'rollouts':>10}{'success [95% CI]':>28}{'collision':>11}{'RMSE mm':>9}{'speed':>7}{'loss':>8}"
    )
    for name, row in results["table"].items():
        lo, hi = row["success_ci95"]
        lines.append(
            f"{name:<10}{row['rollouts']:>10,}{row['success_rate']:>10.4f} [{lo:.4f}, {hi:.4f}]"
            f"{row['collision_rate']:>11.4f}{1000 * row['tracking_rmse_mean']:>9.2f}"
            f"{row['speed_ratio_mean']:>7.3f}{row['loss']:>8.4f}"
        )
    c = results["comparison"]
    if c["grad_rollouts_to_reach_it"] is not None:
        lines.append(
            f"gradient tuning reached CMA-ES's best validation loss ({c['cmaes_best_val_loss']:.4f}) after "
            f"{c['grad_rollouts_to_reach_it']:,} rollouts, {c['fraction_of_cmaes_rollouts']:.3f} of CMA-ES's "
            f"{c['cmaes_rollouts']:,}"
        )
    else:
        lines.append(
            f"gradient tuning did not reach CMA-ES's best validation loss {c['cmaes_best_val_loss']:.4f} "
            f"(its best: {c['grad_best_val_loss']:.4f})"
        )
    t = results["table"]
    lines.append(
        f"held-out loss: grad {t['grad']['loss']:.4f} with {t['grad']['rollouts']:,} rollouts, "
        f"CMA-ES {t['cmaes']['loss']:.4f} with {t['cmaes']['rollouts']:,}"
    )
    return "\n".join(lines)
