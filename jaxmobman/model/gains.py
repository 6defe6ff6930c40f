"""The controller's gains (a validated pytree) and their JSON files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxmobman.core.checks import as_float_array, check_positive, is_concrete, require, short_text
from jaxmobman.core.pytree import pytree_dataclass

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
      tangent_eps: () scale of ``|g|`` below which the regularised tangential component stops
        removing its first-order effect on P (keeps it continuous and bounded as g -> 0).
      qp_task_weight: () [1/(m/s)² per unit of the Mx-weighted input norm] weight of the task
        slack in the whole-body QP controllers (:mod:`jaxmobman.controllers.wholebody`): the larger, the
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
            raise ValueError(f"{source}: unknown gains {short_text(unknown)}; expected only {list(_GAIN_SHAPES)}")
        try:
            return cls(**data)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> Gains:
        """Read a ``gains.json`` file; errors name the file and the offending key."""
        from jaxmobman.runtime.safe_files import read_json

        path = Path(path)
        # NaN and Infinity parse, to be refused by the field they are in.
        data = read_json(path, MAX_GAINS_FILE_BYTES, what="a gains file (gains.json, a few KB)", allow_constants=True)
        return cls.from_dict(data, source=str(path))
