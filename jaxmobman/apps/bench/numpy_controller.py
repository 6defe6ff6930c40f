"""The full controller and kinematic plant of jaxmobman written as vectorised NumPy, for the benchmark.

Two forms of the same arithmetic as ``jaxmobman.PaperController.original()`` (the 2006 form, every
fix of ``jaxmobman.FIXES`` off) + ``jaxmobman.KinematicPlant``
(every constraint, the arbitration with beta^3 blending, the set-point filter, alpha scaling, the
last guard, five PI actuator substeps with the exact unicycle step):

- :func:`rollout_unrolled`: a loop over time, every quantity an (N,) array over scenarios, each
  small vector and matrix written out as its scalar entries (the fastest NumPy form found here);
- :func:`rollout_matrix`: a loop over time with per-scenario matrices ((N, 2, 4) J̄, (N, 4, 2) J̄*,
  (N, 4, 4) null-space projector, (N, 7, 4) S) and batched ``matmul`` / ``einsum``; with N = 1 it
  is also the per-step Python loop of a simple simulator.

This is a transliteration, not an independent implementation: :func:`rollout_unrolled` follows
the scalar form of ``PaperController.law_terms`` line by line (same formulas, same order), and
:func:`rollout_matrix` the matrix form of ``ReferenceController``. It only reads the parameters
from jaxmobman's objects. Its purpose is a baseline for throughput on the same arithmetic; the
agreement test in ``tests/test_benchmarks.py`` checks that the transliteration is faithful (so the
timing compares like with like). It does not validate the controller: a mistake copied into both
would pass. The independent checks of the controller are the paper's equations against autodiff
and the matrix form (``tests/test_fast_path.py``, ``tests/test_control.py``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

FAR = 1e3  # clearance of a masked obstacle [m]
UNBOUNDED = 1e9  # alpha_scale when u_red = 0


@dataclasses.dataclass(frozen=True)
class Params:
    """Robot, gains, plant and priority as plain floats (read once from jaxmobman's objects)."""

    l1: float
    l2: float
    m0: float
    m1: float
    r: float
    b: float
    radius: float
    limits: np.ndarray  # (2, 2)
    u_max: np.ndarray  # (4,)
    u_dot_max: np.ndarray  # (4,)
    gains: dict
    substeps: int
    motor_tau: float
    kp: float
    ki: float
    accel_headroom: float
    drive_headroom: float
    priority: tuple[int, ...]
    dtype: type

    @classmethod
    def from_jaxmobman(cls, robot, gains, plant, controller, dtype=np.float32) -> Params:
        on = [name for name, value in controller.fixes().items() if value]
        if on:
            raise ValueError(f"the NumPy baseline is the 2006 form: {on} must be off (PaperController.original())")
        if controller.extra_constraints:
            raise ValueError("the NumPy baseline has the paper's four constraints only (no extra_constraints)")
        g = {k: np.asarray(v, dtype) for k, v in gains.to_dict().items()}
        return cls(
            l1=float(robot.link_lengths[0]),
            l2=float(robot.link_lengths[1]),
            m0=float(robot.arm_mount[0]),
            m1=float(robot.arm_mount[1]),
            r=float(robot.wheel_radius),
            b=float(robot.half_track),
            radius=float(robot.platform_radius),
            limits=np.asarray(robot.joint_limits, dtype),
            u_max=np.asarray(robot.u_max, dtype),
            u_dot_max=np.asarray(robot.u_dot_max, dtype),
            gains=g,
            substeps=plant.substeps,
            motor_tau=plant.motor_tau,
            kp=plant.kp,
            ki=plant.ki,
            accel_headroom=plant.accel_headroom,
            drive_headroom=plant.drive_headroom,
            priority=controller.priority_order,
            dtype=dtype,
        )


def _safe_sqrt(x):
    return np.where(x > 1e-12, np.sqrt(np.maximum(x, 1e-12)), 0.0)


def _safe_div(num, den, tiny=1e-12):
    ok = np.abs(den) > tiny
    return np.where(ok, num / np.where(ok, den, 1.0), 0.0)


# --------------------------------------------------------------------------------------------------
# Pieces that are elementwise over scenarios in both forms
# --------------------------------------------------------------------------------------------------


def _potentials(p: Params, q, arm, obs, mask):
    """Potentials (4 arrays (N,)), their non-zero partials and the obstacle geometry."""
    g = p.gains
    dx = q[:, 2:3] - obs[..., 0]
    dy = q[:, 3:4] - obs[..., 1]
    dist = _safe_sqrt(dx * dx + dy * dy)
    nx, ny = _safe_div(dx, dist), _safe_div(dy, dist)
    clearance = np.where(mask, dist - p.radius, FAR)
    d0 = g["obstacle_influence"]
    x = np.maximum(d0 - clearance, 0.0) / d0
    slope = -(x * x)
    p_obs = np.sum(d0 / 3.0 * x**3, axis=1)
    d_obs = (np.sum(slope * nx, axis=1), np.sum(slope * ny, axis=1))
    p_j, d_j = [], []
    for j in range(2):
        lo, hi = p.limits[j]
        half = 0.5 * (hi - lo)
        s = (q[:, j] - 0.5 * (lo + hi)) / half
        room = 1.0 - s * s
        den = np.maximum(room, 0.05)
        p_j.append(s * s / den)
        d_j.append(2.0 * s / np.where(room > 0.05, den * den, 0.05) / half)
    c, s, mx, my, l1x, l1y, l2x, l2y = arm
    ex, ey = l1x + l2x, l1y + l2y
    exh, l2xh = ex * s - ey * c, l2x * s - l2y * c
    edm, l2dm = ex * mx + ey * my, l2x * mx + l2y * my
    l1l2 = l1x * l2x + l1y * l2y
    minors = (
        l1x * l2y - l1y * l2x,
        -(ex * c + ey * s),
        ex * my - ey * mx,
        -(l2x * c + l2y * s),
        l2x * (my + l1y) - l2y * (mx + l1x),
        (mx + ex) * c + (my + ey) * s,
    )
    dm1 = (0.0, -exh, -edm, -l2xh, -l2dm, exh)
    dm2 = (l1l2, -l2xh, -l2dm, -l2xh, -l2dm - l1l2, l2xh)
    det = sum(m * m for m in minors)
    wb = minors[0]
    eps = 1e-4
    p_w = -0.5 * np.log(det + eps) - 0.5 * np.log(wb * wb + eps)
    dd = [2.0 * sum(m * d for m, d in zip(minors, dm)) for dm in (dm1, dm2)]
    d_w = (-0.5 * dd[0] / (det + eps), -0.5 * dd[1] / (det + eps) - wb * l1l2 / (wb * wb + eps))
    return (p_obs, p_j[0], p_j[1], p_w), d_obs, d_j, d_w, _safe_sqrt(det), clearance, nx, ny, slope


def _arm(p: Params, q):
    th = q[:, 4]
    a1 = th + q[:, 0]
    a2 = a1 + q[:, 1]
    c, s = np.cos(th), np.sin(th)
    return (
        c,
        s,
        c * p.m0 - s * p.m1,
        s * p.m0 + c * p.m1,
        p.l1 * np.cos(a1),
        p.l1 * np.sin(a1),
        p.l2 * np.cos(a2),
        p.l2 * np.sin(a2),
    )


def _arbitrate(p: Params, st, ind, dt):
    g = p.gains
    on = np.array([g["obstacle_on"], g["joint_margin_on"], g["joint_margin_on"], g["manipulability_on"]])
    off = np.array([g["obstacle_off"], g["joint_margin_off"], g["joint_margin_off"], g["manipulability_off"]])
    wanting = np.where(st["wanting"], ind < off, ind < on)
    wanting[:, 3] = True
    chosen = np.full(ind.shape[0], 3)
    for idx in reversed(p.priority):
        chosen = np.where(wanting[:, idx], idx, chosen)
    switched = chosen != st["active"]
    advanced = np.minimum(st["beta"] + dt / g["transition_time"], 1.0)
    eye = np.eye(4, dtype=p.dtype)
    b3 = advanced[:, None] ** 3
    blend_now = b3 * eye[st["active"]] + (1.0 - b3) * st["blend_from"]
    blend_from = np.where(switched[:, None], blend_now, st["blend_from"])
    beta = np.where(switched, 0.0, advanced)
    b3 = beta[:, None] ** 3
    weights = b3 * eye[chosen] + (1.0 - b3) * blend_from
    st.update(wanting=wanting, active=chosen, blend_from=blend_from, beta=beta)
    return weights


def _set_point(p: Params, st, cmd, rates, safety, dt):
    """K_f from the speed cap along J̄* d (rates (N, 4)), then eqs. 4-5."""
    g = p.gains
    raw = _safe_sqrt(np.sum(cmd * cmd, axis=1))
    per = np.abs(rates)
    ratio = np.where(per > 1e-9, g["speed_margin"] * p.u_max / np.where(per > 1e-9, per, 1.0), np.inf)
    cap = np.minimum(g["xi_dot_max"], np.min(ratio, axis=1))
    ka = np.clip(st["alpha"] / (g["slow_alpha"] * g["alpha_max"]), 0.0, 1.0)
    kp = 1.0 / (1.0 + np.maximum(safety, 0.0) / g["slow_potential"])
    capv = np.maximum(ka * kp, g["speed_floor"]) * cap
    k_f = np.where(raw > capv, _safe_div(capv, raw), 1.0)
    err = k_f[:, None] * cmd - st["vf"]
    tau = np.maximum(_safe_sqrt(np.sum(err * err, axis=1)) / g["xi_ddot_max"], g["tau_min"])
    ref_old = st["ref"]
    st["vf"] = st["vf"] + err * (-np.expm1(-dt / tau))[:, None]
    st["ref"] = ref_old + dt * st["vf"]
    return ref_old


def _tangential(p: Params, st, arm, w_obs, clearance, nx, ny, slope):
    """u_t (N, 4): the tangential field sum_k |phi'| s_k rot90(n_k) as unicycle inputs."""
    c, s = arm[0], arm[1]
    vf = st["vf"]
    moving = _safe_sqrt(np.sum(vf * vf, axis=1)) > 1e-3
    tx, ty = np.where(moving, vf[:, 0], c), np.where(moving, vf[:, 1], s)
    fresh = np.where(nx * ty[:, None] - ny * tx[:, None] >= 0.0, 1.0, -1.0)
    st["sign"] = np.where(clearance < p.gains["obstacle_influence"], st["sign"], fresh)
    push = np.abs(slope) * st["sign"]
    vtx = w_obs * np.sum(-push * ny, axis=1)
    vty = w_obs * np.sum(push * nx, axis=1)
    zero = np.zeros_like(vtx)
    return np.stack([zero, zero, c * vtx + s * vty, (c * vty - s * vtx) / p.radius], axis=1)


def _redundancy_input(p: Params, grad_n, u_t):
    """u0 = -K grad_n + the tangential part with its first-order effect on P removed."""
    k = p.gains["K"]
    ut = p.gains["tangential_gain"] * k * u_t
    kg = k * grad_n
    ut = ut - _safe_div(np.sum(grad_n * ut, axis=1), np.sum(grad_n * kg, axis=1), 1e-20)[:, None] * kg
    return -k * grad_n + ut


def _finish(p: Params, st, u_p, u_red):
    moving = np.abs(u_red) > 1e-12
    room = p.u_max * np.sign(u_red) - u_p
    ratio = np.where(moving, np.maximum(room / np.where(moving, u_red, 1.0), 0.0), UNBOUNDED)
    a_scale = np.minimum(np.min(ratio, axis=1), UNBOUNDED)
    alpha = np.minimum(a_scale, p.gains["alpha_max"])
    u = u_p + alpha[:, None] * u_red
    over = np.max(np.abs(u) / p.u_max, axis=1)
    st["alpha"] = alpha
    return u / np.maximum(over, 1.0)[:, None]


def _plant(p: Params, st, u, dt):
    h = dt / p.substeps
    decay = math.exp(-h / p.motor_tau)
    r, b = p.r, p.b
    wheel_speed = (p.u_max[2] + b * p.u_max[3]) / r
    wheel_accel = (p.u_dot_max[2] + b * p.u_dot_max[3]) / r
    rated = np.array([p.u_max[0], p.u_max[1], wheel_speed, wheel_speed])
    accel = np.array([p.u_dot_max[0], p.u_dot_max[1], wheel_accel, wheel_accel])
    ref = np.stack([u[:, 0], u[:, 1], (u[:, 2] + b * u[:, 3]) / r, (u[:, 2] - b * u[:, 3]) / r], axis=1)
    c_max = p.drive_headroom * rated
    z_max = 0.5 * rated / p.ki
    dw = p.accel_headroom * accel * h
    q, speed, integ = st["q"].copy(), st["speed"], st["integral"]
    for _ in range(p.substeps):
        err = ref - speed
        integ = np.clip(integ + err * h, -z_max, z_max)
        command = np.clip(ref + p.kp * err + p.ki * integ, -c_max, c_max)
        speed = speed + np.clip((command - speed) * (1.0 - decay), -dw, dw)
        v = 0.5 * r * (speed[:, 2] + speed[:, 3])
        om = 0.5 * r * (speed[:, 2] - speed[:, 3]) / b
        half = 0.5 * om * h
        chord = v * h * np.sinc(half / np.pi)
        mid = q[:, 4] + half
        q[:, 2] += chord * np.cos(mid)
        q[:, 3] += chord * np.sin(mid)
        q[:, 4] += om * h
        q[:, 0:2] += speed[:, 0:2] * h
        q[:, 5:7] += speed[:, 2:4] * h
    st.update(q=q, speed=speed, integral=integ)


def _init(p: Params, q0, n_obstacles):
    n = q0.shape[0]
    dtype = q0.dtype
    arm = _arm(p, q0)
    xi0 = np.stack([q0[:, 2] + arm[2] + arm[4] + arm[6], q0[:, 3] + arm[3] + arm[5] + arm[7]], axis=1)
    one_hot = np.zeros((n, 4), dtype)
    one_hot[:, 3] = 1.0
    return {
        "q": q0.copy(),
        "speed": np.zeros((n, 4), dtype),
        "integral": np.zeros((n, 4), dtype),
        "vf": np.zeros((n, 2), dtype),
        "ref": xi0,
        "wanting": one_hot > 0,
        "active": np.full(n, 3),
        "blend_from": one_hot,
        "beta": np.ones(n, dtype),
        "alpha": np.zeros(n, dtype),
        "sign": np.ones((n, n_obstacles), dtype),
    }


# --------------------------------------------------------------------------------------------------
# The two forms of the controller step
# --------------------------------------------------------------------------------------------------


def _step_unrolled(p: Params, st, cmd, obs, mask, dt):
    g = p.gains
    q = st["q"]
    arm = _arm(p, q)
    c, s, mx, my, l1x, l1y, l2x, l2y = arm
    xi = (q[:, 2] + mx + l1x + l2x, q[:, 3] + my + l1y + l2y)
    j0 = (-l1y - l2y, l1x + l2x)
    cols = (j0, (-l2y, l2x), (c, s), (j0[0] - my, j0[1] + mx))
    inv_m = [1.0 / g["Mx"][k] for k in range(4)]
    bk = [(inv_m[k] * cols[k][0], inv_m[k] * cols[k][1]) for k in range(4)]
    a00 = sum(bk[k][0] * cols[k][0] for k in range(4))
    a01 = sum(bk[k][0] * cols[k][1] for k in range(4))
    a11 = sum(bk[k][1] * cols[k][1] for k in range(4))
    radius = _safe_sqrt(0.25 * (a00 - a11) ** 2 + a01 * a01)
    sigma2 = np.maximum(0.5 * (a00 + a11) - radius, 0.0)
    lam2 = (g["pinv_damping"] * np.clip(1.0 - sigma2 / g["pinv_sigma_floor"] ** 2, 0.0, 1.0)) ** 2
    a00, a11 = a00 + lam2, a11 + lam2
    inv_det = 1.0 / (a00 * a11 - a01 * a01)
    rows = [((bx * a11 - by * a01) * inv_det, (by * a00 - bx * a01) * inv_det) for bx, by in bk]
    null = [[float(i == j) - (rows[i][0] * cols[j][0] + rows[i][1] * cols[j][1]) for j in range(4)] for i in range(4)]

    pots, d_obs, d_j, d_w, w, clearance, nx, ny, slope = _potentials(p, q, arm, obs, mask)
    m1 = np.minimum(q[:, 0] - p.limits[0, 0], p.limits[0, 1] - q[:, 0])
    m2 = np.minimum(q[:, 1] - p.limits[1, 0], p.limits[1, 1] - q[:, 1])
    ind = np.stack([np.min(clearance, axis=1), m1, m2, w], axis=1)
    weights = _arbitrate(p, st, ind, dt)
    wo, w1, w2, wm = weights[:, 0], weights[:, 1], weights[:, 2], weights[:, 3]
    potential = wo * pots[0] + w1 * pots[1] + w2 * pots[2] + wm * pots[3]

    raw = _safe_sqrt(cmd[:, 0] ** 2 + cmd[:, 1] ** 2)
    dx, dy = _safe_div(cmd[:, 0], raw), _safe_div(cmd[:, 1], raw)
    rates = np.stack([r0 * dx + r1 * dy for r0, r1 in rows], axis=1)
    ref_old = _set_point(p, st, cmd, rates, potential - wm * pots[3], dt)
    ex = st["vf"][:, 0] + g["W"][0] * (ref_old[:, 0] - xi[0])
    ey = st["vf"][:, 1] + g["W"][1] * (ref_old[:, 1] - xi[1])
    u_p = np.stack([r0 * ex + r1 * ey for r0, r1 in rows], axis=1)

    gs = (w1 * d_j[0] + wm * d_w[0], w2 * d_j[1] + wm * d_w[1], wo * (d_obs[0] * c + d_obs[1] * s))
    grad_n = np.stack([gs[0] * null[0][j] + gs[1] * null[1][j] + gs[2] * null[2][j] for j in range(4)], axis=1)
    u0 = _redundancy_input(p, grad_n, _tangential(p, st, arm, wo, clearance, nx, ny, slope))
    u_red = np.stack([sum(null[i][j] * u0[:, j] for j in range(4)) for i in range(4)], axis=1)
    return _finish(p, st, u_p, u_red)


def _step_matrix(p: Params, st, cmd, obs, mask, dt):
    g = p.gains
    q = st["q"]
    n = q.shape[0]
    arm = _arm(p, q)
    c, s, mx, my, l1x, l1y, l2x, l2y = arm
    mount, link1, link2 = np.stack([mx, my], 1), np.stack([l1x, l1y], 1), np.stack([l2x, l2y], 1)
    xi = q[:, 2:4] + mount + link1 + link2

    def perp(v):
        return np.stack([-v[:, 1], v[:, 0]], axis=1)

    d_qb2 = perp(link2)
    d_qb1 = perp(link1) + d_qb2
    jbar = np.stack([d_qb1, d_qb2, np.stack([c, s], 1), perp(mount) + d_qb1], axis=2)  # (N, 2, 4)
    b = np.transpose(jbar, (0, 2, 1)) / g["Mx"][None, :, None]  # (N, 4, 2)
    a = jbar @ b  # (N, 2, 2)
    radius = _safe_sqrt(0.25 * (a[:, 0, 0] - a[:, 1, 1]) ** 2 + a[:, 0, 1] * a[:, 1, 0])
    sigma2 = np.maximum(0.5 * (a[:, 0, 0] + a[:, 1, 1]) - radius, 0.0)
    lam2 = (g["pinv_damping"] * np.clip(1.0 - sigma2 / g["pinv_sigma_floor"] ** 2, 0.0, 1.0)) ** 2
    jstar = b @ np.linalg.inv(a + lam2[:, None, None] * np.eye(2, dtype=p.dtype))  # (N, 4, 2)
    null = np.eye(4, dtype=p.dtype) - jstar @ jbar  # (N, 4, 4)
    s_mat = np.zeros((n, 7, 4), p.dtype)
    s_mat[:, 0, 0] = s_mat[:, 1, 1] = s_mat[:, 4, 3] = 1.0
    s_mat[:, 2, 2], s_mat[:, 3, 2] = c, s
    s_mat[:, 5, 2] = s_mat[:, 6, 2] = 1.0 / p.r
    s_mat[:, 5, 3], s_mat[:, 6, 3] = p.b / p.r, -p.b / p.r

    pots, d_obs, d_j, d_w, w, clearance, nx, ny, slope = _potentials(p, q, arm, obs, mask)
    margin = np.minimum(q[:, 0:2] - p.limits[:, 0], p.limits[:, 1] - q[:, 0:2])
    ind = np.stack([np.min(clearance, axis=1), margin[:, 0], margin[:, 1], w], axis=1)
    weights = _arbitrate(p, st, ind, dt)
    p_all = np.stack(pots, axis=1)
    potential = np.sum(weights * p_all, axis=1)
    grads = np.zeros((n, 4, 7), p.dtype)  # dP_i/dq
    grads[:, 0, 2], grads[:, 0, 3] = d_obs
    grads[:, 1, 0], grads[:, 2, 1] = d_j
    grads[:, 3, 0], grads[:, 3, 1] = d_w
    grad_p = np.einsum("nc,ncq->nq", weights, grads)

    raw = _safe_sqrt(np.sum(cmd * cmd, axis=1))
    d = _safe_div(cmd, raw[:, None])
    rates = np.einsum("nij,nj->ni", jstar, d)
    ref_old = _set_point(p, st, cmd, rates, potential - weights[:, 3] * p_all[:, 3], dt)
    u_p = np.einsum("nij,nj->ni", jstar, st["vf"] + g["W"] * (ref_old - xi))
    grad_n = np.einsum("nq,nqk,nkj->nj", grad_p, s_mat, null)
    u0 = _redundancy_input(p, grad_n, _tangential(p, st, arm, weights[:, 0], clearance, nx, ny, slope))
    u_red = np.einsum("nij,nj->ni", null, u0)
    return _finish(p, st, u_p, u_red)


def _rollout(step, p: Params, joystick, obstacles, mask, q0, dt, record: bool):
    st = _init(p, q0, obstacles.shape[1])
    qs, us = [], []
    for t in range(joystick.shape[1]):
        if record:
            qs.append(st["q"].copy())
        u = step(p, st, joystick[:, t], obstacles, mask, dt)
        if record:
            us.append(u)
        _plant(p, st, u, dt)
    if record:
        return np.stack(qs, axis=1), np.stack(us, axis=1)
    return st["q"], None


def rollout_unrolled(p: Params, joystick, obstacles, mask, q0, dt, record: bool = False):
    """Run N scenarios (arrays in the scenario-file layout); returns ``(q, u)``: (N, T, 7) and
    (N, T, 4) when ``record``, else the final q (N, 7) and None."""
    return _rollout(_step_unrolled, p, joystick, obstacles, mask, q0, dt, record)


def rollout_matrix(p: Params, joystick, obstacles, mask, q0, dt, record: bool = False):
    """:func:`rollout_unrolled` in the per-scenario matrix form."""
    return _rollout(_step_matrix, p, joystick, obstacles, mask, q0, dt, record)
