"""Localization of known objects from pen-scribble clouds (§4.2.3.3): the KR10 base and a mould at random poses.

Each trial draws pen strokes on a partial region of the object (not the bottom on the table, not the side against
the wall) with pen-tip noise and lifted-pen outliers, registers the cloud to the object's CAD-like surface and
compares the pose with the truth. A wrong pose that :func:`cfw_learn.pbd.register` accepts (fitness gate and
penetration check passed) is the failure the rows count; one it flags is reported, not hidden.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cfw_learn import Config, check
from cfw_learn.pbd import (
    error_stats,
    kr10_base_solid,
    localize,
    mould_solid,
    random_pose,
    simulate_scribbles,
    transform_error,
)

from . import Result, Row
from ._pbd import METHODS, at_most, check_methods

THESIS_MM = (1.47, 1.74)
"""Workpiece localization accuracy, mean ± σ (mm) (§6, laser-scanned workpieces)."""

SOLIDS = {"kr10_base": kr10_base_solid, "mould": mould_solid}
REGIONS = {  # partial scans: not the bottom (on the table), not the side against the wall (y < ... of the object)
    "kr10_base": lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.05),
    "mould": lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.09),
}
BAR_MM, BAR_DEG = 2.0, 0.5
"""Acceptance per trial: translation of the object origin ≤ 2 mm, rotation ≤ 0.5°."""


@dataclasses.dataclass
class LocalizationConfig(Config):
    """Localization-study settings.

    Attributes:
        objects: Known objects: ``kr10_base`` and/or ``mould``.
        methods: Registration paths: ``multistart`` (torch), ``open3d`` (FPFH + RANSAC + ICP), ``auto``.
        trials: Random poses per object.
        n_strokes: Pen strokes per scan.
        stroke_length: Stroke length (m).
        noise_mm: Pen-tip noise σ (mm).
        outlier_fraction: Lifted-pen outliers.
        voxel: Registration voxel (m).
        min_fitness: The fitness gate of :func:`cfw_learn.pbd.register`.
        quick: One trial of one object (the CI profile).
        seed: Simulation seed.
    """

    objects: tuple[str, ...] = ("kr10_base", "mould")
    methods: tuple[str, ...] = ("auto",)
    trials: int = 5
    n_strokes: int = 12
    stroke_length: float = 0.25
    noise_mm: float = 0.3
    outlier_fraction: float = 0.02
    voxel: float = 0.004
    min_fitness: float = 0.9
    quick: bool = False
    seed: int = 0

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        objs = self.objects
        check(len(objs) >= 1 and set(objs) <= set(SOLIDS), "objects", objs, f"a subset of {sorted(SOLIDS)}")
        check_methods(self.methods)
        check(self.trials >= 1, "trials", self.trials, "an integer >= 1")
        check(self.n_strokes >= 1, "n_strokes", self.n_strokes, "an integer >= 1")
        check(self.stroke_length > 0, "stroke_length", self.stroke_length, "> 0 m")
        check(self.noise_mm >= 0, "noise_mm", self.noise_mm, ">= 0 mm")
        check(0 <= self.outlier_fraction < 0.5, "outlier_fraction", self.outlier_fraction, "in [0, 0.5)")
        check(self.voxel > 0, "voxel", self.voxel, "> 0 m")
        check(0 < self.min_fitness <= 1, "min_fitness", self.min_fitness, "in (0, 1]")


CONFIG = LocalizationConfig


def locate(scan, name: str, method: str, cfg: LocalizationConfig, device, seed: int = 0, surface=None):
    """``(T_scan_object, registration)`` of the known object ``name`` in ``scan`` with ``method``'s path."""
    model, normals = surface if surface is not None else SOLIDS[name]().surface(0.002, seed=0)
    g, r = METHODS[method]
    return localize(
        scan,
        model,
        normals,
        cfg.voxel,
        global_method=g,
        refine=r,
        device=device,
        min_fitness=cfg.min_fitness,
        seed=seed,
    )


def run(cfg: LocalizationConfig, ctx) -> Result:
    """Every object × method on the same scans; rows: errors vs the thesis and the bars, wrong poses accepted."""
    rng = np.random.default_rng(cfg.seed)
    lines, rows, metrics = [], [], {}
    for name in cfg.objects[:1] if cfg.quick else cfg.objects:
        solid = SOLIDS[name]()
        surface = solid.surface(0.002, seed=0)
        scans = []  # the same scans for every method
        for _ in range(1 if cfg.quick else cfg.trials):
            T_true = random_pose(rng)
            scan, _ = simulate_scribbles(
                solid,
                T_true,
                cfg.n_strokes,
                cfg.stroke_length,
                region=REGIONS[name],
                noise_m=cfg.noise_mm * 1e-3,
                outlier_fraction=cfg.outlier_fraction,
                seed=rng,
            )
            scans.append((T_true, scan))
        for method in cfg.methods:
            per: dict[str, list] = {
                k: [] for k in ("translation_mm", "rotation_deg", "fitness", "penetration", "accepted")
            }
            times, paths = [], set()
            for k, (T_true, scan) in enumerate(scans):
                T, res = locate(scan, name, method, cfg, ctx.device, seed=k, surface=surface)
                et, er = transform_error(T, T_true)
                for key, v in zip(per, (1e3 * et, er, res.fitness, res.penetration, res.accepted), strict=True):
                    per[key].append(v)
                times.append(res.timings["total"])
                paths.add(res.path)
            t, a, acc = np.array(per["translation_mm"]), np.array(per["rotation_deg"]), np.array(per["accepted"])
            wrong = (t > BAR_MM) | (a > BAR_DEG)
            key = f"{name}/{method}"
            metrics[key] = {
                "translation_mm": error_stats(t),
                "rotation_deg": error_stats(a),
                "time_s": error_stats(times),
                "per_trial": per,
                "paths": sorted(paths),
                "n_points": [len(s) for _, s in scans],
                "wrong_accepted": int((wrong & acc).sum()),
                "flagged": int((~acc).sum()),
            }
            ok = ~wrong
            rows += [
                Row(
                    f"{key}: mean translation error (correct poses)",
                    float(t[ok].mean()) if ok.any() else None,
                    THESIS_MM[0],
                    "mm",
                ),
                at_most(f"{key}: max translation error", float(t.max()), BAR_MM, None, "mm"),
                at_most(f"{key}: max rotation error", float(a.max()), BAR_DEG, None, "°"),
                at_most(f"{key}: wrong poses accepted", int((wrong & acc).sum()), 0),
            ]
            lines.append(
                f"| {name} | {method} → {', '.join(sorted(paths))} | {len(t)} | {t.mean():.3f} | {t.max():.3f} "
                f"| {a.mean():.4f} | {a.max():.4f} | {int((~acc).sum())} | {np.mean(times):.2f} |"
            )
    notes = "\n".join(
        [
            f"Random poses, partial scans: {cfg.n_strokes} strokes × {cfg.stroke_length} m, {cfg.noise_mm} mm noise, "
            f"{cfg.outlier_fraction:.0%} lifted-pen outliers, no bottom / back face.",
            "",
            "| object | method → path | trials | mean t [mm] | max t [mm] | mean R [°] | max R [°] | flagged "
            "| time [s] |",
            "|---|---|---|---|---|---|---|---|---|",
            *lines,
        ]
    )
    return Result(metrics, rows, notes=notes)
