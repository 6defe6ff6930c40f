r"""The gains, the states and the equations of the paper's controller (sections 2.3, 3 and 4).

The controller itself, :class:`~jaxmobman.controllers.paper.PaperController` (and its matrix
form ``ReferenceController``), is in :mod:`jaxmobman.controllers.paper`; it is also importable
from here. This module holds what it is made of:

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

from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman import arbitration, setpoint
from jaxmobman._util import (
    _short,
    as_float_array,
    check_positive,
    is_concrete,
    pytree_dataclass,
    require,
    safe_div,
)
from jaxmobman.potentials import PotentialParams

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
        from jaxmobman.safe_files import read_json

        path = Path(path)
        # NaN and Infinity parse, to be refused by the field they are in.
        data = read_json(path, MAX_GAINS_FILE_BYTES, what="a gains file (gains.json, a few KB)", allow_constants=True)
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


_MOVED = ("FIXES", "PaperController", "ReferenceController")


def __getattr__(name: str):
    # The controller classes live in jaxmobman.controllers.paper (which imports this module).
    if name in _MOVED:
        from jaxmobman.controllers import paper

        return getattr(paper, name)
    raise AttributeError(f"module 'jaxmobman.control' has no attribute {name!r}")
