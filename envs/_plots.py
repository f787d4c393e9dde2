"""PNG plots of the tuning results (matplotlib, no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cfw_learn import save_figure

__all__ = [
    "plot_adaptation_episode",
    "plot_history",
    "plot_learning_curve",
    "plot_learning_curves",
    "plot_plant_agreement",
    "plot_policy_vs_fixed",
    "plot_responses",
    "plot_stability_map",
]


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=110)


def _finish(fig, ax, path, xlabel: str, ylabel: str, title: str | None = None, legend: bool = True) -> Path:
    """Label, grid and legend ``ax`` the one way these plots do, then write ``fig`` to ``path`` (atomic PNG)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title is not None:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path, tight=False)


def plot_stability_map(smap: dict, path: str | Path) -> Path:
    """Simulated classes as coloured cells, with the loop model's root-locus boundary and 10 % contour."""
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    rk, rt = np.asarray(smap["stiffness_ratio"]), np.asarray(smap["time_ratio"])
    sim = np.asarray(smap["simulated"], float)
    rho = np.asarray(smap["spectral_radius"], float)
    osp = np.asarray(smap["predicted_overshoot"], float)
    fig = _figure(7.2, 5.6)
    ax = fig.add_subplot()
    cmap = ListedColormap(["#7fc97f", "#fdc086", "#e7298a"])
    ax.pcolormesh(rk, rt, sim, cmap=cmap, vmin=-0.5, vmax=2.5, shading="nearest", alpha=0.85)
    RK, RT = np.meshgrid(rk, rt)
    if np.nanmin(rho) < 1 < np.nanmax(rho):
        ax.contour(RK, RT, np.log(rho), levels=[0.0], colors="k", linewidths=2.0)
    osp = np.where(osp < 0, 10.0, osp)
    if np.nanmin(osp) < 0.1 < np.nanmax(osp):
        ax.contour(RK, RT, osp, levels=[0.1], colors="k", linestyles="--", linewidths=1.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("robot / environment stiffness  K_r / K_e")
    ax.set_ylabel("robot / environment response time  τ_r / τ_e")
    ax.set_title(
        f"Stability map, K_e = {smap['env_stiffness']:.0e} N/m, ζ = {smap['zeta']:g}, K_f = {smap['kp']:g}\n"
        f"cells: simulated env; lines: root-locus model (agreement {100 * smap['agreement']:.0f} %)",
        fontsize=9,
    )
    handles = [Patch(color=cmap(i), label=lab) for i, lab in enumerate(smap["classes"])]
    handles += [
        Line2D([], [], color="k", lw=2, label="root locus: pole on |z| = 1"),
        Line2D([], [], color="k", ls="--", lw=1.5, label="model overshoot 10 %"),
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    return save_figure(fig, path, tight=False)


def plot_responses(tune: dict, path: str | Path) -> Path:
    """Force step responses of the tuned parameters, one line per environment stiffness."""
    fig = _figure(7.2, 4.4)
    ax = fig.add_subplot()
    T = tune["cycle_s"]
    F = tune["target_force_N"]
    for row in tune["per_stiffness"]:
        y = np.asarray(row["response"])
        t = (np.arange(len(y)) + 1) * T
        ok = "✓" if row["meets_spec"] else "✗"
        ax.plot(t, y, lw=1.2, label=f"K_e = {row['env_stiffness']:.0e} N/m {ok}")
    ax.axhline(F, color="k", lw=0.8, ls="--")
    ax.axhspan(F * 0.98, F * 1.02, color="0.85", zorder=0)
    ax.axhline(F * 1.1, color="r", lw=0.6, ls=":")
    ax.axvline(tune["spec"]["settling_time_s"], color="r", lw=0.6, ls=":")
    return _finish(
        fig,
        ax,
        path,
        "t [s]",
        "contact force [N]",
        title="Tuned impedance: 0→F step (grey: ±2 % band; red: 10 % overshoot, 0.3 s)",
    )


def plot_history(tune: dict, path: str | Path) -> Path:
    """Best cost per stiffness after the grid (iteration 0) and each CEM iteration."""
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot()
    h = np.asarray(tune["history"])
    for j, row in enumerate(tune["per_stiffness"]):
        ax.plot(np.arange(len(h)), h[:, j], "o-", ms=3, label=f"{row['env_stiffness']:.0e} N/m")
    ax.set_yscale("log")
    return _finish(fig, ax, path, "iteration (0 = grid)", "best cost")


def plot_policy_vs_fixed(ev: dict, cycle: float, path: str | Path) -> Path:
    """Force responses of the PPO policy (solid) and the interpolated best fixed parameters (dashed)."""
    fig = _figure(7.2, 4.4)
    ax = fig.add_subplot()
    for i, row in enumerate(ev["per_stiffness"]):
        c = f"C{i}"
        for key, ls in (("force_policy", "-"), ("force_fixed", "--")):
            y = np.asarray(ev[key][i])
            ax.plot((np.arange(len(y)) + 1) * cycle, y, ls, color=c, lw=1.1,
                    label=f"{row['env_stiffness']:.0e} N/m" if ls == "-" else None)  # fmt: skip
    return _finish(
        fig,
        ax,
        path,
        "t [s]",
        "contact force [N]",
        title="Held-out stiffnesses: PPO variable impedance (solid) vs best fixed (dashed)",
    )


def plot_learning_curve(progress_csv: str | Path, path: str | Path) -> Path:
    """Mean episode return vs environment steps from SB3's ``progress.csv`` (``rollout/ep_rew_mean``)."""
    import csv

    with open(progress_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("rollout/ep_rew_mean")]
    x = np.array([float(r["time/total_timesteps"]) for r in rows])
    y = np.array([float(r["rollout/ep_rew_mean"]) for r in rows])
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot()
    ax.plot(x, y, "-", lw=1.2)
    return _finish(
        fig,
        ax,
        path,
        "environment steps",
        "mean episode return (last 100 episodes)",
        title="PPO training",
        legend=False,
    )


def plot_plant_agreement(K: np.ndarray, analytic: np.ndarray, mujoco: np.ndarray, cycle: float, path) -> Path:
    """Force traces ``(N, steps)`` of both plants with the same gains: analytic solid, MuJoCo dashed."""
    fig = _figure(7.2, 4.4)
    ax = fig.add_subplot()
    for i, k in enumerate(K):
        t = (np.arange(analytic.shape[1]) + 1) * cycle
        ax.plot(t, analytic[i], "-", color=f"C{i % 10}", lw=1.1, label=f"{k:.0e} N/m" + (" (b/2)" if i >= len(K) // 2
                                                                                            else ""))  # fmt: skip
        ax.plot(t, mujoco[i], "--", color=f"C{i % 10}", lw=1.1)
    return _finish(
        fig, ax, path, "t [s]", "contact force [N]", title="Same gains, analytic plant (solid) vs MuJoCo plant (dashed)"
    )


def plot_learning_curves(curves: list[tuple[str, Path]], baselines: dict[str, float], path) -> Path:
    """Mean training-episode return vs environment steps per run (SB3 ``progress.csv``).

    The baselines' held-out mean returns are horizontal lines.
    """
    import csv

    fig = _figure(7.2, 4.4)
    ax = fig.add_subplot()
    for i, (label, csv_path) in enumerate(curves):
        with open(csv_path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("rollout/ep_rew_mean")]
        x = np.array([float(r["time/total_timesteps"]) for r in rows])
        y = np.array([float(r["rollout/ep_rew_mean"]) for r in rows])
        ax.plot(x, y, "-", color=f"C{i % 10}", lw=1.1, label=label)
    for j, (name, v) in enumerate(baselines.items()):
        ax.axhline(v, color="k", ls=("--", ":")[j % 2], lw=1.0, label=f"{name} (held-out mean)")
    return _finish(
        fig,
        ax,
        path,
        "environment steps",
        "mean episode return (training episodes)",
        title="Changing-material task: learning curves",
    )


def plot_adaptation_episode(fixed: dict, schedule: dict, learned: dict, cycle: float, path, episode: int = 0) -> Path:
    """One held-out episode: the contact force of every method and the stiffness over time."""
    fig = _figure(7.2, 5.2)
    ax, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    t = (np.arange(fixed["force"].shape[1]) + 1) * cycle
    ax.plot(t, fixed["force"][episode], "k--", lw=1.0, label="fixed set")
    ax.plot(t, schedule["force"][episode], "k:", lw=1.2, label="oracle schedule")
    for i, (name, m) in enumerate(learned.items()):
        ax.plot(t, m["force"][episode], "-", color=f"C{i}", lw=1.1, label=name.upper())
    ax.set_ylabel("contact force [N]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax2.semilogy(t, fixed["env_stiffness_t"][episode], "k-", lw=1.0)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("K_e [N/m]")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path, tight=False)
