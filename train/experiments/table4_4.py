"""Table 4.4 — orientation calibration of the point pen (Eq 4.5) with mocap-like noise and hole play (§4.2.1).

As Table 4.3, but the pivot and the hole recordings carry mocap-like noise (the thesis used OptiTrack data and a
pen mounted ~90° off; here the mount error is the configured one), and the tip tilts in each hole by its play.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cfw_learn import check
from cfw_learn.pbd import (
    error_stats,
    hole_tool,
    orientation_calibration,
    pivot_calibration,
    point_pen,
    simulate_holes,
    simulate_pivot,
)

from . import Result, Row
from ._pbd import SLIP_M, at_most, stats_row
from .table4_3 import Table43Config, stats_table

THESIS_DEG = {
    "before": {"mean": 90.2101, "std": 0.8399, "rms": 90.2139, "min": 88.8771, "max": 92.4415},
    "after": {"mean": 1.0867, "std": 0.5593, "rms": 1.2215, "min": 0.2413, "max": 2.9797},
}
"""Table 4.4: absolute angle error vs the mean axis per hole (deg), OptiTrack data, before and after."""


@dataclasses.dataclass
class Table44Config(Table43Config):
    """Table 4.4 settings (see :class:`~train.experiments.table4_3.Table43Config`).

    Attributes:
        hole_play_deg: Tilt of the tip in a hole (σ per axis, deg).
    """

    hole_play_deg: float = 0.5

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        v = self.hole_play_deg
        check(math.isfinite(v) and v >= 0, "hole_play_deg", v, ">= 0")


CONFIG = Table44Config


def run(cfg: Table44Config, ctx) -> Result:
    """Noisy pivot, then noisy orientation; rows: the error after calibration vs the thesis' measured one."""
    rng = np.random.default_rng(cfg.seed)
    T_IP = point_pen(mount_error_deg=cfg.mount_error_deg)
    noise = cfg.noise()
    piv = pivot_calibration(simulate_pivot(T_IP, cfg.pivots, cone_deg=cfg.cone, slip_m=SLIP_M, noise=noise, seed=rng))
    pos, z = hole_tool()
    rec = simulate_holes(T_IP, pos, z, cfg.holes, play_deg=cfg.hole_play_deg, noise=noise, seed=rng)
    o = orientation_calibration(rec.T_0_I, rec.z_ref, piv.T_I_P)
    vs_mean = error_stats(o.after_vs_mean_deg)  # the thesis' definition: vs the mean measured axis per hole
    rows = [
        Row("error before (= mount error)", o.stats["before"]["rms"], THESIS_DEG["before"]["rms"], "°"),
        at_most("error after vs the hole axis, RMS", o.stats["after"]["rms"], 1.5, None, "°"),
        Row("error after vs the mean axis, RMS", vs_mean["rms"], THESIS_DEG["after"]["rms"], "°"),
        Row("error after vs the mean axis, mean", vs_mean["mean"], THESIS_DEG["after"]["mean"], "°"),
        Row("error after vs the mean axis, max", vs_mean["max"], THESIS_DEG["after"]["max"], "°"),
    ]
    notes = (
        f"Tip-axis error vs the hole axis, deg ({cfg.holes} samples per hole; {cfg.noise_pos_mm} mm / "
        f"{cfg.noise_rot_deg}° per axis, hole play {cfg.hole_play_deg}°):\n\n{stats_table(o)}\n"
        f"{stats_row('after, vs the mean axis', vs_mean)}"
    )
    metrics = {"orientation": o.stats, "T_I_P": o.T_I_P, "truth_T_I_P": T_IP}
    return Result(metrics, rows, notes=notes)
