"""Table 4.2 — point-pen pivot calibration (Eq 4.4) on simulated recordings with known ground truth (§4.2.1).

Four calibrations: Nelder–Mead from ``P = 0`` and from the closed form on a noise-free recording, the closed form
alone, and Nelder–Mead on a recording with mocap-like noise, tip slip and gross outliers. The thesis' simulation
column is noise-free (Blender); its measured column is OptiTrack data, which the noisy run stands in for.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfw_learn import check
from cfw_learn.pbd import pivot_calibration, point_pen, simulate_pivot

from . import Result, Row
from ._pbd import SLIP_M, PenConfigBase, at_most

THESIS_MM = {
    "simulation": {"std": 7.5585e-5, "rms": 1.6788e-4, "min": 3.1273e-5, "max": 4.6296e-4},
    "measured": {"std": 0.7908, "rms": 1.2718, "min": 1.0276, "max": 95.8326},
}
"""Table 4.2: distances of the transformed points to their mean (mm)."""


@dataclasses.dataclass
class Table42Config(PenConfigBase):
    """Table 4.2 settings (see :class:`~train.experiments._pbd.PenConfigBase`).

    Attributes:
        outlier_fraction: Gross-error fraction of the noisy pivot recording.
    """

    outlier_fraction: float = 0.05

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(0 <= self.outlier_fraction < 0.5, "outlier_fraction", self.outlier_fraction, "in [0, 0.5)")


CONFIG = Table42Config


def run(cfg: Table42Config, ctx) -> Result:
    """Calibrate the four recordings; rows: residual RMS vs the thesis, tip error vs the truth, conditioning."""
    rng = np.random.default_rng(cfg.seed)
    T_IP = point_pen(mount_error_deg=cfg.mount_error_deg)
    free = simulate_pivot(T_IP, cfg.pivots, cone_deg=cfg.cone, seed=rng)
    noisy = simulate_pivot(
        T_IP, cfg.pivots, cone_deg=cfg.cone, slip_m=SLIP_M, noise=cfg.noise(cfg.outlier_fraction), seed=rng
    )
    piv = {
        "nelder-mead, start P=0": pivot_calibration(free, init="zero"),
        "nelder-mead, start lstsq": pivot_calibration(free),
        "closed-form lstsq": pivot_calibration(free, method="lstsq"),
        "noisy + outliers, nelder-mead": pivot_calibration(noisy),
    }
    tip_mm = {k: 1e3 * float(np.linalg.norm(r.p_I - T_IP[:3, 3])) for k, r in piv.items()}
    lines = [
        "| run | std | RMS | min | max | tip error vs truth [mm] | outliers rejected | condition |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, r in piv.items():
        s = r.stats_mm
        lines.append(
            f"| {k} | {s['std']:.4g} | {s['rms']:.4g} | {s['min']:.4g} | {s['max']:.4g} | {tip_mm[k]:.3g} "
            f"| {int((~r.inliers).sum())} | {r.condition:.3g} |"
        )
    free_s, noisy_r = piv["nelder-mead, start P=0"].stats_mm, piv["noisy + outliers, nelder-mead"]
    sim = THESIS_MM["simulation"]
    rows = [
        at_most("noise-free residual RMS", free_s["rms"], 1e-3, sim["rms"], "mm"),
        Row("noise-free residual std", free_s["std"], sim["std"], "mm"),
        Row("noise-free residual max", free_s["max"], sim["max"], "mm"),
        at_most("noise-free tip error vs truth (start P=0)", tip_mm["nelder-mead, start P=0"], 1e-3, None, "mm"),
        Row("noisy residual RMS (thesis: measured)", noisy_r.stats_mm["rms"], THESIS_MM["measured"]["rms"], "mm"),
        at_most("noisy + outliers tip error vs truth", tip_mm["noisy + outliers, nelder-mead"], 0.5, None, "mm"),
        at_most("condition number of the noisy pivot", noisy_r.condition, 20.0),
    ]
    notes = (
        "Distances of the transformed points to their mean, mm:\n\n" + "\n".join(lines) + "\n\n"
        f"{cfg.pivots} samples, ±{cfg.pivot_cone_deg}° tilt; noisy run: {cfg.noise_pos_mm} mm / "
        f"{cfg.noise_rot_deg}° per axis, tip slip {SLIP_M * 1e3:g} mm, {cfg.outlier_fraction:.0%} outliers."
    )
    metrics = {
        "pivot": {
            k: {"stats_mm": r.stats_mm, "tip_error_mm": tip_mm[k], "condition": r.condition} for k, r in piv.items()
        },
        "pivot_noise_free_rms_mm": free_s["rms"],
    }
    return Result(metrics, rows, notes=notes)
