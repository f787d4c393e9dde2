"""Table 4.3 — orientation calibration of the point pen (Eq 4.5) on a noise-free recording, 30° mount error (§4.2.1).

The pen's tip is pivot-calibrated (noise-free), then placed in the holes of the angle-calibration tool (Fig 4.6);
Eq 4.5 removes the marker mount's rotation error. Errors are the angles of the tip axis to the holes' axes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfw_learn import check
from cfw_learn.pbd import (
    hole_tool,
    orientation_calibration,
    pivot_calibration,
    point_pen,
    simulate_holes,
    simulate_pivot,
)

from . import Result, Row
from ._pbd import STATS_HEAD, PenConfigBase, at_most, stats_row

THESIS_DEG = {
    "before": {"mean": 30.6348, "std": 0.1132e-4, "rms": 30.6348, "min": 30.6348, "max": 30.6348},
    "after": {"mean": 0.1509e-4, "std": 0.2099e-4, "rms": 0.2581e-4, "min": 0.1207e-5, "max": 0.7268e-4},
}
"""Table 4.3: absolute angle error of the tip axis vs the ground-truth axis (deg), before and after."""


@dataclasses.dataclass
class Table43Config(PenConfigBase):
    """Table 4.3 settings (see :class:`~train.experiments._pbd.PenConfigBase`).

    Attributes:
        n_per_hole: Samples per hole of the orientation tool.
    """

    n_per_hole: int = 30

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.n_per_hole >= 1, "n_per_hole", self.n_per_hole, "an integer >= 1")

    @property
    def holes(self) -> int:
        """Samples per hole of this profile."""
        return 5 if self.quick else self.n_per_hole


CONFIG = Table43Config


def stats_table(o) -> str:
    """Before/after rows of an :class:`~cfw_learn.pbd.OrientationResult` (deg)."""
    return "\n".join([STATS_HEAD, stats_row("before", o.stats["before"]), stats_row("after", o.stats["after"])])


def run(cfg: Table43Config, ctx) -> Result:
    """Pivot, then orientation; rows: the error after calibration vs the thesis, and the mount error it removes."""
    rng = np.random.default_rng(cfg.seed)
    T_IP = point_pen(mount_error_deg=cfg.mount_error_deg)
    piv = pivot_calibration(simulate_pivot(T_IP, cfg.pivots, cone_deg=cfg.cone, seed=rng))
    pos, z = hole_tool()
    rec = simulate_holes(T_IP, pos, z, cfg.holes, seed=rng)
    o = orientation_calibration(rec.T_0_I, rec.z_ref, piv.T_I_P)
    axis_deg = float(np.degrees(np.arccos(np.clip(o.T_I_P[:3, 2] @ T_IP[:3, 2], -1.0, 1.0))))
    rows = [
        Row("error before (= mount error)", o.stats["before"]["mean"], THESIS_DEG["before"]["mean"], "°"),
        at_most("error after, RMS", o.stats["after"]["rms"], 1e-3, THESIS_DEG["after"]["rms"], "°"),
        at_most("error after, max", o.stats["after"]["max"], 1e-3, THESIS_DEG["after"]["max"], "°"),
        at_most("tip axis vs truth", axis_deg, 1e-3, None, "°"),
    ]
    notes = f"Tip-axis error vs the hole axis, deg ({cfg.holes} samples per hole, no noise):\n\n{stats_table(o)}"
    return Result({"orientation": o.stats, "axis_error_deg": axis_deg}, rows, notes=notes)
