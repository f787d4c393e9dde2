"""The plastering loop's identification, PI design and benchmark (``cfw plaster identify | design | bench``).

The closed-loop experiment itself is :mod:`train.experiments.plastering`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
import torch

from .plastering import THESIS_PLANT, _estimator, _mode_cell, runnable_modes

log = logging.getLogger(__name__)


def identify(cell: Any, device: Any, step_deg: float = 2.0, seconds: float = 2.5) -> dict[str, Any]:
    """Step the commanded rotation about the tip (loop open, true shape) and fit ``K / (a2 s² + a1 s + 1)``.

    Input: the rotation of the commanded mount pose about the tip (Eq 6.16) by ``step_deg`` at 0.5 s; output: the
    tip tangent's rotation about the inclination axis, which is minus the change of the true inclination (a
    rotation about ``x_K = −y_M`` turns the blade away from the surface). A flat stretch (the surface step is
    moved past the end).
    """
    import envs
    from controllers import identify_second_order, knife_tip_transform, rotate_about_tip

    c = dataclasses.replace(cell, estimator="truth", open_loop=True, initial_error_deg=0.0, step_time_s=(1e3, 1e3))
    b = envs.PlasterBatch(c, 1, device)
    n_pat = round(seconds / 0.1)
    b.start_log(10 * n_pat)
    step = math.radians(step_deg)
    for k in range(n_pat):
        if k == 5:
            T_MK = knife_tip_transform(b.shape_est, b.L_mm)
            new = rotate_about_tip(b.mount_pose(b.X_d) @ T_MK, T_MK, torch.full((1,), step, **b.tk))
            b.X_d[:, :3, :3] = new[:, :3, :3] @ b.R_tcp_M.T
            b.X_d[:, :3, 3] = new[:, :3, 3]
        b.pattern()
    if b.log is None:
        raise RuntimeError("PlasterBatch.start_log did not start a log")
    incl = b.log["incl"][:, 0].cpu().numpy()
    y = -np.radians(incl - incl[:50].mean())
    t = np.arange(len(y)) * 0.01
    u = np.where(t >= 0.5 - 1e-9, step, 0.0)
    fit = identify_second_order(t, u, y, dead_time=True)
    return {"gain": fit.gain, "omega_n": fit.omega_n, "zeta": fit.zeta, "dead_time_s": fit.dead_time,
            "rms": fit.rms, "thesis": THESIS_PLANT, "t": t.tolist(), "u": u.tolist(), "y": y.tolist()}  # fmt: skip


def design(
    plant: dict[str, float], cell: Any, overshoot: float = 0.05, settling: float = 0.455, band: float = 0.1
) -> dict[str, Any]:
    """PI for an identified plant, the estimate's mean latency (outer ticks) included as loop delay.

    Pole placement on the continuous plant (:func:`controllers.design_inclination_pi`) gives the start; with a
    delay of several ticks its discrete loop misses the targets, so the gains are then refined on the simulated
    discrete loop with the delay (:func:`controllers.pi_step_response`): the fastest settling into ``band`` whose
    overshoot stays within ``overshoot``.
    """
    from scipy.optimize import minimize

    from controllers import SecondOrderPlant, design_inclination_pi, pi_step_response, step_info

    p = SecondOrderPlant.from_omega_zeta(plant["gain"], plant["omega_n"], plant["zeta"])
    lat = 0.5 * sum(cell.latency_frames) * 100.0 / cell.camera_rate_hz
    delay = round(lat + plant.get("dead_time_s", 0.0) / 0.01)
    d0 = design_inclination_pi(p, overshoot=overshoot, settling=settling, band=band, T=0.01, delay_ticks=delay)

    def metrics(kp: float, ki: float) -> tuple[float, float]:
        t, y = pi_step_response(p, kp, ki, 4.0, T=0.01, delay_ticks=delay)
        info = step_info(t, y, final=1.0, band=band)
        return float(info.overshoot), float(info.settling_time)

    def cost(x: np.ndarray) -> float:
        kp, ki = float(x[0]), float(np.exp(x[1]))
        if kp < 0:
            return 1e3 - kp
        ov, st = metrics(kp, ki)
        if not np.isfinite(st):
            return 1e3
        return kp + 0.1 * ki + 50.0 * max(0.0, ov - overshoot) + 10.0 * max(0.0, st - settling)

    x0 = np.array([max(d0.kp, 0.05), math.log(max(d0.ki, 1e-3))])
    best = min((minimize(cost, x0 + dx, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-5, "maxiter": 400})
                for dx in (np.zeros(2), np.array([0.2, 0.0]), np.array([0.0, -0.5]))), key=lambda r: r.fun)  # fmt: skip
    kp, ki = float(best.x[0]), float(np.exp(best.x[1]))
    ov, st = metrics(kp, ki)
    return {"kp": kp, "ki": ki, "discrete_overshoot": ov, "discrete_settling_time": st, "delay_ticks": delay,
            "band": band, "pole_placement": {"kp": d0.kp, "ki": d0.ki, "discrete_overshoot": d0.discrete_overshoot,
                                             "discrete_settling_time": d0.discrete_settling_time}}  # fmt: skip


def bench(
    device: Any,
    modes: tuple[str, ...],
    worlds: tuple[int, ...],
    seconds: float = 1.0,
    checkpoint: str = "pretrained",
    graph: bool = True,
) -> list[dict[str, Any]]:
    """Simulated world-seconds per wall second of each (mode, worlds), after a warm-up pattern, in one process."""
    import time

    import envs

    rows = []
    cell = envs.PlasterConfig()
    for mode in runnable_modes(modes, checkpoint)[0]:
        est = _estimator(checkpoint, device) if mode == "cnn" else None
        for B in worlds:
            b = envs.PlasterBatch(_mode_cell(cell, mode), B, device, estimator=est)
            captured = b.capture() if graph else False
            dev = b.device.torch

            def sync(dev=dev) -> None:
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)

            b.start_log(10 * round(seconds / 0.1) + 10)
            b.step_pattern()
            sync()
            t0 = time.perf_counter()
            n = round(seconds / 0.1)
            for _ in range(n):
                b.step_pattern()
            sync()
            wall = time.perf_counter() - t0
            sim = n * 0.1
            rows.append({"mode": mode, "worlds": B, "graph": captured, "sim_s": sim, "wall_s": wall,
                         "world_s_per_s": B * sim / wall, "real_time_factor": sim / wall})  # fmt: skip
            log.info("plaster bench %s", rows[-1])
    return rows
