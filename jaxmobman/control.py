r"""The reactive operational controller of the paper (sections 2.3, 3 and 4) as an init/step pair.

At each control period, with :math:`\bar J^\star = \bar J^\star_{M_x}` (Remark 1) and the filtered
set-point :math:`(\xi^*_f, \dot\xi^*_f)` (eqs. 4-5):

.. math::
   u_p = \bar J^\star\left(\dot\xi^*_f + W(\xi^*_f - \xi)\right), \qquad
   u_0 = -K\left(\nabla^T\mathcal P\, S\,(I - \bar J^\star \bar J)\right)^T + u_t, \qquad
   u_{red} = (I - \bar J^\star \bar J)\,u_0,

.. math::
   \alpha_{scale} = \min_i \frac{|u_{max,i}\,\mathrm{sign}(u_{red,i}) - u_{p,i}|}{|u_{red,i}|},\qquad
   \alpha = \min(\alpha_{scale}, \alpha_{max}), \qquad
   u = u_p + \alpha\,u_{red}.

:math:`\mathcal P` is the :math:`\beta^3` blend of the arbitrated potentials and :math:`u_t` the
obstacle's tangential component (:func:`tangential_command`). A last guard scales the whole of
``u`` down (direction kept) in the rare step where the feedback term alone would exceed a rated
speed; how often it acted is recorded, so the paper's mechanisms are judged without it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman import arbitration, constraints, linalg, setpoint
from jaxmobman._util import (
    _short,
    as_float_array,
    check_positive,
    is_concrete,
    ordered_sum,
    pytree_dataclass,
    require,
    safe_div,
    safe_norm,
)
from jaxmobman.constraints import (
    Context,
    JointLimitConstraint,
    ManipulabilityConstraint,
    ObstacleConstraint,
    make_context,
)
from jaxmobman.kinematics import ArmTerms, arm_terms, end_effector, end_effector_xy
from jaxmobman.linalg import add
from jaxmobman.potentials import PotentialParams
from jaxmobman.robot import Robot

#: Largest gains file read [bytes] (one written by ``to_dict`` is under 2 KB).
MAX_GAINS_FILE_BYTES = 1 << 20

_GAIN_SHAPES: dict[str, tuple[int, ...]] = {
    "W": (2,),
    "K": (4,),
    "alpha_max": (),
    "Mx": (4,),
    "pinv_sigma_floor": (),
    "pinv_damping": (),
    "tangential_gain": (),
    "obstacle_influence": (),
    "obstacle_on": (),
    "obstacle_off": (),
    "joint_margin_on": (),
    "joint_margin_off": (),
    "manipulability_on": (),
    "manipulability_off": (),
    "transition_time": (),
    "xi_dot_max": (),
    "xi_ddot_max": (),
    "tau_min": (),
    "speed_margin": (),
    "slow_alpha": (),
    "slow_potential": (),
    "speed_floor": (),
    "joint_influence": (),
    "obstacle_stop": (),
    "joint_stop": (),
    "tangent_eps": (),
    "qp_task_weight": (),
}


@pytree_dataclass
class Gains:
    """Every tunable parameter of the controller, with the defaults used everywhere.

    Attributes:
      W: (2,) [1/s] diagonal of the operational feedback gain W (section 2.3), positive.
      K: (4,) diagonal of the redundancy gain K (section 3), positive (input units per unit
        potential gradient).
      alpha_max: () maximum scaling of the redundancy term (section 3), positive.
      Mx: (4,) diagonal of the weight :math:`M_x` of the pseudo-inverse (Remark 1), positive.
      pinv_sigma_floor: () weighted singular value of J̄ below which damping starts.
      pinv_damping: () damping of the pseudo-inverse at an exact singularity.
      tangential_gain: () size of the tangential component relative to the obstacle repulsion.
      obstacle_influence: () [m] clearance beyond which the obstacle potential is zero.
      obstacle_on, obstacle_off: () [m] clearance thresholds activating / deactivating the
        obstacle constraint (on < off <= influence).
      joint_margin_on, joint_margin_off: () [rad] distance-to-limit thresholds of the joint-limit
        constraints (on < off).
      manipulability_on, manipulability_off: () thresholds on w recorded for the manipulability
        constraint; it is the default constraint, active whenever no other is, so these only
        mark (in the trajectory's indicators) where the system is close to singular.
      transition_time: () [s] duration of a beta^3 transition between potentials.
      xi_dot_max: () [m/s] maximum operational speed of the filtered set-point.
      xi_ddot_max: () [m/s^2] maximum operational acceleration of the filtered set-point.
      tau_min: () [s] smallest time constant of the set-point filter.
      speed_margin: () in (0, 1]: fraction of u_max that the feed-forward of the set-point may
        use along its direction (the rest is left to feedback and redundancy).
      slow_alpha: () in (0, 1]: the operator is slowed when alpha < slow_alpha * alpha_max.
      slow_potential: () safety potential at which the operator's speed cap is halved.
      speed_floor: () in (0, 1]: smallest factor of the speed cap kept when alpha -> 0 (in the
        2006 form, also when the safety potential rises; the directional slowing has no floor).
      joint_influence: () [rad] margin to a joint limit beyond which the C² joint-limit barrier
        is zero (``joint_margin_off <= joint_influence``, and below the half-range).
      obstacle_stop: () [m] clearance at which the operator's motion towards an obstacle is
        fully removed by the directional slowing (``< obstacle_on``).
      joint_stop: () [rad] margin at which the operator's motion towards a joint limit is fully
        removed by the directional slowing (``< joint_margin_on``).
      tangent_eps: () scale of |g| below which the regularised tangential component stops
        removing its first-order effect on P (keeps it continuous and bounded as g -> 0).
      qp_task_weight: () [1/(m/s)² per unit of the Mx-weighted input norm] weight of the task
        slack in the whole-body QP controllers (:mod:`jaxmobman.controllers.qp`): the larger, the
        closer J̄u follows the operational reference. The paper's controller does not read it.

    Raises:
      ValueError: naming the field, the value and what was expected.
    """

    W: jax.Array = (4.0, 4.0)
    K: jax.Array = (1.0, 1.0, 1.0, 1.0)
    alpha_max: jax.Array = 1.0
    Mx: jax.Array = (1.0, 1.0, 1.0, 1.0)
    pinv_sigma_floor: jax.Array = 0.05
    pinv_damping: jax.Array = 0.05
    tangential_gain: jax.Array = 1.0
    obstacle_influence: jax.Array = 0.6
    obstacle_on: jax.Array = 0.35
    obstacle_off: jax.Array = 0.45
    joint_margin_on: jax.Array = 0.35
    joint_margin_off: jax.Array = 0.5
    manipulability_on: jax.Array = 0.05
    manipulability_off: jax.Array = 0.1
    transition_time: jax.Array = 0.5
    xi_dot_max: jax.Array = 0.4
    xi_ddot_max: jax.Array = 0.5
    tau_min: jax.Array = 0.05
    speed_margin: jax.Array = 0.8
    slow_alpha: jax.Array = 0.5
    slow_potential: jax.Array = 0.05
    speed_floor: jax.Array = 0.2
    joint_influence: jax.Array = 0.6
    obstacle_stop: jax.Array = 0.05
    joint_stop: jax.Array = 0.05
    tangent_eps: jax.Array = 0.1
    qp_task_weight: jax.Array = 1e4

    def __post_init__(self):
        for name, shape in _GAIN_SHAPES.items():
            object.__setattr__(self, name, as_float_array("Gains", name, getattr(self, name), shape))
        for name in _GAIN_SHAPES:
            if name != "tangential_gain":
                check_positive("Gains", name, getattr(self, name))
        if is_concrete(self.tangential_gain):
            require("Gains", "tangential_gain", self.tangential_gain, float(self.tangential_gain) >= 0, ">= 0")
        for name in ("speed_margin", "slow_alpha", "speed_floor"):
            value = getattr(self, name)
            if is_concrete(value):
                require("Gains", name, value, float(value) <= 1.0, "a value in (0, 1]")
        pairs = [
            ("obstacle_on", "obstacle_off"),
            ("joint_margin_on", "joint_margin_off"),
            ("manipulability_on", "manipulability_off"),
            ("obstacle_stop", "obstacle_on"),
            ("joint_stop", "joint_margin_on"),
        ]
        for on, off in pairs:
            a, b = getattr(self, on), getattr(self, off)
            why = "the slowing ramps from the threshold to the stop" if on.endswith("_stop") else "hysteresis"
            if is_concrete(a) and is_concrete(b):
                require("Gains", on, a, float(a) < float(b), f"< {off} = {float(b)} ({why})")
        for off, influence in (("obstacle_off", "obstacle_influence"), ("joint_margin_off", "joint_influence")):
            a, b = getattr(self, off), getattr(self, influence)
            if is_concrete(a) and is_concrete(b):
                require("Gains", off, a, float(a) <= float(b), f"<= {influence} = {float(b)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python view (floats and lists), the format of ``gains.json``."""
        return {name: np.asarray(getattr(self, name)).tolist() for name in _GAIN_SHAPES}

    @classmethod
    def from_dict(cls, data: Any, source: str = "gains") -> Gains:
        """Build from a mapping holding every field (as written by :meth:`to_dict`).

        Raises:
          ValueError: for a non-mapping, missing or unknown keys, or any invalid value.
        """
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a JSON object of gains, got {type(data).__name__}")
        missing = [k for k in _GAIN_SHAPES if k not in data]
        unknown = [k for k in data if k not in _GAIN_SHAPES]
        if missing:
            raise ValueError(f"{source}: missing gains {missing}; expected every key of {list(_GAIN_SHAPES)}")
        if unknown:
            raise ValueError(f"{source}: unknown gains {_short(unknown)}; expected only {list(_GAIN_SHAPES)}")
        try:
            return cls(**data)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> Gains:
        """Read a ``gains.json`` file; errors name the file and the offending key."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path}: is a directory, expected a gains.json file")
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise ValueError(f"{path}: gains file not found") from None
        if size > MAX_GAINS_FILE_BYTES:
            raise ValueError(f"{path}: {size} bytes; a gains file is a few KB (at most {MAX_GAINS_FILE_BYTES})")
        try:
            data = json.loads(path.read_text())
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text (JSON) file") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({_short(exc)})") from None
        except RecursionError:
            raise ValueError(f"{path}: JSON nested too deeply; expected an object of gains") from None
        return cls.from_dict(data, source=str(path))

    def potential_params(self, joint_barrier: bool = False, arm_manipulability: bool = False) -> PotentialParams:
        """The potentials' shape parameters, with the controller's two static switches."""
        return PotentialParams(self.obstacle_influence, self.joint_influence, joint_barrier, arm_manipulability)


class ControllerState(NamedTuple):
    """Controller memory between control periods."""

    filter: setpoint.FilterState  # set-point filter
    arbitration: arbitration.ArbitrationState  # active constraint and transition
    alpha: jax.Array  # () alpha of the previous step (feeds K_f)
    tangent_sign: jax.Array  # (K,) side chosen to go round each obstacle, +1 or -1
    u_prev: jax.Array  # (4,) command sent at the previous step (0 at rest, before the first)


class ControlOutput(NamedTuple):
    """What one control step computed (all at the step's measured configuration)."""

    u: jax.Array  # (4,) command sent to the actuators [rad/s, rad/s, m/s, rad/s]
    u_p: jax.Array  # (4,) operational term
    u_red: jax.Array  # (4,) redundancy (null-space) term before alpha scaling
    alpha: jax.Array  # () redundancy scaling
    alpha_scale: jax.Array  # () largest scaling that keeps u within u_max (UNBOUNDED if none)
    u_ratio_raw: jax.Array  # () max_i |u_i| / u_max_i before the last guard
    accel_ratio_raw: jax.Array  # () max_i |u_i - u_prev_i| / (u_dot_max_i dt) before the acceleration guard
    active: jax.Array  # () int32 active constraint
    beta: jax.Array  # () transition progress
    weights: jax.Array  # (C,) blend weights of the potentials
    potential: jax.Array  # () blended potential P(t)
    potentials: jax.Array  # (C,) every potential P_i(q)
    indicators: jax.Array  # (C,) every indicator
    clearance: jax.Array  # () [m] smallest platform clearance to an obstacle
    xi: jax.Array  # (2,) end-effector position [m]
    xi_ref: jax.Array  # (2,) filtered position set-point xi*_f [m]
    xi_dot_f: jax.Array  # (2,) filtered velocity set-point [m/s]
    k_f: jax.Array  # () filter gain K_f
    infeasible: jax.Array  # () bool, the constraints could not all be met (QP: a damper beyond the rated accelerations)


class LawTerms(NamedTuple):
    """What a control step computed before the alpha scaling and the control law (the input of
    :meth:`PaperController._finish`, shared by the fast and the reference forms)."""

    filter: setpoint.FilterState  # the set-point filter after this step
    arbitration: arbitration.ArbitrationState  # the arbitration after this step
    weights: jax.Array  # (C,) blend weights of the potentials
    tangent_sign: jax.Array  # (K,) side chosen to go round each obstacle
    u_p: jax.Array  # (4,) operational term
    u_red: jax.Array  # (4,) redundancy term before alpha scaling
    k_f: jax.Array  # () filter gain
    potentials: jax.Array  # (C,) every potential
    potential: jax.Array  # () blended potential
    indicators: jax.Array  # (C,) every indicator
    clearance: jax.Array  # () [m] smallest platform clearance
    xi: jax.Array  # (2,) end-effector position
    bounds: tuple[jax.Array, jax.Array]  # damped rated speeds (lower, upper), each (4,)
    nu: jax.Array  # (2,) operational reference xi_dot_f + W (xi_ref - xi) that u_p follows


#: alpha_scale when no input bounds the redundancy term (u_red = 0).
UNBOUNDED = 1e9


def alpha_scale(u_p: jax.Array, u_red: jax.Array, u_max: jax.Array, u_min: jax.Array | None = None) -> jax.Array:
    r"""Largest :math:`\alpha \ge 0` with :math:`|u_p + \alpha u_{red}| \le u_{max}` componentwise.

    Per input, :math:`(u_{max,i}\,\mathrm{sign}(u_{red,i}) - u_{p,i})/u_{red,i}`: the paper's ratio
    of absolute values wherever :math:`|u_{p,i}| \le u_{max,i}`, and 0 (no redundancy) where the
    operational term alone already exceeds the limit in the direction of :math:`u_{red,i}`.
    Inputs with :math:`u_{red,i} = 0` impose no bound; with no bound at all the result is
    :data:`UNBOUNDED` (1e9, finite so trajectories stay free of Inf). With ``u_min`` (4,) the
    bounds are :math:`u_{min} \le u \le u_{max}` instead (the constraint-damped rated speeds of
    :meth:`PaperController.input_bounds`; ``u_min <= 0 <= u_max``).
    """
    u_min = -u_max if u_min is None else u_min
    moving = jnp.abs(u_red) > 1e-12
    room = jnp.where(u_red > 0, u_max, u_min) - u_p
    ratio = jnp.where(moving, jnp.maximum(room / jnp.where(moving, u_red, 1.0), 0.0), UNBOUNDED)
    return jnp.minimum(jnp.min(ratio), UNBOUNDED)


def platform_tangent_input(v_t: jax.Array, heading: jax.Array, length: jax.Array) -> jax.Array:
    r"""Inputs (4,) that steer the platform along the planar tangential field ``v_t`` (2,).

    A differential-drive platform cannot move sideways, so the tangential motion is asked of it the
    way a unicycle follows a velocity: drive along the heading h with :math:`v = h \cdot v_t` and
    turn towards :math:`v_t` with :math:`\omega = (h \times v_t)/\ell` (``length`` :math:`\ell`
    [m], the platform radius). The arm inputs are left at 0; the null-space projection adds the
    arm motion that keeps the end-effector on its task.
    """
    zero = jnp.zeros_like(v_t[0])
    cross = heading[0] * v_t[1] - heading[1] * v_t[0]
    return jnp.stack([zero, zero, heading[0] * v_t[0] + heading[1] * v_t[1], cross / length])


def tangential_command(
    grad_n: jax.Array, u_t: jax.Array, k: jax.Array, gain: jax.Array, eps: jax.Array | float = 0.0
) -> jax.Array:
    r"""Tangential component of :math:`u_0` (4,), neutral for the blended potential to first order.

    ``u_t`` (4,) steers the platform along the tangent of the obstacles' level sets
    (:func:`platform_tangent_input` of :math:`\sum_k |\varphi'(c_k)|\,t_k`); it is scaled by
    ``gain`` and K. Its part along :math:`K g^T`, :math:`g = \nabla^T\mathcal P S (I - \bar
    J^\star\bar J)`, which would change :math:`\mathcal P` to first order, is removed:

    .. math::
       u_0^t = u_t - \frac{g\,u_t}{g K g^T + \epsilon^2}\,K g^T

    With :math:`\epsilon = 0` (the 2006 form here) the redundancy term never increases the active
    potential (:math:`g\,u_0^t = 0`), but as :math:`g \to 0` the removed direction spins with
    :math:`g`'s (a ratio of two vanishing quantities): the command jumps from one step to the next.
    With :math:`\epsilon > 0` (``Gains.tangent_eps``, the regularised form) the removal fades out
    for :math:`\|g\| \lesssim \epsilon`: :math:`u_0^t` is a continuous function of g everywhere,
    bounded by :math:`(1 + k_{max}/k_{min})\|u_t\|`, and :math:`|g\,u_0^t| \le
    \epsilon^2 |g\,u_t| / (k_{min}\|g\|^2 + \epsilon^2)`, so the tangential part changes P only where
    the gradient itself is small.
    """
    u_t = gain * k * u_t
    kg = k * grad_n
    return u_t - safe_div(grad_n @ u_t, grad_n @ kg + eps * eps, 1e-20) * kg


def acceleration_alpha(
    alpha: jax.Array, u_p: jax.Array, u_red: jax.Array, u_prev: jax.Array, du_max: jax.Array
) -> jax.Array:
    r"""The redundancy scaling closest to ``alpha`` for which the command respects rated accelerations.

    The paper: "we must ensure rated acceleration". Its :math:`\alpha_{scale}` keeps
    :math:`u = u_p + \alpha u_{red}` within the rated speeds; the same reasoning on the change of
    the command from the previous step's :math:`u^-` gives, per input,
    :math:`|\lambda u_{red,i} - c_i| \le \delta_i` with :math:`c_i = u^-_i - u_{p,i}` (the
    redundancy that would leave input i unchanged) and :math:`\delta_i = \dot u_{max,i}\Delta t`,
    an interval of :math:`\lambda`. Where no :math:`\lambda \in [0, \alpha]` meets it
    (the operational term alone breaks that input's rated acceleration, or the redundancy cannot
    reach back far enough: its least change :math:`b_i = \min_\lambda |\lambda u_{red,i} - c_i|`
    exceeds :math:`\delta_i`), its budget becomes :math:`\delta_i + 2(b_i - \delta_i)`, as
    much again above its best as the best is above the rated change: it asks no more than is
    possible, still pulls towards its best, and the bound stays continuous in :math:`b_i`.
    The result is ``alpha`` clipped into the intersection of the intervals (their midpoint if
    they still do not meet), then into :math:`[0, \alpha]`, ``alpha`` being
    :math:`\min(\alpha_{scale}, \alpha_{max})`: the rated speeds, and the damped bounds of
    :meth:`PaperController.input_bounds` when they are on, always win. (Letting the redundancy
    exceed the damped bounds to smooth the command was measured: it used u_red to absorb jumps of
    u_p and drove the platform into an obstacle.) Scaling keeps :math:`u_{red}` in the null space: the
    end-effector is not disturbed, only the redundancy is slowed. From rest it ramps the
    redundancy up at the rated accelerations; when :math:`u_{red}` turns quickly it holds the
    command back likewise.
    """
    moving = jnp.abs(u_red) > 1e-12
    safe = jnp.where(moving, u_red, 1.0)
    c = u_prev - u_p
    best = jnp.abs(jnp.clip(c / safe, 0.0, alpha) * u_red - c)  # least |lambda u_red - c| on [0, alpha]
    best = jnp.where(moving, best, jnp.abs(c))
    delta = du_max + 2.0 * jnp.maximum(best - du_max, 0.0)
    b1, b2 = (c - delta) / safe, (c + delta) / safe
    lo = jnp.max(jnp.where(moving, jnp.minimum(b1, b2), -UNBOUNDED))
    hi = jnp.min(jnp.where(moving, jnp.maximum(b1, b2), UNBOUNDED))
    lam = jnp.where(lo <= hi, jnp.clip(alpha, lo, hi), 0.5 * (lo + hi))
    return jnp.clip(lam, 0.0, alpha)


#: The named improvements on the 2006 form, each a boolean field of :class:`PaperController`.
FIXES = (
    "joint_barrier",
    "directional_slowing",
    "damped_alpha",
    "regularised_tangent",
    "soft_start",
    "rated_acceleration",
    "acceleration_guard",
    "arm_manipulability",
)


@dataclasses.dataclass(frozen=True)
class PaperController:
    r"""The controller of Padois, Fourquet & Chiron (2006) as a pure ``init``/``step`` pair.

    Every choice the paper leaves open that decides how well the constraints are kept is a named
    switch (:data:`FIXES`), all on by default; :meth:`original` turns them all off, the 2006 form
    as this package first implemented it. Each is static (a change compiles another controller).

    Attributes:
      priority: indices into :attr:`constraints`, highest priority first; None (default) for
        their order (obstacle, the joint limits, any ``extra_constraints``, manipulability).
        Static: a different order compiles a different controller.
      extra_constraints: a user's constraints (:class:`~jaxmobman.constraints.Constraint`, with
        potential and gradient), arbitrated with the paper's four: they come after the joint
        limits and before manipulability, which stays the default constraint (last).
      switch_temperature: None (default) for the exact arbitration; a positive temperature gives
        the discrete choice of the active constraint a straight-through soft gradient (forward
        values unchanged; see :mod:`jaxmobman.arbitration`). Used by gain tuning.
      joint_barrier: the C² joint-limit barrier
        (:func:`~jaxmobman.potentials.joint_limit_barrier`) instead of the bowl
        :math:`s^2/\max(1 - s^2, 0.05)`, whose gradient jumps 20-fold 0.063 rad from the limit.
      directional_slowing: the set-point filter bounds the part of the operator's motion that
        drives the platform towards an obstacle or a joint towards its limit by the damped rated
        speeds of :meth:`input_bounds`, which fall linearly from the activation threshold to 0 at
        ``obstacle_stop`` / ``joint_stop`` (:meth:`slow_towards_constraints`), and :math:`K_f` keeps
        only the :math:`\alpha` slowing (with its floor). Off: :math:`K_f` also falls with the
        safety potential, but never below ``speed_floor`` of the cap, so the operator can push
        the platform into an obstacle.
      damped_alpha: :math:`\alpha_{scale}` keeps :math:`u_p + \alpha u_{red}` within the damped
        rated speeds of :meth:`input_bounds` rather than :math:`\pm u_{max}`, so the redundancy
        spent on one constraint never drives the platform into an obstacle or a joint past its
        limit (the paper's scheme has one active constraint; this keeps the others).
      regularised_tangent: the tangential component with ``tangent_eps``
        (:func:`tangential_command`), continuous and bounded as g -> 0.
      soft_start: start from rest with a :math:`\beta^3` transition from a zero potential to the
        manipulability potential, instead of with the manipulability potential fully on.
      rated_acceleration: bound the redundancy scaling so that the command respects the rated
        accelerations (:func:`acceleration_alpha`); an addition to the paper's mechanisms.
      acceleration_guard: a last guard on the command's change, as the speed guard is on its
        size: when :math:`u - u^-` would break a rated acceleration it is scaled down (direction
        kept), so the sent command always respects them. It acts where ``rated_acceleration``
        cannot, when the operational term itself changes too fast (fast arm motion changing
        :math:`\bar J^\star`); the end-effector then falls behind for a step and the feedback
        term catches up. How often it acts is recorded (``accel_guard_fraction``).
      arm_manipulability: the manipulability indicator :math:`\min(w, |w_b|)`, which sees the
        arm's own singularity (:func:`~jaxmobman.potentials.manipulability_indicator`). Manipulability is
        the default constraint, active whenever no other is, so its indicator changes no command:
        it makes the recorded indicators (and a study of how close to singular the system runs)
        honest.
    """

    priority: tuple[int, ...] | None = None
    switch_temperature: float | None = None
    joint_barrier: bool = True
    directional_slowing: bool = True
    damped_alpha: bool = True
    regularised_tangent: bool = True
    soft_start: bool = True
    rated_acceleration: bool = True
    acceleration_guard: bool = True
    arm_manipulability: bool = True
    extra_constraints: tuple = ()

    #: The linear-algebra form :meth:`law_terms` is computed in (:mod:`jaxmobman.linalg`).
    form: ClassVar = linalg.SCALAR

    @classmethod
    def original(cls, **changes) -> PaperController:
        """The 2006 form with this package's first choices: every switch of :data:`FIXES` off
        (``changes`` may turn some back on, or set the other fields)."""
        return cls(**{**dict.fromkeys(FIXES, False), **changes})

    def fixes(self) -> dict[str, bool]:
        """Each switch of :data:`FIXES` and whether it is on."""
        return {name: getattr(self, name) for name in FIXES}

    def __post_init__(self):
        if not isinstance(self.extra_constraints, tuple):
            raise ValueError(
                f"PaperController.extra_constraints = {self.extra_constraints!r}: expected a tuple of constraints"
            )
        if isinstance(self.priority, list):
            object.__setattr__(self, "priority", tuple(self.priority))
        constraints.check("PaperController", self.constraints)
        n = len(self.constraints)
        if self.priority is not None:
            if not isinstance(self.priority, tuple) or sorted(self.priority) != list(range(n)):
                raise ValueError(
                    f"PaperController.priority = {self.priority!r}: expected None or a permutation of "
                    f"{tuple(range(n))} (indices into the {n} constraints {list(constraints.names(self.constraints))})"
                )
        if self.switch_temperature is not None and not self.switch_temperature > 0:
            raise ValueError(
                f"PaperController.switch_temperature = {self.switch_temperature!r}: expected None or a number > 0"
            )
        for name in FIXES:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PaperController.{name} = {getattr(self, name)!r}: expected True or False")

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> ControllerState:
        """Controller state at rest for the initial configuration ``q0`` (7,)."""
        del gains
        dtype = q0.dtype
        return ControllerState(
            filter=setpoint.init(end_effector(robot, q0)),
            arbitration=arbitration.init(dtype, soft_start=self.soft_start, n=len(self.constraints)),
            alpha=jnp.zeros((), dtype),
            tangent_sign=jnp.ones((n_obstacles,), dtype),
            u_prev=jnp.zeros((4,), dtype),
        )

    def measure(self, robot: Robot, q: jax.Array) -> ArmTerms:
        """The trigonometric terms of ``q`` (7,) the step needs (:func:`~jaxmobman.kinematics.arm_terms`)."""
        return arm_terms(robot, q)

    def step(
        self,
        robot: Robot,
        gains: Gains,
        state: ControllerState,
        q: jax.Array,
        xi_dot_cmd: jax.Array,
        obstacles: jax.Array,
        mask: jax.Array,
        dt: float,
        arm: ArmTerms | None = None,
    ) -> tuple[ControllerState, ControlOutput]:
        """One control period.

        Args:
          q: (7,) measured configuration.
          xi_dot_cmd: (2,) [m/s] operator's velocity set-point, world frame.
          obstacles: (K, 2) [m] point obstacles; mask: (K,) bool, which of them exist.
          dt: control period [s].
          arm: :meth:`measure` of ``q`` when the caller has it already. The rollout computes it
            at the end of the previous step and carries it, so every sine and cosine of the
            step is evaluated once: XLA on CPU otherwise recomputes them inside every fused
            loop that reads them (several times per step).

        :meth:`law_terms` computes the paper's terms, :meth:`_finish` the alpha scaling and the
        control law.
        """
        law = self.law_terms(robot, gains, state, q, xi_dot_cmd, obstacles, mask, dt, arm)
        return self._finish(robot, gains, state, law, dt)

    def law_terms(
        self,
        robot: Robot,
        gains: Gains,
        state: ControllerState,
        q: jax.Array,
        xi_dot_cmd: jax.Array,
        obstacles: jax.Array,
        mask: jax.Array,
        dt: float,
        arm: ArmTerms | None = None,
    ) -> LawTerms:
        """Everything one control period computes before the alpha scaling (see :meth:`step`).

        The paper's terms are written here once, on the operations of the controller's
        linear-algebra ``form`` (:mod:`jaxmobman.linalg`): :data:`~jaxmobman.linalg.SCALAR` for
        this class (every small matrix as its scalar entries and every gradient derived by hand,
        so ``vmap`` over scenarios gives elementwise operations XLA fuses into a few vectorised
        loops), :data:`~jaxmobman.linalg.MATRIX` for :class:`ReferenceController` (matrices and
        ``jax.jacobian``); the tests check that both give the same trajectories.
        """
        form = self.form
        arm = self.measure(robot, q) if arm is None else arm
        xi = jnp.stack(end_effector_xy(q, arm))
        _, jstar, null = form.pseudo_inverse(robot, gains, q, arm)  # J̄* (Remark 1), I - J̄*J̄
        rows = form.rows(jstar)

        # Arbitration on the indicators (section 3), then the beta^3 blend of the potentials.
        items = self.constraints
        ctx = make_context(robot, gains, q, obstacles, mask, arm)
        ind = constraints.indicators(items, ctx)
        arb, weights = self._arbitrate(gains, state, ind, dt)
        p_all = constraints.potentials(items, ctx)
        default = len(items) - 1
        potential = add(*(weights[i] * p_all[i] for i in range(len(items))))
        safety = potential - weights[default] * p_all[default]

        # Set-point filter (eqs. 4-5); the speed cap needs J̄* d along the operator's direction.
        bounds = self.input_bounds(ctx)
        cmd = self.slow_towards_constraints(robot, gains, xi_dot_cmd, rows, bounds)
        raw_speed = safe_norm(cmd)
        rates = form.matvec(jstar, safe_div(cmd, raw_speed))
        filt, k_f = self._set_point(robot, gains, state, cmd, raw_speed, rates, safety, dt, rows, bounds)

        # Operational term (section 2.3): u_p = J̄* (xi_dot_f + W (xi_ref - xi)).
        nu = filt.xi_dot_f + gains.W * (state.filter.xi_ref - xi)
        u_p = form.matvec(jstar, nu)

        # Redundancy term (section 3): grad_n = ∇ᵀP S (I - J̄*J̄), P the blend of the potentials.
        def context_at(qq, arm_qq):
            return make_context(robot, gains, qq, obstacles, mask, arm_qq)

        grads = form.input_gradients(items, ctx, context_at)
        grad_n = form.vecmat(form.blend(weights, grads), null)

        # The obstacle's tangential component, and u_red = (I - J̄*J̄) u0.
        u_t, sign = self._tangential_input(robot, gains, state, ctx, weights, filt.xi_dot_f)
        u0 = -gains.K * grad_n + tangential_command(
            grad_n, u_t, gains.K, gains.tangential_gain, self._tangent_eps(gains)
        )
        u_red = form.matvec(null, u0)

        return LawTerms(
            filter=filt,
            arbitration=arb,
            weights=weights,
            tangent_sign=sign,
            u_p=u_p,
            u_red=u_red,
            k_f=k_f,
            potentials=p_all,
            potential=potential,
            indicators=ind,
            clearance=jnp.min(ctx.clearance),
            xi=xi,
            bounds=bounds,
            nu=nu,
        )

    def _tangential_input(self, robot, gains, state, ctx: Context, weights, xi_dot_f):
        r"""``(u_t, sign)``: the inputs (4,) that steer the platform along
        :math:`w_{obs}\sum_k |\varphi'(c_k)|\,t_k`, :math:`t_k = s_k\,\mathrm{rot}_{90}(n_k)`
        (:func:`platform_tangent_input`), and the sides :math:`s_k` (K,): chosen along the travel
        (:func:`~jaxmobman.potentials.choose_tangent_sign`) outside an obstacle's influence,
        frozen inside it. Zero with no obstacle constraint."""
        index = self._obstacle_index()
        if index is None:
            zero = jnp.zeros_like(ctx.q[0])
            return jnp.stack([zero] * 4), state.tangent_sign
        arm = ctx.arm
        speed_f = safe_norm(xi_dot_f)
        tx = jnp.where(speed_f > 1e-3, xi_dot_f[0], arm.c)
        ty = jnp.where(speed_f > 1e-3, xi_dot_f[1], arm.s)
        fresh = jnp.where(ctx.normal_x * ty - ctx.normal_y * tx >= 0.0, 1.0, -1.0)  # choose_tangent_sign
        sign = jnp.where(ctx.clearance < gains.obstacle_influence, state.tangent_sign, fresh)
        push = jnp.abs(self.constraints[index].slopes(ctx)) * sign
        w_obs = weights[index]
        v_t = (w_obs * ordered_sum(-push * ctx.normal_y), w_obs * ordered_sum(push * ctx.normal_x))
        return platform_tangent_input(v_t, (arm.c, arm.s), robot.platform_radius), sign

    # Pieces shared by the fast and the reference forms ------------------------------------------

    def _tangent_eps(self, gains: Gains) -> jax.Array | float:
        return gains.tangent_eps if self.regularised_tangent else 0.0

    @property
    def constraints(self) -> tuple:
        """The constraints in arbitration order: the paper's four
        (:data:`jaxmobman.potentials.CONSTRAINTS`), the joint-limit potentials as ``joint_barrier``
        and the manipulability indicator as ``arm_manipulability`` select, with
        ``extra_constraints`` before manipulability (the default constraint, last)."""
        return (
            ObstacleConstraint(),
            JointLimitConstraint(0, barrier=self.joint_barrier),
            JointLimitConstraint(1, barrier=self.joint_barrier),
            *self.extra_constraints,
            ManipulabilityConstraint(arm=self.arm_manipulability),
        )

    @property
    def priority_order(self) -> tuple[int, ...]:
        """``priority``, or the constraints' order when it is None: indices, highest first."""
        return tuple(range(len(self.constraints))) if self.priority is None else self.priority

    def _obstacle_index(self) -> int | None:
        """Index of the obstacle constraint (whose tangential component the law adds), or None."""
        found = [i for i, c in enumerate(self.constraints) if isinstance(c, ObstacleConstraint)]
        return found[0] if found else None

    def input_bounds(self, ctx: Context) -> tuple[jax.Array, jax.Array]:
        r"""The rated speeds damped by the safety constraints: ``(u_lower, u_upper)``, each (4,).

        The intersection of the constraints' velocity dampers
        (:meth:`~jaxmobman.constraints.ObstacleConstraint.damper`,
        :meth:`~jaxmobman.constraints.JointLimitConstraint.damper`): each input that approaches a
        safety constraint has its rated speed in that direction fall linearly from the activation
        threshold to 0 at ``obstacle_stop`` / ``joint_stop``.

        These are the velocity dampers of whole-body QP controllers, given to the paper's two
        mechanisms: the set-point filter (``directional_slowing``) and the :math:`\alpha` scaling
        (``damped_alpha``). With neither on they are never computed; the result is then
        :math:`\pm u_{max}`.
        """
        if not (self.directional_slowing or self.damped_alpha):
            return -ctx.robot.u_max, ctx.robot.u_max
        return tuple(constraints.input_bounds(self.constraints, ctx))

    def slow_towards_constraints(
        self, robot: Robot, gains: Gains, cmd: jax.Array, rows, bounds, scale: bool = True
    ) -> jax.Array:
        r"""A velocity set-point (2,) whose operational rates respect the damped rated speeds.

        ``rows``: the four rows of :math:`\bar J^\star` as (x, y) pairs; ``bounds`` from
        :meth:`input_bounds`. For v and each arm joint in turn, the rate
        :math:`\rho_i = r_i \cdot \dot\xi^*` the set-point asks of the input is (with ``scale``)
        multiplied by the share of its rated speed the constraint leaves in that direction,
        :math:`u^+_i/u_{max,i}` for :math:`\rho_i > 0` and :math:`|u^-_i|/u_{max,i}` for
        :math:`\rho_i < 0` (the paper's slowing of the operational movement as the potential
        rises, on the offending component alone), then clipped into ``speed_margin`` times the
        bounds (:func:`~jaxmobman.setpoint.set_rate`). So the part of the operator's motion that
        drives into a safety constraint falls from the activation threshold and is zero at the
        stop margin, with no floor, while the motion along the obstacle and away from it keeps
        its full speed. The identity when ``directional_slowing`` is off.
        """
        if not self.directional_slowing:
            return cmd
        lower, upper = gains.speed_margin * bounds[0], gains.speed_margin * bounds[1]
        out = (cmd[0], cmd[1])
        for i in (2, 0, 1):
            share_hi, share_lo = bounds[1][i] / robot.u_max[i], -bounds[0][i] / robot.u_max[i]

            def new_rate(rho, i=i, share_hi=share_hi, share_lo=share_lo):
                if scale:
                    rho = rho * jnp.where(rho > 0.0, share_hi, share_lo)
                return jnp.clip(rho, lower[i], upper[i])

            out = setpoint.set_rate(out, rows[i], new_rate)
        return jnp.stack(out)

    def _arbitrate(self, gains: Gains, state: ControllerState, ind: jax.Array, dt: float):
        on, off = constraints.thresholds(self.constraints, gains)
        arb = arbitration.step(
            state.arbitration, ind, on, off, dt, gains.transition_time, self.priority_order, self.switch_temperature
        )
        return arb, arbitration.blend_weights(arb)

    def _set_point(self, robot, gains, state, xi_dot_cmd, raw_speed, rates, safety, dt, rows, bounds):
        """The filter gain K_f (from the speed cap along J̄* d, alpha, the safety potential) and eqs. 4-5.

        With ``directional_slowing`` the safety constraints act on the set-point's direction
        (:meth:`slow_towards_constraints`), on the filter's input and on its output (which is its
        state: as the bounds tighten, the filtered set-point follows them rather than winding up),
        and K_f keeps only the alpha slowing."""
        cap = jnp.minimum(gains.xi_dot_max, setpoint.speed_cap_from_rates(rates, robot.u_max, gains.speed_margin))
        k_f = setpoint.speed_gain(
            raw_speed,
            cap,
            state.alpha,
            gains.alpha_max,
            jnp.zeros_like(safety) if self.directional_slowing else safety,
            gains.slow_alpha,
            gains.slow_potential,
            gains.speed_floor,
        )
        filt = setpoint.step(state.filter, xi_dot_cmd, k_f, gains.xi_ddot_max, gains.tau_min, dt)
        if self.directional_slowing:
            xi_dot_f = self.slow_towards_constraints(robot, gains, filt.xi_dot_f, rows, bounds, scale=False)
            filt = setpoint.FilterState(xi_dot_f=xi_dot_f, xi_ref=state.filter.xi_ref + dt * xi_dot_f)
        return filt, k_f

    def _finish(self, robot: Robot, gains: Gains, state: ControllerState, law: LawTerms, dt: float):
        """alpha scaling, the control law u = u_p + alpha u_red, the last guard, and the outputs."""
        u_p, u_red = law.u_p, law.u_red
        if self.damped_alpha:
            a_scale = alpha_scale(u_p, u_red, law.bounds[1], law.bounds[0])
        else:
            a_scale = alpha_scale(u_p, u_red, robot.u_max)
        alpha = jnp.minimum(a_scale, gains.alpha_max)
        if self.rated_acceleration:
            alpha = acceleration_alpha(alpha, u_p, u_red, state.u_prev, robot.u_dot_max * dt)
        # The control law of section 3: eq. 3 (redundant_solution) with u0 scaled by alpha, from the
        # two terms already computed, so the limits alpha_scale guarantees hold exactly for u.
        u = u_p + alpha * u_red
        ratio = jnp.max(jnp.abs(u) / robot.u_max)
        u_sent = u / jnp.maximum(ratio, 1.0)
        change = u_sent - state.u_prev
        accel_ratio = jnp.max(jnp.abs(change) / (robot.u_dot_max * dt))
        if self.acceleration_guard:
            # Between two commands within the rated speeds, so the result is too (a box is convex).
            u_sent = state.u_prev + change / jnp.maximum(accel_ratio, 1.0)
        new_state = ControllerState(
            filter=law.filter, arbitration=law.arbitration, alpha=alpha, tangent_sign=law.tangent_sign, u_prev=u_sent
        )
        out = ControlOutput(
            u=u_sent,
            u_p=u_p,
            u_red=u_red,
            alpha=alpha,
            alpha_scale=a_scale,
            u_ratio_raw=ratio,
            accel_ratio_raw=accel_ratio,
            active=law.arbitration.active,
            beta=law.arbitration.beta,
            weights=law.weights,
            potential=law.potential,
            potentials=law.potentials,
            indicators=law.indicators,
            clearance=law.clearance,
            xi=law.xi,
            xi_ref=state.filter.xi_ref,
            xi_dot_f=law.filter.xi_dot_f,
            k_f=law.k_f,
            infeasible=jnp.zeros((), bool),
        )
        return new_state, out


@dataclasses.dataclass(frozen=True)
class ReferenceController(PaperController):
    """The same controller as :class:`PaperController`, in the form the paper writes it.

    :meth:`~PaperController.law_terms` in :data:`~jaxmobman.linalg.MATRIX` form: J̄ (2, 4),
    J̄* (4, 2), S (7, 4), I - J̄*J̄ (4, 4) as matrices and ∇P by ``jax.jacobian`` of the
    constraints' potentials, where :class:`PaperController` writes every entry out and uses the
    hand-derived gradients. Slower under ``vmap`` on CPU (tiny matrices innermost); it is kept as
    the readable reference the fast form is tested against, and accepts a full (4, 4) ``Mx``
    through :func:`~jaxmobman.kinematics.weighted_pinv`.
    """

    form: ClassVar = linalg.MATRIX
