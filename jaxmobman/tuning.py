r"""Gain tuning: a smooth surrogate loss of whole rollouts, optax on its gradient, gradient-free baselines.

The data flow ends here: ``robot + scenario -> controller -> plant -> rollout -> metrics -> loss
-> optimizer``.

**Parameters.** :data:`DEFAULT_PARAMETERS` (W, K, alpha_max) by default; any field of
:class:`~jaxmobman.control.Gains` may be named, and :func:`all_parameters` gives every continuous
gain the tuned controller reads (``--parameters all``). Each is tuned through an unconstrained
variable theta chosen so that every value of theta is a valid set of gains:

- a positive gain is ``exp(theta)``;
- a fraction in (0, 1] (:data:`FRACTIONS`: speed_margin, slow_alpha, speed_floor) is
  ``sigmoid(theta)``;
- a threshold that must stay below another (:data:`BELOW`: stop < on < off <= influence for the
  obstacle and the joint limits, manipulability_on < off) is ``parent * r * sigmoid(theta)``
  with ``r`` = :data:`RATIO_MAX` just below 1, so the orderings Gains requires hold for every
  theta; a threshold that is not tuned keeps its ratio to its parent when the parent moves.

**Surrogate loss** (:func:`scenario_loss`, per scenario, averaged over a batch):

.. math::
   L = w_e \overline{\|e\|^2}/e_0^2 + w_c\,\overline{h(c_m - c)^2}/c_m^2
       + w_j\,\overline{h(j_m - m_j)^2}/j_m^2 + w_u\,\overline{h(r - r_m)^2}/(1 - r_m)^2
       + w_s\,(1 - \text{speed ratio}) + w_t\,\overline{h(\|e\| - e_m)^2}/(e_{tol} - e_m)^2
       + w_\sigma\,\overline{\sigma}

with :math:`h(x) = T \log(1 + e^{x/T})` a smooth hinge of temperature T (:class:`LossConfig`),
e the tracking error against the filtered set-point (the last term, off by default, relaxes the
5 cm tracking tolerance of the success test; the last, also off by default, counts the steps σ
with an actuator at its torque limit), c the platform clearance, m_j the joint
margins, r the largest |u_i|/u_max,i asked of the actuators before the last guard, the overlines
means over the trajectory. The hinges are the relaxation of the pass/fail tests of the exact
metrics (collision, joint-limit violation, actuator limit): they carry a gradient before a
constraint is violated. Hard decisions inside the rollout keep their exact forward values. The
minima and clips of the controller (alpha = min(alpha_scale, alpha_max), the guard, K_f) have
informative one-sided derivatives and are left exact. The arbitration's choice of the active
constraint has a zero derivative (the gradient holds the switch times fixed);
``LossConfig.switch_temperature`` gives it the straight-through soft gradient of
:mod:`jaxmobman.arbitration`, off by default because it explodes through the closed loop over
long horizons (figures in :class:`LossConfig`). Evaluation always uses the exact metrics of
:mod:`jaxmobman.metrics`.

**Optimisers.** :func:`tune` runs ``method="grad"`` (optax Adam with warm-up and cosine decay,
gradient clipping, minibatches drawn from a training set, reverse mode through a checkpointed
scan; with ``TuneConfig.clip_scenarios`` the mean of the minibatch's scenario gradients, each
clipped at a quantile of their norms, :func:`clipped_mean`), ``"cmaes"`` (the ``cma`` library) or
``"random"`` (log-uniform search around the defaults), all on the same training and validation
sets, and counts the scenario rollouts each spends.

**Tiers.** The rollouts run on :attr:`Problem.plant`, any plant of :mod:`jaxmobman.plants`: the
kinematic tier (every method; reverse-mode gradients), MJX (every method; its gradients in forward
mode, :data:`GRADIENT_MODES`, which works with MJX's default solver where reverse mode does not)
or C MuJoCo (``cmaes``, ``smoothed`` and ``random``: they only evaluate the loss; its rollouts run
on one JAX device, its physics threads on every core). Validation and the held-out set run on the
same tier.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from jaxmobman import tuning_checkpoint
from jaxmobman._util import cotangent_fences, ordered_mean, ordered_sum, safe_norm, set_aside_earlier, write_json
from jaxmobman.closed_loop import Trajectory, _rollout, compile_on_devices, map_chunks
from jaxmobman.control import Gains
from jaxmobman.controllers import constraint_names, controller_record
from jaxmobman.controllers.paper import PaperController
from jaxmobman.metrics import TRACKING_TOLERANCE, Metrics, scenario_metrics, summarize
from jaxmobman.plants import HOST_CALLBACK_TIERS, MJX_MAX_TANGENT_BATCH, KinematicPlant
from jaxmobman.robot import Robot
from jaxmobman.scenario import GeneratorConfig, Scenario, random_scenarios
from jaxmobman.sweep import tier_chunking

#: Tuned by default.
DEFAULT_PARAMETERS = ("W", "K", "alpha_max")
#: Named in the first tuning experiments (any field of Gains may be tuned).
OPTIONAL_PARAMETERS = ("transition_time", "tau_min")
#: Every field of Gains, in its order.
GAIN_FIELDS = tuple(f.name for f in dataclasses.fields(Gains))
#: Gains in (0, 1]: ``gain = sigmoid(theta)``.
FRACTIONS = ("speed_margin", "slow_alpha", "speed_floor")
#: Thresholds below another gain: ``gain = parent * RATIO_MAX * sigmoid(theta)`` (module docstring).
BELOW = {
    "obstacle_off": "obstacle_influence",
    "obstacle_on": "obstacle_off",
    "obstacle_stop": "obstacle_on",
    "joint_margin_off": "joint_influence",
    "joint_margin_on": "joint_margin_off",
    "joint_stop": "joint_margin_on",
    "manipulability_on": "manipulability_off",
}
#: Largest ratio of a threshold to its parent: below 1 by more than float32 rounding, so the
#: strict orderings hold after rounding.
RATIO_MAX = 1.0 - 1e-3
#: Smallest starting value of a gain mapped by a logarithm or a logit (a gain of 0 starts here).
_TINY = 1e-6
METHODS = ("grad", "smoothed", "cmaes", "random")
#: The methods that differentiate the rollout (the others only evaluate the loss).
GRADIENT_METHODS = ("grad",)
#: How each tier's rollouts are differentiated (a tier missing here is not differentiable).
GRADIENT_MODES = {"kinematic": "reverse", "mjx": "forward"}
#: Radius (on theta) of the Gaussian smoothing of ``method="smoothed"``.
SMOOTHING = 0.1


@dataclasses.dataclass(frozen=True)
class LossConfig:
    r"""Weights, scales and temperatures of the surrogate loss (see the module docstring).

    Attributes:
      tracking_scale: [m] e_0, the tracking error that costs 1.
      clearance_margin: [m] c_m, clearance below which the platform is penalised.
      joint_margin: [rad] j_m, joint margin below which an arm joint is penalised.
      actuator_margin: r_m, fraction of u_max above which commands are penalised.
      hinge_temperature: T of the smooth hinge, as a fraction of each margin.
      switch_temperature: [indicator units] straight-through temperature of the arbitration, or
        None (default) for its exact zero derivative. Measured on 256 training scenarios of
        2000 steps: the straight-through gradient is fed back through the closed loop and
        explodes (99th percentile of max |dL/dtheta| 1.5e16 at 0.2, 9e11 at 0.05, against 44
        for the exact gradient), so it is off by default.
      tracking_margin: [m] e_m, tracking error above which the tolerance hinge counts (below the
        5 cm of :data:`~jaxmobman.metrics.TRACKING_TOLERANCE` that fails a scenario).
      w_tracking, w_clearance, w_joint, w_actuator, w_speed: the weights.
      w_tolerance: weight of the tolerance hinge :math:`\overline{h(e - e_m)^2}/(e_{tol} - e_m)^2`,
        the relaxation of the tracking-failure test (the mean squared error alone lets rare
        excursions past 5 cm through); 0 (off) by default, the loss the measured studies used.
      w_saturation: weight of the fraction of control steps in which an actuator hit its torque
        (on the kinematic tier, peak acceleration) limit, ``Trajectory.saturated``. A count: no
        gradient, so it serves the methods that only evaluate the loss. On C MuJoCo it is the
        frequent precursor of the rare runaway the loss otherwise sees only when it happens (an
        arm joint driven far past its limit under saturated torques); 0 (off) by default.
    """

    tracking_scale: float = 0.01
    clearance_margin: float = 0.1
    joint_margin: float = 0.3
    actuator_margin: float = 0.95
    hinge_temperature: float = 0.1
    switch_temperature: float | None = None
    w_tracking: float = 1.0
    w_clearance: float = 20.0
    w_joint: float = 5.0
    w_actuator: float = 1.0
    w_speed: float = 1.0
    tracking_margin: float = 0.03
    w_tolerance: float = 0.0
    w_saturation: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "switch_temperature" and value is None:
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"LossConfig.{f.name} = {value!r}: expected a finite number >= 0")
        for name in ("tracking_scale", "clearance_margin", "joint_margin", "hinge_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LossConfig.{name} = {getattr(self, name)!r}: expected > 0")
        if not 0 < self.tracking_margin < TRACKING_TOLERANCE:
            raise ValueError(
                f"LossConfig.tracking_margin = {self.tracking_margin!r}: expected in (0, {TRACKING_TOLERANCE}) [m]"
            )
        if not 0 < self.actuator_margin < 1:
            raise ValueError(f"LossConfig.actuator_margin = {self.actuator_margin!r}: expected in (0, 1)")


def _hinge(x: jax.Array, scale: float, temperature: float) -> jax.Array:
    """Smooth (x)_+ / scale with temperature ``temperature * scale``, squared."""
    t = temperature * scale
    return (t * jax.nn.softplus(x / t) / scale) ** 2


def scenario_loss(traj: Trajectory, config: LossConfig, robot: Robot) -> jax.Array:
    """The surrogate loss () of one trajectory (module docstring); joint margins from ``traj.q``
    and ``robot``'s limits, whatever constraints the controller has."""
    err2 = jnp.sum((traj.xi_ref - traj.xi) ** 2, axis=-1)
    tracking = ordered_mean(err2) / config.tracking_scale**2
    t = config.hinge_temperature
    clearance = ordered_mean(_hinge(config.clearance_margin - traj.clearance, config.clearance_margin, t))
    qb = traj.q[:, 0:2]
    margins = jnp.minimum(qb - robot.joint_limits[None, :, 0], robot.joint_limits[None, :, 1] - qb)
    joint = ordered_mean(jnp.sum(_hinge(config.joint_margin - margins, config.joint_margin, t), axis=-1))
    room = 1.0 - config.actuator_margin
    actuator = ordered_mean(_hinge(traj.u_ratio_raw - config.actuator_margin, room, t))
    raw = ordered_sum(safe_norm(traj.xi_dot_raw))
    filt = ordered_sum(safe_norm(traj.xi_dot_f))  # finite gradient at rest
    slowed = jnp.where(raw > 0, 1.0 - filt / jnp.where(raw > 0, raw, 1.0), 0.0)
    room_e = TRACKING_TOLERANCE - config.tracking_margin
    tolerance = ordered_mean(_hinge(jnp.sqrt(err2 + 1e-12) - config.tracking_margin, room_e, t))
    saturation = ordered_mean(traj.saturated.astype(err2.dtype))
    return (
        config.w_tracking * tracking
        + config.w_tolerance * tolerance
        + config.w_saturation * saturation
        + config.w_clearance * clearance
        + config.w_joint * joint
        + config.w_actuator * actuator
        + config.w_speed * slowed
    )


# --------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------


def check_parameters(parameters: tuple[str, ...]) -> tuple[str, ...]:
    unknown = [p for p in parameters if p not in GAIN_FIELDS]
    if unknown or not parameters or len(set(parameters)) != len(parameters):
        raise ValueError(
            f"parameters = {parameters!r}: expected distinct fields of Gains among {GAIN_FIELDS} "
            "(or 'all' on the command line)"
        )
    return tuple(parameters)


def _depth(name: str) -> int:
    return 1 + _depth(BELOW[name]) if name in BELOW else 0


#: Gains in an order that puts every parent of :data:`BELOW` before its thresholds.
_ORDER = tuple(sorted(GAIN_FIELDS, key=_depth))


def _logit(x):
    x = jnp.clip(x, _TINY, 1.0 - _TINY)
    return jnp.log(x) - jnp.log1p(-x)


def gains_to_theta(gains: Gains, parameters: tuple[str, ...]) -> dict[str, jax.Array]:
    """The unconstrained variables of ``gains``' tuned fields (the optimiser's variables; module
    docstring); :func:`theta_to_gains` inverts it."""
    theta = {}
    for name in parameters:
        value = jnp.asarray(getattr(gains, name))
        if name in BELOW:
            theta[name] = _logit(value / jnp.asarray(getattr(gains, BELOW[name])) / RATIO_MAX)
        elif name in FRACTIONS:
            theta[name] = _logit(value)
        else:
            theta[name] = jnp.log(jnp.maximum(value, _TINY))
    return theta


def theta_to_gains(base: Gains, theta: dict[str, jax.Array]) -> Gains:
    """``base`` with the tuned fields set from ``theta`` (traceable). A threshold of
    :data:`BELOW` that is not tuned keeps its ratio to its parent when the parent is changed."""
    values: dict[str, Any] = {}
    for name in _ORDER:
        parent = BELOW.get(name)
        if name in theta:
            t = theta[name]
            if parent is not None:
                values[name] = values.get(parent, getattr(base, parent)) * (RATIO_MAX * jax.nn.sigmoid(t))
            elif name in FRACTIONS:
                values[name] = jax.nn.sigmoid(t)
            else:
                values[name] = jnp.exp(t)
        elif parent is not None and parent in values:
            values[name] = values[parent] * (getattr(base, name) / getattr(base, parent))
    return dataclasses.replace(base, **values)


def all_parameters(problem: Problem | None = None, robot: Robot | None = None) -> tuple[str, ...]:
    """Every continuous gain the tuning loss of ``problem``'s controller depends on, in the order
    of :class:`~jaxmobman.control.Gains`.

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
            _rollout(problem.plant, problem.exact_controller, robot, gains, scenario), problem.loss, robot
        )

    theta = gains_to_theta(base, GAIN_FIELDS)
    closed = jax.make_jaxpr(loss)(theta)
    _, used = partial_eval.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
    leaves, _ = jax.tree_util.tree_flatten_with_path(theta)
    read = {path[0].key for (path, _), u in zip(leaves, used) if u}
    return tuple(name for name in GAIN_FIELDS if name in read)


def flatten_theta(theta: dict[str, Any], parameters: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(theta[p], np.float64)) for p in parameters])


def unflatten_theta(x: np.ndarray, template: dict[str, Any], parameters: tuple[str, ...]) -> dict[str, jax.Array]:
    out, i = {}, 0
    for p in parameters:
        shape = np.shape(template[p])
        size = int(np.prod(shape))
        out[p] = jnp.asarray(np.reshape(x[i : i + size], shape), dtype=jnp.asarray(template[p]).dtype)
        i += size
    return out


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
    #: (:func:`jaxmobman._util.cotangent_fence`): the same gradient to rounding, about a fifth
    #: faster on XLA's CPU backend (README, performance); False for the program without them.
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
        rollouts; None where they cannot be differentiated (C MuJoCo)."""
        return GRADIENT_MODES.get(self.tier)

    def chunking(self, chunk_size: int = 256) -> tuple[int, list | None]:
        """``(chunk size, devices)`` of this tier's evaluations (:func:`~jaxmobman.sweep.tier_chunking`)."""
        return tier_chunking(self.tier, chunk_size)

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
            _rollout(problem.plant, problem.controller, robot, gains, sc, problem.checkpoint), problem.loss, robot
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

    A few scenarios of a batch carry most of its gradient (README, gain tuning: one of 256 held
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


@functools.lru_cache(maxsize=32)
def _bound(fn: Callable, problem: Problem) -> Callable:
    """``fn(problem, ...)`` with ``problem`` bound, jitted (one function object per pair)."""
    return jax.jit(functools.partial(fn, problem))


def _kept(name: str, fn: Callable, problem: Problem, args: tuple, out_tree) -> Callable:
    """``fn(problem, *args)``'s program, kept in the program cache
    (:func:`jaxmobman.program_cache.load_or_export`), so that a warm run loads it instead of
    tracing it again (about 3 s for the gradient of the default problem here); the C MuJoCo tier's
    programs (host callbacks) are traced as before."""
    bound = _bound(fn, problem)
    if problem.tier in HOST_CALLBACK_TIERS:
        return bound
    from jaxmobman import program_cache

    return program_cache.load_or_export(name, (problem,), bound, args, out_tree)


def _gradient_program(problem: Problem, args: tuple, per_scenario: bool = False) -> Callable:
    """:func:`loss_and_grad` (or with ``per_scenario`` :func:`loss_and_scenario_grads`) of
    ``problem`` on ``args = (robot, base, theta, scenarios)``, kept."""
    if per_scenario:
        return _kept("scenario_gradient", loss_and_scenario_grads, problem, args, jax.tree.structure((0, args[2])))
    return _kept("gradient", loss_and_grad, problem, args, jax.tree.structure((0, args[2])))


def _on_devices(
    problem: Problem, robot: Robot, base: Gains, theta: dict, scenarios: Scenario, parts: int, per_scenario
):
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
    results = jax.device_get(_on_devices(problem, robot, base, theta, scenarios, parts, per_scenario=True))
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
    results = _on_devices(problem, robot, base, theta, scenarios, parts, per_scenario=False)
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


@functools.lru_cache(maxsize=16)
def _validation_fn(problem: Problem, dt: float) -> Callable:
    """``(scenario, robot, gains) -> (Metrics, loss)`` with the exact controller; one per problem."""
    exact = problem.exact_controller

    def fn(sc: Scenario, robot: Robot, gains: Gains):
        traj = _rollout(problem.plant, exact, robot, gains, sc)
        return scenario_metrics(robot, traj, dt), scenario_loss(traj, problem.loss, robot)

    return fn


def evaluate(problem: Problem, robot: Robot, gains: Gains, scenarios: Scenario, chunk_size: int = 256) -> dict:
    """Exact metrics summary (as in ``summary.json``) and mean surrogate loss of ``gains`` on a set."""
    return evaluate_with_metrics(problem, robot, gains, scenarios, chunk_size)[0]


def evaluate_with_metrics(problem: Problem, robot: Robot, gains: Gains, scenarios: Scenario, chunk_size: int = 256):
    """``(summary, metrics)``: :func:`evaluate`'s summary and every scenario's metrics (NumPy)."""
    size, devices = problem.chunking(chunk_size)
    fn = _validation_fn(problem, scenarios.dt)
    # The traced program is kept in the program cache (not the C MuJoCo tier's: host callbacks).
    tree = jax.tree.structure((Metrics(*([0] * len(Metrics._fields))), 0))
    program = None if problem.tier in HOST_CALLBACK_TIERS else ("validation", (problem, scenarios.dt), tree)
    metrics, losses = map_chunks(fn, scenarios, size, shared=(robot, gains), devices=devices, program=program)
    summary = summarize(metrics, constraint_names(problem.exact_controller))
    summary["loss"] = float(np.mean(losses))
    return summary, metrics


# --------------------------------------------------------------------------------------------------
# The tuning loop
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (every field is recorded in ``history.json``).

    Attributes:
      method: "grad", "cmaes" or "random".
      iterations: optimiser steps (grad), generations (cmaes) or candidate batches (random).
      batch_size: training scenarios per loss evaluation (one minibatch).
      n_train, n_val: sizes of the training and validation sets (drawn from ``seed``).
      horizon: control steps per scenario.
      seed: seed of the scenario sets and of the optimiser's randomness.
      parameters: the tuned fields (module docstring).
      learning_rate: peak Adam step on the log-parameters (grad).
      clip_norm: global gradient-norm clip (grad).
      popsize: candidates per generation or per random batch (cmaes, random).
      sigma0: initial CMA-ES step / random-search spread, on the log-parameters.
      validate_every: iterations between exact validations (and file writes).
      patience: validations without improvement before early stopping (0: never stop early).
      backtrack: (grad) at a validation that does not improve on the best, go back to the best
        gains so far, restart Adam (and its warm-up) there and halve its steps (off by default;
        measured in the README's tuning study).
      splits: each minibatch gradient (and each population) is computed in this many equal
        slices spread over the local devices; a fixed count keeps results independent of the
        number of devices.
      clip_scenarios: (grad) 0: the gradient of the minibatch's mean loss; q in (0, 1]: the mean
        of its scenarios' gradients, each clipped at the q-quantile of their norms
        (:func:`clipped_mean`; measured in the README's tuning study).
      switch_correction: (grad) 0: off; q in (0, 1]: add to the exact-switch gradient a
        randomised-smoothing estimate of what it misses at the arbitration's switches
        (:func:`switch_correction`): each scenario of the minibatch is also rolled out at
        ``theta +- SMOOTHING eps_i`` along a direction of its own, its own gradient the control
        variate, and what the gradient missed clipped at the q-quantile of the minibatch's (1: not
        clipped). Two more forward rollouts per scenario, counted in the run's rollouts (measured
        in the README's tuning study: no better than the plain gradient).
    """

    method: str = "grad"
    iterations: int = 200
    batch_size: int = 32
    n_train: int = 512
    n_val: int = 256
    horizon: int = 2000
    seed: int = 0
    parameters: tuple[str, ...] = DEFAULT_PARAMETERS
    learning_rate: float = 0.05
    clip_norm: float = 1.0
    popsize: int = 8
    sigma0: float = 0.3
    validate_every: int = 10
    patience: int = 0
    splits: int = 2
    backtrack: bool = False
    clip_scenarios: float = 0.0
    switch_correction: float = 0.0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"TuneConfig.method = {self.method!r}: expected one of {METHODS}")
        for name in ("iterations", "batch_size", "n_train", "n_val", "horizon", "popsize", "validate_every", "splits"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected an integer >= 1")
        if self.batch_size > self.n_train:
            raise ValueError(f"TuneConfig.batch_size = {self.batch_size}: expected <= n_train = {self.n_train}")
        if self.batch_size % self.splits:
            raise ValueError(
                f"TuneConfig.batch_size = {self.batch_size}: expected a multiple of splits = {self.splits}"
            )
        if not (isinstance(self.patience, int) and self.patience >= 0):
            raise ValueError(f"TuneConfig.patience = {self.patience!r}: expected an integer >= 0")
        if not isinstance(self.backtrack, bool):
            raise ValueError(f"TuneConfig.backtrack = {self.backtrack!r}: expected True or False")
        for name in ("clip_scenarios", "switch_correction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int | float) and 0 <= value <= 1):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected 0 (off) or a quantile in (0, 1]")
            if value and self.method != "grad":
                raise ValueError(
                    f"TuneConfig.{name} = {value!r} with method {self.method!r}: it acts on the gradient of "
                    "method 'grad'"
                )
        for name in ("learning_rate", "clip_norm", "sigma0"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected a finite number > 0")
        object.__setattr__(self, "parameters", check_parameters(tuple(self.parameters)))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["parameters"] = list(self.parameters)
        return d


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
    atomically to ``out/checkpoint.npz``, as data (:mod:`jaxmobman.tuning_checkpoint`; no pickle);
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
            resumed = _read_checkpoint(checkpoint, config, problem)
    if train is None or val is None:
        train, val = scenario_sets(config, robot)
    theta = gains_to_theta(base, config.parameters)
    if config.method in GRADIENT_METHODS and problem.tier == "mjx":
        numbers = tuned_numbers(config.parameters)
        per_call = config.batch_size // config.splits * numbers
        if per_call > MJX_MAX_TANGENT_BATCH:
            fits = max(1, MJX_MAX_TANGENT_BATCH // numbers) * config.splits
            raise ValueError(
                f"--batch-size {config.batch_size} with {numbers} tuned numbers on the mjx tier: each forward-mode "
                f"gradient call would take {per_call} scenario-tangent pairs, above the {MJX_MAX_TANGENT_BATCH} MJX "
                f"on CPU is run with (it stalled at 448); use --batch-size {fits} or fewer --parameters"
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
            _write_gains(out / "gains.json", gains)
        else:
            state["stale"] += 1
        if adjust is not None:
            adjust(improved)
        _write_json(out / "history.json", history)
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
    bar = _progress(config.iterations, progress, config.method)
    if bar is not None:
        bar.update(loop["it"])
    step = {"grad": _grad_steps, "smoothed": _smoothed_steps, "cmaes": _cmaes_steps, "random": _random_steps}
    step = step[config.method]
    stopped_early = step(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop)
    if bar is not None:
        bar.close()
    history["status"] = "stopped early" if stopped_early else "done"
    history["rollouts"] = state["rollouts"]
    _write_json(out / "history.json", history)
    save_checkpoint()
    return history


def _read_checkpoint(checkpoint: Path, config: TuneConfig, problem: Problem) -> tuple:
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
    n_test: int = 2048,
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
        _write_json(out / file, summary)
        results[name] = summary
    return results


def tuned_numbers(parameters: tuple[str, ...]) -> int:
    """How many numbers tuning ``parameters`` moves (a vector gain counts its entries)."""
    return sum(int(np.size(getattr(Gains(), p))) for p in check_parameters(tuple(parameters)))


def cma_popsize(parameters: tuple[str, ...]) -> int:
    """CMA-ES's own default population, ``4 + 3 ln n``, for the ``n`` numbers of ``parameters``."""
    return 4 + int(3 * math.log(tuned_numbers(parameters)))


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
    from jaxmobman.plots import tuning_curves_figure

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
    _write_json(out / "results.json", results)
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


def _minibatch(train: Scenario, rng: np.random.Generator, size: int) -> Scenario:
    index = np.sort(rng.choice(train.batch_size, size=size, replace=False))
    return train[jnp.asarray(index)]


def _grad_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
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


def _cmaes_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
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


def _random_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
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


def _smoothed_steps(config, problem, robot, base, theta, train, rng, state, history, validate, bar, loop) -> bool:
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


def _write_gains(path: Path, gains: Gains) -> None:
    data = gains.to_dict()
    if not all(np.all(np.isfinite(np.asarray(v))) for v in data.values()):
        raise FloatingPointError(f"refusing to write non-finite gains to {path}: {data}")
    _write_json(path, data)


def _write_json(path: Path, data: Any) -> None:
    write_json(path, data, indent=1)


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="it", desc=f"tune {desc}", dynamic_ncols=True)


__all__ = [
    "DEFAULT_PARAMETERS",
    "METHODS",
    "OPTIONAL_PARAMETERS",
    "LossConfig",
    "Problem",
    "TuneConfig",
    "batch_loss",
    "compare_methods",
    "evaluate",
    "format_comparison",
    "gains_to_theta",
    "held_out",
    "loss_and_grad",
    "scenario_loss",
    "scenario_sets",
    "theta_to_gains",
    "tune",
]
