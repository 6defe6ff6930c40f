"""The optimisers: gradient (optax), smoothed gradient, CMA-ES, random search, one step each."""

from __future__ import annotations

import math
import warnings

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from jaxmobman.sim.scenario import Scenario
from jaxmobman.tune import checkpoint as tuning_checkpoint
from jaxmobman.tune.params import flatten_theta, tuned_numbers, unflatten_theta
from jaxmobman.tune.problem import SMOOTHING, corrected_loss_and_grad, split_loss_and_grad, split_population_loss


def cma_popsize(parameters: tuple[str, ...]) -> int:
    """CMA-ES's own default population, ``4 + 3 ln n``, for the ``n`` numbers of ``parameters``."""
    return 4 + int(3 * math.log(tuned_numbers(parameters)))


def _minibatch(train: Scenario, rng: np.random.Generator, size: int) -> Scenario:
    index = np.sort(rng.choice(train.batch_size, size=size, replace=False))
    return train[jnp.asarray(index)]


def grad_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.1 * config.learning_rate,
        peak_value=config.learning_rate,
        warmup_steps=max(1, config.iterations // 10),
        decay_steps=config.iterations,
        end_value=0.05 * config.learning_rate,
    )
    optimizer = optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(schedule))
    tuning_checkpoint.restore(loop, {"theta": theta, "best_theta": theta, "opt_state": optimizer.init(theta)})
    theta = loop.get("theta", theta)
    opt_state = loop.get("opt_state") or optimizer.init(theta)

    loop.setdefault("step_scale", 1.0)
    loop.setdefault("best_theta", theta)

    @jax.jit
    def apply(theta, opt_state, grad, scale):
        updates, opt_state = optimizer.update(grad, opt_state, theta)
        return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, updates)), opt_state

    def backtrack(improved: bool) -> None:
        # Keep the best gains; past a worse validation, resume from them with Adam restarted and
        # half the step (config.backtrack).
        if improved:
            loop["best_theta"] = loop["theta"]
        elif config.backtrack:
            loop.update(theta=loop["best_theta"], opt_state=optimizer.init(loop["best_theta"]))
            loop["step_scale"] *= 0.5

    for it in range(loop["it"] + 1, config.iterations + 1):
        batch = _minibatch(train, rng, config.batch_size)
        if config.switch_correction:  # two more forward rollouts of every scenario (3 in all)
            loss, grad = corrected_loss_and_grad(config, problem, robot, base, theta, batch, rng)
            state["rollouts"] += 3 * config.batch_size
        else:
            loss, grad = split_loss_and_grad(problem, robot, base, theta, batch, config.splits, config.clip_scenarios)
            state["rollouts"] += config.batch_size
        finite = bool(jnp.isfinite(loss)) and all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grad))
        if finite:
            theta, opt_state = apply(theta, opt_state, grad, loop["step_scale"])
        else:
            history["skipped_steps"] += 1
            warnings.warn(f"tuning step {it}: non-finite loss or gradient; step skipped", RuntimeWarning, stacklevel=2)
        _tick(bar, loss)
        if _validates(config, it):
            loop.update(theta=theta, opt_state=opt_state)
            stop = validate(it, theta, float(loss), adjust=backtrack)
            theta, opt_state = loop["theta"], loop["opt_state"]
            if stop:
                return True
    return False


def _tick(bar, loss) -> None:
    """One step on the progress bar (None: no bar), showing ``loss``."""
    if bar is not None:
        bar.set_postfix_str(f"loss {float(loss):.4g}")
        bar.update(1)


def _validates(config, it: int) -> bool:
    """Whether step ``it`` of a run of ``config`` validates (every ``validate_every``, and the last)."""
    return it % config.validate_every == 0 or it == config.iterations


def _evaluate_population(config, problem, robot, base, template, xs, train, rng, state) -> np.ndarray:
    """The losses of the candidates ``xs`` (flat parameters) on a fresh minibatch of ``train``,
    their rollouts counted in ``state``; a non-finite loss counts as 1e12."""
    batch = _minibatch(train, rng, config.batch_size)
    state["rollouts"] += config.batch_size * len(xs)
    thetas = [unflatten_theta(x, template, config.parameters) for x in xs]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *thetas)
    losses = np.asarray(split_population_loss(problem, robot, base, stacked, batch, config.splits), np.float64)
    return np.where(np.isfinite(losses), losses, 1e12)


def cmaes_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
    import cma

    es = loop.get("es")
    generations = loop.setdefault("cmaes_losses", [])  # each generation's losses: the state, replayable
    if es is None:
        # cma draws from NumPy's global generator, which its seed option seeds here: replaying the
        # recorded generations' losses rebuilds the state (and that generator's) exactly.
        options = {"popsize": config.popsize, "seed": config.seed + 1, "verbose": -9, "maxiter": 10**9}
        es = cma.CMAEvolutionStrategy(flatten_theta(theta, config.parameters), config.sigma0, options)
        for losses in generations:
            es.tell(es.ask(), list(losses))
        saved_mean = loop.get("cmaes_mean")
        if saved_mean is not None and np.asarray(es.mean).tolist() != saved_mean:
            raise tuning_checkpoint.CheckpointError(
                f"--resume: replaying {len(generations)} CMA-ES generations did not give the saved mean "
                "(another cma version?); rerun without --resume to start over"
            )
    for it in range(loop["it"] + 1, config.iterations + 1):
        xs = es.ask()
        losses = _evaluate_population(config, problem, robot, base, theta, xs, train, rng, state)
        es.tell(xs, losses.tolist())
        generations.append(losses.tolist())
        mean = unflatten_theta(np.asarray(es.mean), theta, config.parameters)
        _tick(bar, np.min(losses))
        if _validates(config, it):
            loop.update(es=es, cmaes_mean=np.asarray(es.mean).tolist())
            if validate(it, mean, float(np.mean(losses))):
                return True
    return False


def random_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
    x0 = flatten_theta(theta, config.parameters)
    tuning_checkpoint.restore(loop, {"best_x": x0})
    best_x, best_loss = loop.get("best_x", x0), loop.get("best_loss", math.inf)
    for it in range(loop["it"] + 1, config.iterations + 1):
        xs = [x0 + rng.uniform(-1, 1, x0.shape) * 3.0 * config.sigma0 for _ in range(config.popsize)]
        losses = _evaluate_population(config, problem, robot, base, theta, xs, train, rng, state)
        i = int(np.argmin(losses))
        if losses[i] < best_loss:  # best on its own minibatch; the validation decides what is kept
            best_x, best_loss = xs[i], float(losses[i])
        _tick(bar, best_loss)
        if _validates(config, it):
            loop.update(best_x=best_x, best_loss=best_loss)
            if validate(it, unflatten_theta(best_x, theta, config.parameters), float(np.mean(losses))):
                return True
    return False


def smoothed_gradient(plus: np.ndarray, minus: np.ndarray, eps: np.ndarray, sigma: float) -> np.ndarray:
    """The antithetic randomised-smoothing estimate of the gradient of ``E L(x + sigma eps)`` from
    the losses at ``x + sigma eps_k`` (``plus``) and ``x - sigma eps_k`` (``minus``), ``eps`` (K, n)."""
    return ((np.asarray(plus) - np.asarray(minus))[:, None] * eps).sum(axis=0) / (2 * sigma * len(eps))


def smoothed_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
    r"""Adam on a randomised-smoothing gradient of the exact loss, which sees the arbitration's
    switches (the loss is evaluated, never differentiated, so nothing explodes):

    .. math:: g = \frac{1}{2\sigma K}\sum_{k=1}^{K} \big(L(\theta + \sigma\epsilon_k)
              - L(\theta - \sigma\epsilon_k)\big)\,\epsilon_k,\qquad \epsilon_k \sim N(0, I),

    the gradient of :math:`E_\epsilon L(\theta + \sigma\epsilon)` with :math:`\sigma` =
    :data:`SMOOTHING`; variance reduced by antithetic pairs and by scoring every candidate on the
    same minibatch. ``popsize`` candidates (``popsize // 2`` pairs, at least one) per step."""
    optimizer = optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(config.learning_rate))
    x0 = flatten_theta(theta, config.parameters)
    tuning_checkpoint.restore(loop, {"x": x0, "opt_state": optimizer.init(jnp.asarray(x0, jnp.float32))})
    x = loop.get("x", x0)
    opt_state = loop.get("opt_state") or optimizer.init(jnp.asarray(x, jnp.float32))
    pairs = max(1, config.popsize // 2)
    for it in range(loop["it"] + 1, config.iterations + 1):
        eps = rng.normal(size=(pairs, x.size))
        xs = [x + SMOOTHING * e for e in eps] + [x - SMOOTHING * e for e in eps]
        losses = _evaluate_population(config, problem, robot, base, theta, xs, train, rng, state)
        grad = smoothed_gradient(losses[:pairs], losses[pairs:], eps, SMOOTHING)
        updates, opt_state = optimizer.update(jnp.asarray(grad, jnp.float32), opt_state)
        x = x + np.asarray(updates, np.float64)
        _tick(bar, np.mean(losses))
        if _validates(config, it):
            loop.update(x=x, opt_state=opt_state)
            if validate(it, unflatten_theta(x, theta, config.parameters), float(np.mean(losses))):
                return True
    return False
