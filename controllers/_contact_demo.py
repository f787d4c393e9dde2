"""The quick compliance step of ``cfw demo``: force control against spring environments on a device.

The KR10 with the drill starts above a flat spring surface (its normal along the tool approach axis, 5 mm
ahead of the tcp) and presses with ``F_d`` along tool z through the one
:class:`~controllers.ComplianceController`. One world per environment stiffness, all with the same gains;
the surface reacts with ``K_e · penetration`` along its normal, fed back as ``F_sens`` (ideal
position-controlled robot: the tcp is where ``q_cmd`` puts it).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch

from cfw_learn import Device, atomic_write_json, load_kr10, resolve_device

from ._compliance import ComplianceConfig, ComplianceController, ComplianceGains

__all__ = ["Q_TOOL_DOWN", "contact_gains", "run_contact_demo"]

log = logging.getLogger(__name__)

Q_TOOL_DOWN = (0.0, -math.pi / 2, math.pi / 2, 0.0, math.pi / 2, 0.0)
"""A2 = −90°, A3 = +90°, A5 = +90°: upper arm vertical, tool pointing straight down (``z_tool = −z_base``)."""


def contact_gains() -> ComplianceGains:
    """One gain set that regulates force on 1e3–1e5 N/m: 5 kg, 400 N·s/m, 1000 N/m laterally."""
    return ComplianceGains(
        stiffness=(1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0),
        damping=(400.0, 400.0, 400.0, 5.0, 5.0, 5.0),
        mass=5.0,
        inertia=(0.05, 0.05, 0.05),
    )


def _settling_time(t: np.ndarray, f: np.ndarray, target: float, band: float = 0.02) -> float:
    out = np.nonzero(np.abs(f - target) > band * abs(target))[0]
    if len(out) == 0:
        return 0.0
    return float(t[out[-1] + 1]) if out[-1] + 1 < len(t) else math.inf


def run_contact_demo(
    device: str | Device | None = "cpu",
    out_dir: str | Path = ".",
    seconds: float = 3.0,
    env_stiffness: tuple[float, ...] = (1e3, 1e4, 1e5),
    target_force: float = 20.0,
    gap: float = 0.005,
    config: ComplianceConfig | None = None,
) -> dict:
    """Run the contact demo, write ``contact_force.png`` and ``contact_demo.json`` into ``out_dir``.

    Args:
        device: Where the controller runs.
        out_dir: Output directory (created).
        seconds: Simulated time (s).
        env_stiffness: One world per spring stiffness ``K_e`` (N/m).
        target_force: ``F_d`` along the tool approach axis (N).
        gap: Initial distance from the tcp to the surface (m).
        config: Controller config; default :class:`ComplianceConfig` with :func:`contact_gains`.

    Returns:
        JSON-ready metrics: per world the final force and its error, the mean error over the last 10 %,
        overshoot, 2 % settling time, first-contact time; plus device, cycle, paths of the files.

    Raises:
        ValueError: non-positive ``seconds``/``env_stiffness``/``target_force`` or negative ``gap``.
    """
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be finite and > 0, got {seconds}")
    if not env_stiffness or any(not (math.isfinite(k) and k > 0) for k in env_stiffness):
        raise ValueError(f"env_stiffness must be finite stiffnesses > 0 N/m, got {env_stiffness}")
    if not (math.isfinite(target_force) and target_force > 0):
        raise ValueError(f"target_force must be finite and > 0 N, got {target_force}")
    if not (math.isfinite(gap) and gap >= 0):
        raise ValueError(f"gap must be finite and >= 0 m, got {gap}")
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or ComplianceConfig(gains=contact_gains())
    B = len(env_stiffness)
    ctrl = ComplianceController(load_kr10("drill"), cfg, n_envs=B, device=dev)
    tk = {"dtype": ctrl.dtype, "device": dev.torch}
    state = ctrl.reset(torch.tensor(Q_TOOL_DOWN, **tk))
    T0 = state.T_base_tcp.clone()
    normal = T0[:, :3, 2]  # surface normal into the surface = approach axis at the start
    p_surface = T0[:, :3, 3] + gap * normal
    Ke = torch.tensor(env_stiffness, **tk)
    F_d = torch.tensor([0.0, 0.0, target_force, 0.0, 0.0, 0.0], **tk)
    F_sens = torch.zeros(B, 6, **tk)
    n = max(1, round(seconds / cfg.cycle))
    forces = torch.zeros(n, B, **tk)
    log.info("contact demo: %d worlds (K_e = %s N/m), %d cycles on %s", B, list(env_stiffness), n, dev)
    for k in range(n):
        q = ctrl.step(state, T0, F_sens, F_d)
        T = ctrl.tcp_pose(q)
        pen = ((T[:, :3, 3] - p_surface) * normal).sum(-1).clamp_min(0.0)
        f_base = -(Ke * pen)[:, None] * normal  # the surface pushes the tool back
        F_sens = torch.zeros(B, 6, **tk)
        F_sens[:, :3] = (T[:, :3, :3].mT @ f_base[..., None])[..., 0]
        forces[k] = Ke * pen
    f = forces.cpu().numpy()
    t = (np.arange(n) + 1) * cfg.cycle
    tail = max(1, n // 10)
    worlds = []
    for i, k_e in enumerate(env_stiffness):
        contact = np.nonzero(f[:, i] > 0)[0]
        worlds.append(
            {
                "env_stiffness": float(k_e),
                "final_force": float(f[-1, i]),
                "final_force_error": float(abs(f[-1, i] - target_force)),
                "mean_force_error_last_10pct": float(abs(f[-tail:, i].mean() - target_force)),
                "overshoot": float(max(0.0, f[:, i].max() - target_force) / target_force),
                "settling_time_2pct": _settling_time(t, f[:, i], target_force),
                "first_contact_time": float(t[contact[0]]) if len(contact) else None,
            }
        )
    png = out / "contact_force.png"
    _plot(png, t, f, env_stiffness, target_force)
    metrics = {
        "device": str(dev),
        "cycle_s": cfg.cycle,
        "seconds": float(n * cfg.cycle),
        "target_force_N": target_force,
        "gains": cfg.gains.to_dict(),
        "worlds": worlds,
        "max_final_force_error": max(w["final_force_error"] for w in worlds),
        "plot": str(png),
        "faults": int(state.fault.sum()),
    }
    atomic_write_json(out / "contact_demo.json", metrics)
    return metrics


def _plot(path: Path, t: np.ndarray, f: np.ndarray, stiffness, target: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for i, k in enumerate(stiffness):
        ax.plot(t, f[:, i], label=f"K_e = {k:.0e} N/m")
    ax.axhline(target, color="k", ls="--", lw=1, label=f"F_d = {target:g} N")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("contact force (N)")
    ax.set_title("Forward-dynamics compliance control: force on spring environments")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
