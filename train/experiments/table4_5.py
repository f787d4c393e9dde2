"""Table 4.5 — two-phase calibration of the line pen (Eq 4.6–4.8) on simulated recordings (§4.2.1).

Phase 1 pivot-calibrates master and slave tip independently (the second pin limits the tilt toward it, so these
pivots are poorly conditioned); phase 2 re-optimizes both on the tool of Fig 4.7 (1 cm-pitch hole lines), slave
tip at hole ``i`` on the master's ``i + 3``, with ``α f_c1 + β f_c2``. Errors are the angles of the measured
master→slave line vs the tool line (the truth) and vs the mean measured line (the thesis' definition).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from cfw_learn import check
from cfw_learn.pbd import (
    error_stats,
    line_pen,
    line_pen_calibration,
    line_pen_phase1,
    line_tool,
    simulate_line_tool,
    simulate_pivot,
)

from . import Result, Row
from ._pbd import SLIP_M, STATS_HEAD, PenConfigBase, at_most, stats_row

THESIS_DEG = {
    "phase1": {"mean": 16.2944, "std": 0.7576, "rms": 16.3120, "min": 14.8107, "max": 20.4430},
    "phase2": {"mean": 0.5070, "std": 0.5364, "rms": 0.7380, "min": 0.0077, "max": 4.2807},
}
"""Table 4.5: angle of the master→slave line vs the mean line (deg) after each phase."""


@dataclasses.dataclass
class Table45Config(PenConfigBase):
    """Table 4.5 settings (see :class:`~train.experiments._pbd.PenConfigBase`).

    Attributes:
        line_lines: Lines used on the line tool.
        line_positions: Positions per line (master moves one hole at a time).
        line_samples: Samples per position.
        line_pivot_n: Samples of each phase-1 pivot recording of the line pen.
        line_pivot_cone_deg: Phase-1 tilt ranges (deg): the second pin limits the tilt toward it.
        line_roll_deg: Roll of the line pen about its tip line on the tool (± deg).
    """

    line_lines: int = 7
    line_positions: int = 9
    line_samples: int = 20
    line_pivot_n: int = 100
    line_pivot_cone_deg: tuple[float, float] = (20.0, 3.0)
    line_roll_deg: float = 20.0

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.line_lines >= 1, "line_lines", self.line_lines, "an integer >= 1")
        check(4 <= self.line_positions <= 9, "line_positions", self.line_positions, "in [4, 9] (12-hole lines)")
        check(self.line_samples >= 1, "line_samples", self.line_samples, "an integer >= 1")
        check(self.line_pivot_n >= 10, "line_pivot_n", self.line_pivot_n, "an integer >= 10")
        cone = self.line_pivot_cone_deg
        check(all(0 < c <= 80 for c in cone), "line_pivot_cone_deg", cone, "two tilt ranges in (0, 80] deg")


CONFIG = Table45Config


def run(cfg: Table45Config, ctx) -> Result:
    """Phase 1 then phase 2; rows: the line-direction error of each phase vs the thesis."""
    rng = np.random.default_rng(cfg.seed)
    noise, q = cfg.noise(), cfg.quick
    T1, T2 = line_pen()
    n = 40 if q else cfg.line_pivot_n
    cone = cfg.line_pivot_cone_deg
    ph1 = line_pen_phase1(
        simulate_pivot(T1, n, cone_deg=cone, spin_deg=10.0, slip_m=SLIP_M, noise=noise, seed=rng),
        simulate_pivot(T2, n, cone_deg=cone, spin_deg=10.0, slip_m=SLIP_M, noise=noise, seed=rng),
    )
    tool = line_tool(n_lines=2 if q else cfg.line_lines)
    rec = simulate_line_tool(
        T1,
        T2,
        tool,
        cfg.line_positions,
        4 if q else cfg.line_samples,
        roll_deg=cfg.line_roll_deg,
        play_m=5e-5,
        noise=noise,
        seed=rng,
    )
    t0 = time.perf_counter()
    line = line_pen_calibration(rec, ph1[0].p_I, ph1[1].p_I, line_dirs=tool.directions)
    seconds = time.perf_counter() - t0
    vs_mean = {k: error_stats(line.dir_err_vs_mean_deg[k]) for k in ("phase1", "phase2")}
    rows = [
        Row("phase 1 vs the mean line, RMS", vs_mean["phase1"]["rms"], THESIS_DEG["phase1"]["rms"], "°"),
        Row("phase 2 vs the mean line, RMS", vs_mean["phase2"]["rms"], THESIS_DEG["phase2"]["rms"], "°"),
        Row("phase 1 vs the tool line, RMS", line.stats["phase1"]["rms"], None, "°"),
        at_most("phase 2 vs the tool line, RMS", line.stats["phase2"]["rms"], 0.8, None, "°"),
        Row(
            "phase 2 improves on phase 1",
            "yes" if line.cost_phase2 < line.cost_phase1 else "no",
            None,
            "",
            "cost 2 < cost 1",
            bool(line.cost_phase2 < line.cost_phase1),
        ),
    ]
    table = [STATS_HEAD]
    table += [
        stats_row(k if k != "lstsq" else "linear cross-check", line.stats[k]) for k in ("phase1", "phase2", "lstsq")
    ]
    table += [stats_row(f"{k} vs mean", vs_mean[k]) for k in ("phase1", "phase2")]
    notes = (
        "Angle of the master→slave line vs the tool line, deg ('vs mean' is the thesis' definition):\n\n"
        + "\n".join(table)
        + f"\n\nPhase 2 took {seconds:.1f} s ({line.nm_iterations} Nelder–Mead iterations); phase-1 pivot "
        f"conditions {ph1[0].condition:.3g} / {ph1[1].condition:.3g}."
    )
    metrics = {
        "line_pen": line.stats,
        "line_pen_vs_mean": vs_mean,
        "p1": line.p1,
        "p2": line.p2,
        "phase2_seconds": seconds,
    }
    return Result(metrics, rows, notes=notes)
