"""Obstacle boxes from marked points (Eq 4.10–4.15, §4.2.3.2): exactness and pen-noise behaviour.

A known 0.4 × 0.3 × 0.25 m box is marked at its corners with right angles (the construction must then be exact)
and again with pen noise (the frame must stay orthonormal; the errors show how the noise carries over). The thesis
gives no numbers for this step: the rows carry the bars only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfw_learn import Config, check, matrix_to_axis_angle, rpy_to_matrix
from cfw_learn.pbd import box_from_points, error_stats, transform_error

from . import Result
from ._pbd import STATS_HEAD, at_most, stats_row

BOX_CENTER = (0.7, 0.1, 0.3)
BOX_SIZE = (0.4, 0.3, 0.25)
BOX_RPY = (0.1, -0.2, 0.7)


@dataclasses.dataclass
class SketchBoxConfig(Config):
    """Box-study settings.

    Attributes:
        noise_mm: Pen noise σ (mm) of the simulated markings.
        trials: Simulated noisy markings.
        quick: Fewer trials (the CI profile).
        seed: Simulation seed.
    """

    noise_mm: float = 0.5
    trials: int = 200
    quick: bool = False
    seed: int = 0

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.noise_mm >= 0, "noise_mm", self.noise_mm, ">= 0 mm")
        check(self.trials >= 1, "trials", self.trials, "an integer >= 1")


CONFIG = SketchBoxConfig


def run(cfg: SketchBoxConfig, ctx) -> Result:
    """Exact marks, then noisy marks; rows: exactness and orthonormality bars."""
    rng = np.random.default_rng(cfg.seed)
    R, c0, size = rpy_to_matrix(np.array(BOX_RPY)), np.array(BOX_CENTER), np.array(BOX_SIZE)
    pts = [c0 + R @ (np.array(s) * size / 2) for s in ((1, -1, 1), (-1, -1, 1), (-1, 1, 1), (-1, -1, -1))]
    exact = box_from_points(pts[0], pts[1], pts[2], pts[3], safety_scale=1.0)
    exact_err = {
        "centre_mm": 1e3 * float(np.linalg.norm(exact.center - c0)),
        "size_mm": 1e3 * float(np.abs(np.asarray(exact.size) - size).max()),
        "rotation_deg": float(np.degrees(np.linalg.norm(matrix_to_axis_angle(exact.rotation.T @ R)))),
    }
    errs: dict[str, list[float]] = {"centre_mm": [], "size_mm": [], "axis_deg": [], "orthonormality": []}
    for _ in range(20 if cfg.quick else cfg.trials):
        q = [p + rng.normal(0, cfg.noise_mm * 1e-3, 3) for p in pts]
        nb = box_from_points(q[0], q[1], q[2], q[3], safety_scale=1.0)
        errs["centre_mm"].append(1e3 * float(np.linalg.norm(nb.center - c0)))
        errs["size_mm"].append(1e3 * float(np.abs(np.asarray(nb.size) - size).max()))
        errs["axis_deg"].append(transform_error(nb.T_frame_box, exact.T_frame_box)[1])
        errs["orthonormality"].append(float(np.abs(nb.rotation.T @ nb.rotation - np.eye(3)).max()))
    noisy = {k: error_stats(v) for k, v in errs.items()}
    rows = [
        at_most("right-angle marks: centre error", exact_err["centre_mm"], 1e-6, None, "mm"),
        at_most("right-angle marks: size error", exact_err["size_mm"], 1e-6, None, "mm"),
        at_most("right-angle marks: rotation error", exact_err["rotation_deg"], 1e-6, None, "°"),
        at_most("noisy marks: largest entry of RᵀR − I", noisy["orthonormality"]["max"], 1e-12),
        at_most(
            "noisy marks: centre error RMS / pen noise σ", noisy["centre_mm"]["rms"] / max(cfg.noise_mm, 1e-12), 3.0
        ),
    ]
    notes = (
        f"{len(errs['centre_mm'])} markings of a known {'×'.join(map(str, BOX_SIZE))} m box with "
        f"{cfg.noise_mm} mm pen noise:\n\n" + "\n".join([STATS_HEAD] + [stats_row(k, v) for k, v in noisy.items()])
    )
    return Result({"exact_errors": exact_err, "noisy": noisy}, rows, notes=notes)
