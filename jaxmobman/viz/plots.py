"""Paper-style figures (matplotlib, headless-safe): the speed set-point figure (paper Fig. 4) and
the planar view of the mission (paper Fig. 5), from a :class:`~jaxmobman.sim.rollout.Trajectory`."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt  # no backend forced: Agg on a headless machine, inline in notebooks
import numpy as np

from jaxmobman.constraints.names import CONSTRAINTS

_COLOURS = {
    "obstacle": "tab:green",
    "joint_limit_qb1": "tab:orange",
    "joint_limit_qb2": "tab:purple",
    "manipulability": "0.85",
}


def interval_errors(values, intervals) -> np.ndarray:
    """Error-bar lengths (2, n) below and above ``values`` (n,) of their ``intervals`` (n, 2), never
    negative (a Wilson bound computed apart may round past a rate of 0 or 1)."""
    values, intervals = np.asarray(values, float), np.asarray(intervals, float).reshape(-1, 2)
    return np.maximum(np.stack([values - intervals[:, 0], intervals[:, 1] - values]), 0.0)


def active_spans(active: np.ndarray, index: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` step ranges where constraint ``index`` is active."""
    on = np.concatenate([[False], np.asarray(active) == index, [False]])
    edges = np.flatnonzero(np.diff(on.astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def speed_setpoint_figure(traj, dt: float, path: str | Path | None = None, constraint_names=CONSTRAINTS):
    r"""Paper Fig. 4: commanded vs filtered operational speed norm, obstacle-avoidance spans shaded,
    and the components of :math:`e_f = \dot\xi^* - \dot\xi^*_f` (``constraint_names``: the
    controller's constraints, which name the values of ``traj.active``)."""
    t = np.arange(np.asarray(traj.active).shape[0]) * dt
    raw = np.linalg.norm(np.asarray(traj.xi_dot_raw), axis=1)
    filt = np.linalg.norm(np.asarray(traj.xi_dot_f), axis=1)
    e_f = np.asarray(traj.xi_dot_raw) - np.asarray(traj.xi_dot_f)
    fig, (ax1, ax2, ax3) = plt.subplots(
        3, 1, figsize=(10, 7.5), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.2]}
    )
    spans = active_spans(np.asarray(traj.active), constraint_index(constraint_names, "obstacle"))
    for ax in (ax1, ax2):
        for k, (a, b) in enumerate(spans):
            ax.axvspan(
                a * dt,
                b * dt,
                color="tab:green",
                alpha=0.15,
                lw=0,
                label="obstacle avoidance active" if (k == 0 and ax is ax1) else None,
            )
    ax1.plot(t, raw, color="tab:blue", lw=1.2, label=r"$\|\dot\xi^*\|$ joystick set-point")
    ax1.plot(t, filt, color="tab:red", lw=1.2, label=r"$\|\dot\xi^*_f\|$ filtered set-point")
    ax1.set_ylabel("operational speed [m/s]")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title(f"Speed set-point filtering ({len(spans)} obstacle-avoidance spans)")
    ax2.plot(t, e_f[:, 0], lw=1.0, label=r"$e_{f,x}$")
    ax2.plot(t, e_f[:, 1], lw=1.0, label=r"$e_{f,y}$")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_ylabel(r"$e_f=\dot\xi^*-\dot\xi^*_f$ [m/s]")
    ax2.legend(loc="upper right", fontsize=8)
    ax3.plot(t, np.asarray(traj.alpha), color="k", lw=1.0, label=r"$\alpha$")
    ax3.plot(t, np.asarray(traj.k_f), color="tab:red", lw=1.0, label=r"$K_f$")
    ax3.set_ylabel("scaling")
    ax3.set_xlabel("time [s]")
    ax3.legend(loc="lower right", fontsize=8, ncol=2)
    ax3.set_ylim(-0.05, 1.1 * max(1.0, float(np.max(np.asarray(traj.alpha)))))
    fig.tight_layout()
    return _finish(fig, path)


def planar_view_figure(
    traj,
    obstacles,
    mask=None,
    robot=None,
    path: str | Path | None = None,
    grid: float = 0.5,
    snapshots: int = 8,
    ax=None,
    title: str | None = None,
):
    """Paper Fig. 5: end-effector path (blue), platform path (red), obstacles (green points) on a
    ``grid`` [m] grid, with a few snapshots of the platform disc and the arm."""
    q = np.asarray(traj.q)
    xi = np.asarray(traj.xi)
    obstacles = np.asarray(obstacles)
    mask = np.ones(len(obstacles), bool) if mask is None else np.asarray(mask)
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(9, 8))
    else:
        fig = ax.figure
    ax.plot(xi[:, 0], xi[:, 1], color="tab:blue", lw=1.3, label="end-effector path")
    ax.plot(q[:, 2], q[:, 3], color="tab:red", lw=1.3, label="platform path (O_p)")
    ax.scatter(obstacles[mask, 0], obstacles[mask, 1], color="tab:green", s=30, zorder=5, label="obstacles")
    if robot is not None and snapshots:
        from jaxmobman.model.kinematics import arm_vectors

        radius = float(robot.platform_radius)
        for i in np.linspace(0, len(q) - 1, snapshots).astype(int):
            mount, l1, l2, heading = (np.asarray(v) for v in arm_vectors(robot, q[i]))
            c = q[i, 2:4]
            ax.add_patch(plt.Circle(c, radius, fill=False, color="tab:red", alpha=0.35, lw=0.8))
            ax.plot(
                [c[0], c[0] + radius * heading[0]],
                [c[1], c[1] + radius * heading[1]],
                color="tab:red",
                alpha=0.5,
                lw=0.8,
            )
            pts = np.array([c, c + mount, c + mount + l1, c + mount + l1 + l2])
            ax.plot(pts[:, 0], pts[:, 1], color="0.3", alpha=0.6, lw=1.0, marker="o", ms=2)
    lo = np.minimum(np.min(np.vstack([xi, q[:, 2:4]]), 0), np.min(obstacles[mask], 0) if mask.any() else np.inf)
    hi = np.maximum(np.max(np.vstack([xi, q[:, 2:4]]), 0), np.max(obstacles[mask], 0) if mask.any() else -np.inf)
    lo, hi = np.floor(lo / grid - 1) * grid, np.ceil(hi / grid + 1) * grid
    ax.set_xticks(np.arange(lo[0], hi[0] + grid / 2, grid))
    ax.set_yticks(np.arange(lo[1], hi[1] + grid / 2, grid))
    ax.tick_params(labelsize=7)
    for label in ax.get_xticklabels()[1::2] + ax.get_yticklabels()[1::2]:
        label.set_visible(False)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"Planar view of the mission (grid {grid} x {grid} m)")
    ax.legend(loc="best", fontsize=8)
    if own:
        fig.tight_layout()
        return _finish(fig, path)
    return fig


def constraint_timeline_figure(traj, dt: float, path: str | Path | None = None, constraint_names=CONSTRAINTS):
    """Which constraint is active over time, with the transition progress beta."""
    active = np.asarray(traj.active)
    t = np.arange(active.shape[0]) * dt
    fig, ax = plt.subplots(figsize=(10, 2.8))
    for i, name in enumerate(constraint_names):
        colour = _COLOURS.get(name, f"C{i}")
        for a, b in active_spans(active, i):
            ax.axvspan(a * dt, b * dt, color=colour, alpha=0.6, lw=0)
        ax.plot([], [], color=colour, lw=6, label=name)
    ax.plot(t, np.asarray(traj.beta), color="k", lw=1.0, label=r"$\beta$")
    ax.set_xlabel("time [s]")
    ax.set_ylim(0, 1.05)
    ax.legend(loc="lower right", fontsize=7, ncol=5)
    fig.tight_layout()
    return _finish(fig, path)


def constraint_index(names, name: str) -> int:
    """Position of constraint ``name`` in ``names`` (-1, matching no step, when absent)."""
    return list(names).index(name) if name in names else -1


def _finish(fig, path):
    if path is not None:
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig


_METHOD_COLOURS = {
    "grad": "tab:blue",
    "grad_clip": "tab:purple",
    "grad_switch": "tab:cyan",
    "smoothed": "tab:green",
    "cmaes": "tab:red",
    "random": "tab:gray",
}


def tuning_curves_figure(histories: dict, path: str | Path | None = None):
    """Validation loss and success rate (with its 95 % interval) against the training rollouts
    spent, one curve per tuning run (``{label: history}`` as written to ``history.json``)."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for label, history in histories.items():
        records = history["records"]
        x = np.array([r["rollouts"] for r in records], float)
        loss = np.array([r["val_loss"] for r in records])
        best = np.minimum.accumulate(loss)
        colour = _METHOD_COLOURS.get(label, _METHOD_COLOURS.get(history["config"]["method"]))
        ax1.plot(x, loss, ".", color=colour, alpha=0.35)
        ax1.plot(x, best, "-", color=colour, label=f"{label} (best so far)")
        success = np.array([r["val_success_rate"] for r in records])
        lo = np.array([r["val_success_ci95"][0] for r in records])
        hi = np.array([r["val_success_ci95"][1] for r in records])
        ax2.plot(x, success, "-", color=colour, label=label)
        ax2.fill_between(x, lo, hi, color=colour, alpha=0.12)
    ax1.set_xscale("symlog", linthresh=100)
    ax1.set_xlabel("training scenario rollouts")
    ax1.set_ylabel("validation surrogate loss")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ax2.set_xscale("symlog", linthresh=100)
    ax2.set_xlabel("training scenario rollouts")
    ax2.set_ylabel("validation success rate (95 % interval)")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path)


def study_curves_figure(runs: list[dict], path: str | Path | None = None):
    """Held-out learning curves of a tuning study (:func:`jaxmobman.studies.tuning_seeds.run_study`): the
    held-out loss of each method's best-so-far gains, over the defaults' held-out loss on the same
    set (so the seeds' different sets share one scale), against the training rollouts; a row of
    panels per parameter set, a column per budget, a thin line per seed and method and, where a
    method's seeds were validated at the same rollouts, a thick one for their mean."""
    sets = sorted({r["set"] for r in runs}, key=str)
    budgets = sorted({r["iterations"] for r in runs})
    fig, axes = plt.subplots(len(sets), len(budgets), figsize=(5.2 * len(budgets), 4.2 * len(sets)), squeeze=False)
    panels = [(ax, label, its) for row, label in zip(axes, sets) for ax, its in zip(row, budgets)]
    for ax, label, its in panels:
        seeds: dict[str, list] = {}
        for run in (r for r in runs if (r["set"], r["iterations"]) == (label, its)):
            defaults = run["result"]["table"]["defaults"]["loss"]
            for method, curve in run["curves"].items():
                x = [p["rollouts"] for p in curve]
                y = [p["test_loss"] / defaults for p in curve]
                seeds.setdefault(method, []).append((x, y))
                ax.plot(x, y, "-", color=_METHOD_COLOURS.get(method), alpha=0.25, lw=0.8, drawstyle="steps-post")
        for method, lines in seeds.items():
            colour = _METHOD_COLOURS.get(method)
            if len(lines) > 1 and all(x == lines[0][0] for x, _ in lines):
                mean = np.mean([y for _, y in lines], axis=0)
                name = f"{method} (mean of {len(lines)} seeds)"
                ax.plot(lines[0][0], mean, "-", color=colour, lw=2.2, label=name, drawstyle="steps-post")
            else:
                ax.plot([], [], "-", color=colour, label=method)
        ax.axhline(1.0, color="k", ls="--", lw=0.8, alpha=0.5)
        ax.set_xscale("symlog", linthresh=100)
        ax.set_xlim(left=0)
        ax.set_title(f"{label}, gradient {its} iterations", fontsize=9)
        ax.set_xlabel("training scenario rollouts")
        ax.set_ylabel("held-out loss / defaults' (best so far)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _finish(fig, path)


def controllers_transfer_figure(result: dict, path: str | Path | None = None):
    """Held-out success (95 % Wilson intervals) of every controller with its default and its tuned
    gains, on the kinematic tier and on C MuJoCo (:func:`jaxmobman.studies.transfer.tune_controllers`),
    and with the gains fine-tuned on C MuJoCo where the run has them; or the same over several seeds
    (:func:`jaxmobman.studies.transfer.pool_controllers`)."""
    names = list(result["controllers"])
    fine = all("mujoco_fine_tuned" in result["controllers"][n] for n in names)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, tier in zip(axes, ("kinematic", "mujoco")):
        series = [("defaults", "tab:gray", f"{tier}_defaults"), ("tuned", "tab:blue", f"{tier}_tuned")]
        if tier == "mujoco" and fine:
            series.append(("fine-tuned on C MuJoCo", "tab:orange", "mujoco_fine_tuned"))
        for j, (label, colour, key) in enumerate(series):
            x = np.arange(len(names)) + (j - (len(series) - 1) / 2) * 0.3
            cells = [result["controllers"][n][key] for n in names]
            y = np.array([c["success_rate"] for c in cells])
            lo = np.maximum(y - np.array([c["success_ci95"][0] for c in cells]), 0.0)  # rounding at 0 and 1
            hi = np.maximum(np.array([c["success_ci95"][1] for c in cells]) - y, 0.0)
            ax.errorbar(x, y, yerr=[lo, hi], fmt="o", color=colour, ecolor=colour, capsize=4, ms=7, label=label)
        ax.set_xticks(np.arange(len(names)), names)
        n = result["n_test"] if tier == "kinematic" else result["n_mujoco"]
        ax.set_title(f"{tier} tier, {n} held-out scenarios", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("success rate (95 % interval)")
    if "seeds" in result:  # pooled over seeds (tuning_study.pool_controllers)
        fig.suptitle(f"seeds {', '.join(map(str, result['seeds']))}, each its own scenarios, pooled", fontsize=9)
    fig.tight_layout()
    return _finish(fig, path)


def pareto_figure(result: dict, path: str | Path | None = None):
    """Safety against speed (:func:`jaxmobman.studies.pareto.pareto_fronts`): each controller's
    tuned gains for every weighting of the loss's speed term, and its defaults (open marker), by
    held-out speed ratio and unsafe rate (95 % Wilson interval), and by 5th-percentile clearance."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, rows) in enumerate(result["points"].items()):
        colour = colours[i % len(colours)]
        tuned = sorted((r for r in rows if r["label"] != "defaults"), key=lambda r: r["speed_ratio"])
        defaults = next(r for r in rows if r["label"] == "defaults")
        x = [r["speed_ratio"] for r in tuned]
        y = [r["unsafe_rate"] for r in tuned]
        err = [
            [max(r["unsafe_rate"] - r["unsafe_ci95"][0], 0.0) for r in tuned],  # rounding at 0
            [max(r["unsafe_ci95"][1] - r["unsafe_rate"], 0.0) for r in tuned],
        ]
        ax1.errorbar(x, y, yerr=err, fmt="o-", color=colour, capsize=3, label=name)
        ax1.plot([defaults["speed_ratio"]], [defaults["unsafe_rate"]], "o", mfc="none", color=colour, ms=9)
        ax2.plot(x, [r["min_clearance_p05"] for r in tuned], "o-", color=colour, label=name)
        ax2.plot([defaults["speed_ratio"]], [defaults["min_clearance_p05"]], "o", mfc="none", color=colour, ms=9)
        for r in tuned:
            ax2.annotate(f"{r['w_speed']:g}", (r["speed_ratio"], r["min_clearance_p05"]), fontsize=7, alpha=0.7)
    ax1.set_xlabel("held-out speed ratio (filtered / operator)")
    ax1.set_ylabel("unsafe rate: collision or joint limit (95 %)")
    ax2.set_xlabel("held-out speed ratio (filtered / operator)")
    ax2.set_ylabel("5th-percentile clearance [m]")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax1.set_title(f"{result['n_test']} held-out scenarios; open: defaults; labels: w_speed", fontsize=9)
    fig.tight_layout()
    return _finish(fig, path)


def factorial_rates_figure(
    rows: list[dict],
    x: str,
    series: str | None = None,
    rates: tuple[str, ...] = ("success", "collision", "joint_limit_violation", "tracking_failure"),
    path: str | Path | None = None,
):
    """Rates with their 95 % Wilson intervals against one factor of a :func:`~jaxmobman.eval.sweep.factorial_sweep`
    (one panel per rate, one line per value of ``series``)."""
    fig, axes = plt.subplots(1, len(rates), figsize=(3.6 * len(rates), 3.4), squeeze=False)
    groups = sorted({r[series] for r in rows}) if series else [None]
    for ax, rate in zip(axes[0], rates):
        for g in groups:
            sel = sorted((r for r in rows if series is None or r[series] == g), key=lambda r: r[x])
            xs = np.array([r[x] for r in sel], float)
            ys = np.array([r["summary"][f"{rate}_rate"] for r in sel])
            ci = np.array([r["summary"][f"{rate}_ci95"] for r in sel])
            label = f"{series} = {g}" if series else None
            ax.errorbar(xs, ys, yerr=interval_errors(ys, ci), marker="o", capsize=3, label=label)
        ax.set_xlabel(x)
        ax.set_title(f"{rate} rate")
        ax.grid(alpha=0.3)
    if series:
        axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return _finish(fig, path)


def ablation_figure(
    rows: list[dict],
    rates: tuple[str, ...] = ("success", "collision", "joint_limit_violation", "tracking_failure", "accel_violation"),
    path: str | Path | None = None,
):
    """Each rate with its 95 % Wilson interval for every variant of an ablation study
    (``rows`` as :func:`jaxmobman.studies.ablation.run_ablation` returns them), one panel per rate."""
    labels = [r["label"] for r in rows]
    y = np.arange(len(rows))[::-1]
    fig, axes = plt.subplots(1, len(rates), figsize=(3.0 * len(rates) + 2.2, 0.32 * len(rows) + 1.4), sharey=True)
    for ax, rate in zip(np.atleast_1d(axes), rates):
        values = np.array([r["summary"][f"{rate}_rate"] for r in rows])
        ci = np.array([r["summary"][f"{rate}_ci95"] for r in rows])
        colours = ["tab:red" if lab == "2006 form" else "tab:blue" if lab == "all fixes" else "0.35" for lab in labels]
        xerr = interval_errors(values, ci)
        for k, colour in enumerate(colours):
            ax.errorbar(values[k], y[k], xerr=xerr[:, k : k + 1], fmt="none", ecolor=colour, capsize=2)
        ax.scatter(values, y, c=colours, s=14, zorder=3)
        ax.set_title(rate.replace("_", " ") + " rate", fontsize=9)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_yticks(y, labels, fontsize=8)
    fig.tight_layout()
    return _finish(fig, path)


def metric_distributions_figure(metrics: dict, path: str | Path | None = None, constraint_names=CONSTRAINTS):
    """Histograms of minimum clearance and mean alpha, and the share of time each constraint is
    active, over the scenarios of a sweep (``metrics`` as returned by ``load_sweep``)."""
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(13, 3.6))
    clearance = np.asarray(metrics["min_clearance"])
    ax1.hist(np.clip(clearance, -0.2, 1.0), bins=60, color="tab:green", alpha=0.8)
    ax1.axvline(0.0, color="k", lw=1)
    ax1.set_xlabel("minimum clearance [m] (clipped to [-0.2, 1])")
    ax1.set_ylabel("scenarios")
    ax2.hist(np.asarray(metrics["alpha_mean"]), bins=60, color="tab:blue", alpha=0.8)
    ax2.set_xlabel("mean alpha over the run")
    frac = np.asarray(metrics["active_fraction"])
    ax3.boxplot([frac[:, i] for i in range(frac.shape[1])], showfliers=False)
    ax3.set_xticks(
        range(1, frac.shape[1] + 1), [c.replace("joint_limit_", "jl ") for c in constraint_names], fontsize=8
    )
    ax3.set_ylabel("fraction of time active")
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path)


def scenario_gallery_figure(trajs, scenarios, robot=None, titles=None, columns: int = 3, path=None):
    """Planar views of several replayed scenarios side by side (``trajs``: a batched Trajectory)."""
    n = int(np.asarray(trajs.q).shape[0])
    rows = -(-n // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(5 * columns, 4.6 * rows), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.axis("off")
            continue
        traj = type(trajs)(*(np.asarray(x)[i] for x in trajs))
        title = titles[i] if titles is not None else f"scenario {i}"
        planar_view_figure(
            traj,
            np.asarray(scenarios.obstacles)[i],
            np.asarray(scenarios.obstacle_mask)[i],
            robot=robot,
            grid=1.0,
            snapshots=4,
            ax=ax,
            title=title,
        )
    fig.tight_layout()
    return _finish(fig, path)


_TIER_COLOURS = {"kinematic": "k", "mjx": "tab:blue", "mujoco": "tab:red"}


def dynamics_gap_figure(report: dict, arrays: dict, scenarios=None, path: str | Path | None = None):
    """The gap between tiers (a :func:`~jaxmobman.eval.sim_to_sim.compare_tiers` result): end-effector
    deviation from the reference over time (median and 95th percentile), rates side by side with
    their 95 % intervals, odometry slip against the commanded turning rate, and the end-effector
    paths of the scenario that deviates most."""
    reference = report["reference"]
    tiers = list(report["tiers"])
    others = [t for t in tiers if t != reference]
    t = np.asarray(arrays["time"])
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    ax = axes[0, 0]
    for tier in others:
        dev = 1e3 * np.asarray(arrays[tier]["deviation"])
        colour = _TIER_COLOURS.get(tier)
        ax.plot(t, np.median(dev, axis=0), color=colour, label=f"{tier}: median")
        ax.plot(t, np.percentile(dev, 95, axis=0), color=colour, ls="--", label=f"{tier}: 95th percentile")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"end-effector deviation from {reference} [mm]")
    ax.set_title("Path deviation between tiers")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    rates = ("success", "collision", "joint_limit_violation", "tracking_failure")
    width = 0.8 / len(tiers)
    for k, tier in enumerate(tiers):
        s = report["tiers"][tier]["summary"]
        ys = np.array([s[f"{r}_rate"] for r in rates])
        cis = [s.get(f"{r}_ci95", [s[f"{r}_rate"]] * 2) for r in rates]
        xs = np.arange(len(rates)) + (k - (len(tiers) - 1) / 2) * width
        ax.bar(
            xs,
            ys,
            width,
            yerr=interval_errors(ys, cis),
            capsize=3,
            color=_TIER_COLOURS.get(tier, None),
            alpha=0.75,
            label=tier,
        )
    ax.set_xticks(np.arange(len(rates)), [r.replace("_", " ") for r in rates], fontsize=8)
    ax.set_ylabel("rate (95 % interval)")
    ax.set_title(f"Outcomes of the same {report['n']} scenarios")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    for tier in tiers:
        slip = report["tiers"][tier]["slip"]
        ys = [np.nan if v is None else v for v in slip["omega_abs_mean_by_bin"]]
        ax.plot(slip["omega_bins"], ys, "o-", color=_TIER_COLOURS.get(tier), label=tier)
    ax.set_xlabel(r"commanded $|\omega|$ [rad/s]")
    ax.set_ylabel(r"mean $|\omega_{wheels} - \omega_{true}|$ [rad/s]")
    ax.set_title("Odometry slip (wheel-implied minus actual turning rate)")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    if others:
        worst = int(np.argmax(np.asarray(arrays[others[0]]["deviation"]).max(axis=1)))
        for tier in tiers:
            xi = np.asarray(arrays[tier]["record"].xi)[worst]
            ax.plot(xi[:, 0], xi[:, 1], color=_TIER_COLOURS.get(tier), lw=1.2, label=tier)
        if scenarios is not None:
            obs = np.asarray(scenarios.obstacles)[worst]
            mask = np.asarray(scenarios.obstacle_mask)[worst].astype(bool)
            ax.plot(obs[mask, 0], obs[mask, 1], "x", color="tab:green", label="obstacles")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"End-effector paths, scenario {worst} (largest deviation)")
        ax.legend(fontsize=8)
    for a in axes.ravel():
        a.grid(alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path)


def tier_paths_figure(arrays: dict, scenarios, indices, path: str | Path | None = None):
    """Platform (thin) and end-effector (thick) paths of selected scenarios on every tier of a
    :func:`~jaxmobman.eval.sim_to_sim.compare_tiers` result, with the obstacles."""
    tiers = [k for k in arrays if k != "time"]
    indices = list(indices)
    fig, axes = plt.subplots(1, len(indices), figsize=(5 * len(indices), 4.6), squeeze=False)
    for ax, i in zip(axes[0], indices):
        obs = np.asarray(scenarios.obstacles)[i]
        mask = np.asarray(scenarios.obstacle_mask)[i].astype(bool)
        ax.plot(obs[mask, 0], obs[mask, 1], "x", color="tab:green", label="obstacles")
        for tier in tiers:
            record = arrays[tier]["record"]
            colour = _TIER_COLOURS.get(tier)
            q = np.asarray(record.q)[i]
            xi = np.asarray(record.xi)[i]
            ax.plot(q[:, 2], q[:, 3], color=colour, lw=0.8, ls=":")
            ax.plot(xi[:, 0], xi[:, 1], color=colour, lw=1.6, label=tier)
        ok = ", ".join(f"{t} {'ok' if arrays[t]['metrics']['success'][i] else 'fails'}" for t in tiers)
        ax.set_title(f"scenario {i}: {ok}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return _finish(fig, path)
