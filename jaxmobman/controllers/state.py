"""What every controller carries and returns: its state, its output, the law's terms."""

from __future__ import annotations

from typing import NamedTuple

import jax

from jaxmobman.model import arbitration, setpoint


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
