"""A tuning problem: losses and gradients over scenario batches, split over devices."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from jaxmobman.controllers import constraint_names
from jaxmobman.controllers.paper import PaperController
from jaxmobman.core.fences import cotangent_fences
from jaxmobman.eval.metrics import Metrics, scenario_metrics, summarize
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.plants import KinematicPlant
from jaxmobman.runtime import programs
from jaxmobman.sim.batching import compile_on_devices, map_chunks, plant_chunking
from jaxmobman.sim.rollout import traced_rollout
from jaxmobman.sim.scenario import GeneratorConfig, Scenario, random_scenarios
from jaxmobman.tune.loss import LossConfig, scenario_loss
from jaxmobman.tune.params import GAIN_FIELDS, flatten_theta, gains_to_theta, theta_to_gains, unflatten_theta

#: The methods that differentiate the rollout (the others only evaluate the loss).
GRADIENT_METHODS = ("grad",)
#: Radius (on theta) of the Gaussian smoothing of ``method="smoothed"``.
SMOOTHING = 0.1


def all_parameters(problem: Problem | None = None, robot: Robot | None = None) -> tuple[str, ...]:
    """Every continuous gain the tuning loss of ``problem``'s controller depends on, in the order
    of :class:`~jaxmobman.model.gains.Gains`.

    Found, for any controller, by tracing the loss of a short rollout as a function of every
    gain's theta and removing the dead code: a gain whose theta is left unused is one the
    controller does not read (``qp_task_weight`` for the paper's controller, say).
    """
    from jax._src.interpreters import partial_eval

    problem = Problem() if problem is None else problem
    robot = Robot() if robot is None else robot
    base = Gains()
    scenario = random_scenarios(jax.random.key(0), 1, GeneratorConfig(horizon=4), robot)[0]

    def loss(theta):
        gains = theta_to_gains(base, theta)
        return scenario_loss(
            traced_rollout(problem.plant, problem.exact_controller, robot, gains, scenario), problem.loss, robot
        )

    theta = gains_to_theta(base, GAIN_FIELDS)
    closed = jax.make_jaxpr(loss)(theta)
    _, used = partial_eval.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
    leaves, _ = jax.tree_util.tree_flatten_with_path(theta)
    read = {path[0].key for (path, _), u in zip(leaves, used) if u}
    return tuple(name for name in GAIN_FIELDS if name in read)


# --------------------------------------------------------------------------------------------------
# Loss over a batch, its gradient, and the exact validation
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Problem:
    """What the loss of a gain vector depends on besides the scenarios (static, hashable)."""

    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    plant: Any = dataclasses.field(default_factory=KinematicPlant)  # any plant; see "Tiers" above
    priority: tuple[int, ...] | None = PaperController.priority
    checkpoint: bool = True
    exact: Any = None  # the controller tuned (any jaxmobman.controllers.Controller); None: PaperController(priority)
    #: In reverse mode, compute the cotangents of the pseudo-inverse's entries once
    #: (:func:`jaxmobman.core.fences.cotangent_fence`): the same gradient to rounding, about a fifth
    #: faster on XLA's CPU backend (the *Performance* guide); False for the program without them.
    fence_cotangents: bool = True

    def __post_init__(self):
        # Filled in, so Problem() and Problem(exact=PaperController()) are equal and share their
        # compiled programs.
        if self.exact is None:
            object.__setattr__(self, "exact", PaperController(self.priority))

    @property
    def tier(self) -> str:
        """The plant's tier name (``"kinematic"``, ``"mjx"``, ``"mujoco"``)."""
        return self.plant.name

    @property
    def gradient_mode(self) -> str | None:
        """``"reverse"`` or ``"forward"``: how :func:`loss_and_grad` differentiates this tier's
        rollouts; None where they cannot be differentiated (C MuJoCo): the plant's capability."""
        return self.plant.capabilities.gradient_mode

    def chunking(self, chunk_size: int = 256) -> tuple[int, list | None]:
        """``(chunk size, devices)`` of this plant's evaluations (:func:`~jaxmobman.sim.batching.plant_chunking`)."""
        return plant_chunking(self.plant, chunk_size)

    @property
    def exact_controller(self):
        """The controller whose gains are tuned and validated (exact arbitration)."""
        return self.exact

    @property
    def controller(self):
        """The controller differentiated: the exact one, with the straight-through relaxation of
        the arbitration (``loss.switch_temperature``) when it is the paper's."""
        exact = self.exact_controller
        if isinstance(exact, PaperController) and self.loss.switch_temperature is not None:
            return dataclasses.replace(exact, switch_temperature=self.loss.switch_temperature)
        return exact


def scenario_losses(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, per_scenario: bool = False
) -> jax.Array:
    """Surrogate losses (N,) of the scenarios under gains ``exp(theta)``; with ``per_scenario``,
    every leaf of ``theta`` has a leading scenario axis (each scenario its own gains, so that
    reverse mode gives each scenario's gradient: :func:`loss_and_scenario_grads`)."""

    def one(th, sc):
        gains = theta_to_gains(base, th)
        return scenario_loss(
            traced_rollout(problem.plant, problem.controller, robot, gains, sc, problem.checkpoint), problem.loss, robot
        )

    # The fences' gate: the same for every scenario and known only when the program runs.
    fences = (
        cotangent_fences(jnp.all(jnp.isfinite(jax.flatten_util.ravel_pytree(theta)[0])))
        if problem.fence_cotangents
        else contextlib.nullcontext()
    )
    with fences:
        return jax.vmap(one, in_axes=(0 if per_scenario else None, 0))(theta, scenarios)


def batch_loss(problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario) -> jax.Array:
    """Mean surrogate loss of gains ``exp(theta)`` over a batch of scenarios."""
    return jnp.mean(scenario_losses(problem, robot, base, theta, scenarios))


def _require_gradient(problem: Problem) -> str:
    mode = problem.gradient_mode
    if mode is None:
        raise ValueError(f"the {problem.tier} tier is not differentiable: {NOT_DIFFERENTIABLE}")
    return mode


@functools.partial(jax.jit, static_argnums=0)
def loss_and_grad(problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario):
    """``(loss, d loss / d theta)`` of a batch (jitted; compiles once per batch shape), in the
    tier's :attr:`Problem.gradient_mode`: reverse mode, or forward mode with one tangent per
    tuned number (the tangents batched)."""
    if _require_gradient(problem) == "reverse":
        return jax.value_and_grad(lambda th: batch_loss(problem, robot, base, th, scenarios))(theta)
    # The cotangent fences serve reverse mode (in forward mode they measured no faster).
    unfenced = dataclasses.replace(problem, fence_cotangents=False)
    return forward_value_and_grad(lambda th: batch_loss(unfenced, robot, base, th, scenarios), theta)


@functools.partial(jax.jit, static_argnums=0)
def loss_and_scenario_grads(problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario):
    """``(losses (N,), gradients)``: each scenario's loss and its gradient with respect to
    ``theta`` (every leaf with a leading scenario axis), in the tier's gradient mode. Their mean
    is :func:`loss_and_grad`'s gradient, to rounding; :func:`clipped_mean` bounds each one."""
    n = scenarios.batch_size
    if _require_gradient(problem) == "reverse":
        # Each scenario its own copy of the gains: the gradient of the sum with respect to the
        # copies is each scenario's gradient.
        def total(thetas):
            losses = scenario_losses(problem, robot, base, thetas, scenarios, per_scenario=True)
            return jnp.sum(losses), losses

        copies = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), theta)
        (_, losses), grads = jax.value_and_grad(total, has_aux=True)(copies)
        return losses, grads
    unfenced = dataclasses.replace(problem, fence_cotangents=False)
    return forward_value_and_grad(lambda th: scenario_losses(unfenced, robot, base, th, scenarios), theta)


def clipped_mean(grads: dict, quantile: float) -> tuple[dict, float]:
    """``(mean gradient, clip)``: the mean of the scenarios' gradients (every leaf with a leading
    scenario axis), each scaled down to norm at most ``clip``, the ``quantile`` of their norms
    (all of ``theta`` together).

    A few scenarios of a batch carry most of its gradient (the gain-tuning studies: one of 256 held
    70 % of the squared norms at the defaults), so a minibatch's gradient points where its
    heaviest scenario does; bounding each scenario's weight trades that variance for a bias.
    Computed on the host in float64 from the whole minibatch, so it does not depend on how the
    batch was cut over devices."""
    leaves = {k: np.asarray(v, np.float64) for k, v in grads.items()}
    n = next(iter(leaves.values())).shape[0]
    norms = np.sqrt(sum(np.sum(v.reshape(n, -1) ** 2, axis=1) for v in leaves.values()))
    clip = float(np.quantile(norms, quantile))
    scale = np.where(norms > clip, clip / np.maximum(norms, np.finfo(np.float64).tiny), 1.0)
    mean = {k: np.mean(v * scale.reshape((n,) + (1,) * (v.ndim - 1)), axis=0) for k, v in leaves.items()}
    return mean, clip


def forward_value_and_grad(fn: Callable, theta: Any) -> tuple[jax.Array, Any]:
    """``(fn(theta), d fn / d theta)`` in forward mode: one Jacobian-vector product per number
    of ``theta`` (a pytree), the products batched with ``vmap``. ``fn`` returns a scalar, or an
    array: then every leaf of the derivative has the output's axes in front."""
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    basis = jnp.eye(flat.size, dtype=flat.dtype)
    values, slopes = jax.vmap(lambda v: jax.jvp(lambda x: fn(unravel(x)), (flat,), (v,)))(basis)
    slopes = jnp.moveaxis(slopes, 0, -1)  # the tuned numbers last
    for _ in range(slopes.ndim - 1):
        unravel = jax.vmap(unravel)
    return values[0], unravel(slopes)


#: What to do instead of differentiating a tier that is not differentiable.
NOT_DIFFERENTIABLE = (
    "use --method cmaes, smoothed or random (they only evaluate the loss), or the kinematic or mjx tier"
)


@functools.partial(jax.jit, static_argnums=0)
def population_loss(problem: Problem, robot: Robot, base: Gains, thetas: dict, scenarios: Scenario) -> jax.Array:
    """Losses (P,) of P candidate parameter sets (leading axis of every leaf) on one batch."""
    fwd = dataclasses.replace(problem, checkpoint=False)
    return jax.vmap(lambda th: batch_loss(fwd, robot, base, th, scenarios))(thetas)


def _split(tree: Any, parts: int) -> list:
    n = jax.tree.leaves(tree)[0].shape[0]
    step = n // parts
    return [jax.tree.map(lambda x, i=i: x[i * step : (i + 1) * step], tree) for i in range(parts)]


@programs.kept(maxsize=32)
def _bound(fn: Callable, problem: Problem) -> Callable:
    """``fn(problem, ...)`` with ``problem`` bound, jitted (one function object per pair)."""
    return jax.jit(functools.partial(fn, problem))


def _kept(name: str, fn: Callable, problem: Problem, args: tuple, out_tree) -> Callable:
    """``fn(problem, *args)``'s program, kept in the program cache
    (:func:`jaxmobman.runtime.program_cache.load_or_export`), so that a warm run loads it instead of
    tracing it again (seconds for the gradient of the default problem); the C MuJoCo tier's
    programs (host callbacks) are traced as before."""
    bound = _bound(fn, problem)
    if problem.plant.capabilities.host_callback:
        return bound
    from jaxmobman.runtime import program_cache

    return program_cache.load_or_export(name, (problem,), bound, args, out_tree)


def _gradient_program(problem: Problem, args: tuple, per_scenario: bool = False) -> Callable:
    """:func:`loss_and_grad` (or with ``per_scenario`` :func:`loss_and_scenario_grads`) of
    ``problem`` on ``args = (robot, base, theta, scenarios)``, kept."""
    if per_scenario:
        return _kept("scenario_gradient", loss_and_scenario_grads, problem, args, jax.tree.structure((0, args[2])))
    return _kept("gradient", loss_and_grad, problem, args, jax.tree.structure((0, args[2])))


def on_devices(problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, parts: int, per_scenario):
    """The kept gradient program (:func:`_gradient_program`) of each of ``parts`` equal slices of
    the batch, the slices spread over the local devices (concurrently): the list of its outputs."""
    if parts == 1:
        args = (robot, base, theta, scenarios)
        return [_gradient_program(problem, args, per_scenario)(*args)]
    devices = problem.chunking()[1] or jax.local_devices()
    slots = [devices[i % len(devices)] for i in range(parts)]
    pieces = [jax.device_put((robot, base, theta, s), d) for s, d in zip(_split(scenarios, parts), slots)]
    used = slots[: len(devices)]
    # Compiled (or loaded from the caches) for every device at once, each on a thread of its own.
    program = _gradient_program(problem, pieces[0], per_scenario)
    compiled = [f.result() for f in compile_on_devices(program, pieces[0], used)]
    return [compiled[i % len(devices)](*args) for i, args in enumerate(pieces)]


def split_scenario_grads(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, parts: int
) -> tuple[np.ndarray, dict]:
    """:func:`loss_and_scenario_grads` of the batch cut as :func:`split_loss_and_grad` cuts it:
    every scenario's loss and gradient (NumPy, the scenarios in order)."""
    results = jax.device_get(on_devices(problem, robot, base, theta, scenarios, parts, per_scenario=True))
    losses = np.concatenate([r[0] for r in results])
    return losses, {k: np.concatenate([r[1][k] for r in results]) for k in theta}


def split_loss_and_grad(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, parts: int, clip: float = 0.0
):
    """:func:`loss_and_grad` of the batch cut into ``parts`` equal slices spread over the local
    devices (concurrently), then averaged. The cut does not depend on the device count, so
    neither do the results; with one device the slices run one after the other. The program is
    kept in the program cache (a warm run does not trace it).

    ``clip`` in (0, 1]: the mean of the scenarios' gradients (:func:`split_scenario_grads`) each
    clipped at that quantile of their norms (:func:`clipped_mean`, ``TuneConfig.clip_scenarios``)
    instead of the gradient of the mean; 0: the gradient of the mean."""
    if clip > 0:
        losses, grads = split_scenario_grads(problem, robot, base, theta, scenarios, parts)
        grad, _ = clipped_mean(grads, clip)
        loss = np.mean(losses.astype(np.float64))
        return jnp.asarray(loss, losses.dtype), {k: jnp.asarray(v, losses.dtype) for k, v in grad.items()}
    results = on_devices(problem, robot, base, theta, scenarios, parts, per_scenario=False)
    if parts == 1:
        return results[0]
    results = jax.device_get(results)
    loss = sum(r[0] for r in results) / parts
    grad = jax.tree.map(lambda *g: sum(g) / parts, *(r[1] for r in results))
    return jnp.asarray(loss), jax.tree.map(jnp.asarray, grad)


def split_population_loss(problem, robot, base, thetas: dict, scenarios: Scenario, parts: int) -> np.ndarray:
    """:func:`population_loss` with the candidates cut into ``parts`` slices over the devices
    (the tier's: one device for C MuJoCo, whose callback then rolls the whole population out at
    once on every core)."""
    n = jax.tree.leaves(thetas)[0].shape[0]
    devices = problem.chunking()[1] or jax.local_devices()
    if parts == 1 or n % parts or len(devices) == 1:
        program = _kept("population", population_loss, problem, (robot, base, thetas, scenarios), jax.tree.structure(0))
        return np.asarray(program(robot, base, thetas, scenarios))
    pieces = [jax.device_put(th, devices[i % len(devices)]) for i, th in enumerate(_split(thetas, parts))]
    batches = [jax.device_put(scenarios, devices[i % len(devices)]) for i in range(parts)]
    program = _kept("population", population_loss, problem, (robot, base, pieces[0], batches[0]), jax.tree.structure(0))
    results = [program(robot, base, th, sc) for th, sc in zip(pieces, batches)]
    return np.concatenate([np.asarray(r) for r in results])


@functools.partial(jax.jit, static_argnums=0)
def paired_losses(problem: Problem, robot: Robot, base: Gains, thetas: dict, scenarios: Scenario) -> jax.Array:
    """Losses (2N,) of each of the N scenarios under two parameter sets of its own: scenario
    ``i`` under ``thetas[i]`` and under ``thetas[N + i]`` (every leaf with a leading axis of 2N).
    One scan of 2N scenarios."""
    fwd = dataclasses.replace(problem, checkpoint=False)
    twice = jax.tree.map(lambda x: jnp.concatenate([x, x]), scenarios)
    return scenario_losses(fwd, robot, base, thetas, twice, per_scenario=True)


def split_paired_losses(
    problem, robot, base, plus: dict, minus: dict, scenarios: Scenario, parts: int
) -> tuple[np.ndarray, np.ndarray]:
    """The losses (N,) and (N,) of each scenario ``i`` under ``plus[i]`` and under ``minus[i]``
    (:func:`paired_losses`), the scenarios cut into ``parts`` slices over the local devices as
    :func:`split_loss_and_grad` cuts them (each scenario's losses do not depend on the cut)."""
    devices = problem.chunking()[1] or jax.local_devices()
    pieces = [
        jax.device_put(
            (robot, base, jax.tree.map(lambda a, b: jnp.concatenate([a, b]), p, m), sc), devices[i % len(devices)]
        )
        for i, (p, m, sc) in enumerate(zip(_split(plus, parts), _split(minus, parts), _split(scenarios, parts)))
    ]
    program = _kept("paired", paired_losses, problem, pieces[0], jax.tree.structure(0))
    halves = [np.split(np.asarray(program(*args)), 2) for args in pieces]
    return np.concatenate([h[0] for h in halves]), np.concatenate([h[1] for h in halves])


def switch_correction(
    plus: np.ndarray, minus: np.ndarray, eps: np.ndarray, slopes: np.ndarray, sigma: float, quantile: float = 1.0
) -> np.ndarray:
    r"""What the exact-switch gradient misses, estimated by randomised smoothing with that
    gradient as a control variate (``TuneConfig.switch_correction``):

    .. math:: c = \frac{1}{N}\sum_{i=1}^{N} \Big(\frac{L_i(\theta + \sigma\epsilon_i)
              - L_i(\theta - \sigma\epsilon_i)}{2\sigma} - \epsilon_i^T g_i\Big)\,\epsilon_i,
              \qquad \epsilon_i \sim N(0, I),

    ``plus``, ``minus`` (N,) the scenarios' losses at :math:`\theta \pm \sigma\epsilon_i`, ``eps``
    (N, n) their directions, ``slopes`` (N, n) their gradients :math:`g_i` at :math:`\theta` with
    the switches held fixed. The smoothed difference sees a switch that moves between the two
    points and the gradient does not; where nothing switches the two agree to
    :math:`O(\sigma^2)` and the scenario adds almost nothing, so the estimate's variance comes from
    the switches alone. :math:`\bar g + c` is an unbiased estimate of the gradient of
    :math:`E_\epsilon L(\theta + \sigma\epsilon)` when :math:`\bar g` is that of
    :math:`L(\theta)` (which it approximates for small :math:`\sigma`). Float64, on the host."""
    eps = np.asarray(eps, np.float64)
    slopes = np.asarray(slopes, np.float64)
    difference = (np.asarray(plus, np.float64) - np.asarray(minus, np.float64)) / (2 * sigma)
    missed = difference - np.sum(eps * slopes, axis=1)
    if quantile < 1:
        limit = np.quantile(np.abs(missed), quantile)
        missed = np.clip(missed, -limit, limit)
    return np.mean(missed[:, None] * eps, axis=0)


def corrected_loss_and_grad(
    config, problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, rng: np.random.Generator
) -> tuple[jax.Array, dict]:
    """The minibatch's loss and its gradient (the mean of its scenarios' gradients, clipped if
    ``config.clip_scenarios``) plus :func:`switch_correction`, each scenario along a direction of
    its own drawn from ``rng``; the gradient in ``theta``'s dtype."""
    losses, grads = split_scenario_grads(problem, robot, base, theta, scenarios, config.splits)
    n, names = scenarios.batch_size, config.parameters
    grad, _ = clipped_mean(grads, config.clip_scenarios or 1.0)  # quantile 1: the plain mean
    slopes = np.concatenate([np.asarray(grads[k], np.float64).reshape(n, -1) for k in names], axis=1)
    x = flatten_theta(theta, names)
    eps = rng.normal(size=(n, x.size))

    def points(sign: float) -> dict:
        return jax.tree.map(
            lambda *a: jnp.stack(a), *(unflatten_theta(x + sign * SMOOTHING * e, theta, names) for e in eps)
        )

    plus, minus = split_paired_losses(problem, robot, base, points(1.0), points(-1.0), scenarios, config.splits)
    correction = switch_correction(plus, minus, eps, slopes, SMOOTHING, config.switch_correction)
    total = flatten_theta(grad, names) + correction
    return jnp.asarray(np.mean(losses.astype(np.float64)), losses.dtype), unflatten_theta(total, theta, names)


@programs.kept(maxsize=16)
def validation_fn(problem: Problem, dt: float) -> Callable:
    """``(scenario, robot, gains) -> (Metrics, loss)`` with the exact controller; one per problem."""
    exact = problem.exact_controller

    def fn(sc: Scenario, robot: Robot, gains: Gains):
        traj = traced_rollout(problem.plant, exact, robot, gains, sc)
        return scenario_metrics(robot, traj, dt), scenario_loss(traj, problem.loss, robot)

    return fn


def evaluate(problem: Problem, robot: Robot, gains: Gains, scenarios: Scenario, chunk_size: int = 256) -> dict:
    """Exact metrics summary (as in ``summary.json``) and mean surrogate loss of ``gains`` on a set."""
    return evaluate_with_metrics(problem, robot, gains, scenarios, chunk_size)[0]


def evaluate_with_metrics(problem: Problem, robot: Robot, gains: Gains, scenarios: Scenario, chunk_size: int = 256):
    """``(summary, metrics)``: :func:`evaluate`'s summary and every scenario's metrics (NumPy)."""
    size, devices = problem.chunking(chunk_size)
    fn = validation_fn(problem, scenarios.dt)
    # The traced program is kept in the program cache (not the C MuJoCo tier's: host callbacks).
    tree = jax.tree.structure((Metrics(*([0] * len(Metrics._fields))), 0))
    program = None if problem.plant.capabilities.host_callback else ("validation", (problem, scenarios.dt), tree)
    metrics, losses = map_chunks(fn, scenarios, size, shared=(robot, gains), devices=devices, program=program)
    summary = summarize(metrics, constraint_names(problem.exact_controller))
    summary["loss"] = float(np.mean(losses))
    return summary, metrics
