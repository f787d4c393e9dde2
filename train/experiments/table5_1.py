"""Table 5.1 — sensor calibration from the robot's cloud at a known ``q0`` (§5.1.1): errors and stage timings.

Simulated depth cameras (``safety_gpu``'s ray caster: the KR10's capsules, the floor and a box obstacle) 2.5–3 m
from the robot give clouds with known extrinsics; :func:`safety_gpu.calibrate_sensor` registers each to the
synthetic robot cloud. The thesis reports only the seconds per stage (GPU-less PCL on its machine).
"""

from __future__ import annotations

import dataclasses

import numpy as np

import safety_gpu as sg
from cfw_learn import Config, check, load_kr10
from cfw_learn.pbd import transform_error

from . import Result, Row
from ._pbd import METHODS, at_most, check_methods

THESIS_S = {
    "cutoff": (0.0, 0.345),
    "filtration": (0.013, 0.007),
    "normals": (0.017, 0.008),
    "features": (0.103, 0.057),
    "global": (34.650, 23.376),
    "fine": (89.661, 41.853),
    "total": (124.444, 65.646),
}
"""Table 5.1: seconds per stage, (without cutoff, with cutoff)."""
STAGES = {
    "cutoff": "Cutoff",
    "filtration": "Filtration",
    "normals": "Normal computing",
    "features": "Feature computing",
    "global": "Robot detection (global)",
    "fine": "Fine tuning (ICP)",
    "total": "Total",
}
CAMERAS = (
    ((2.4, 1.2, 1.6), (0.3, 0.0, 0.6)),
    ((-1.5, -2.0, 1.8), (0.3, 0.0, 0.5)),
    ((0.5, 2.5, 2.2), (0.3, 0.0, 0.5)),
)
"""(eye, target) of the simulated cameras (m, robot base frame)."""
BAR_MM, BAR_DEG = 10.0, 0.5


@dataclasses.dataclass
class Table51Config(Config):
    """Sensor-calibration settings.

    Attributes:
        q0: Robot configuration during the capture (rad).
        n_cameras: Simulated depth cameras (1-3).
        width: Image width (pixels).
        height: Image height (pixels).
        hfov_deg: Horizontal field of view (deg).
        noise_m: Depth noise σ (m).
        clutter: Add a box obstacle near the robot (the floor is always there).
        methods: Registration paths: ``multistart`` (torch), ``open3d`` (FPFH + RANSAC + ICP), ``auto``.
        voxel: Registration voxel (m).
        quick: One small camera image (the CI profile).
        seed: Noise seed.
    """

    q0: tuple[float, float, float, float, float, float] = (0.4, -1.1, 1.3, 0.3, 0.9, 0.2)
    n_cameras: int = 2
    width: int = 640
    height: int = 480
    hfov_deg: float = 70.0
    noise_m: float = 0.002
    clutter: bool = True
    methods: tuple[str, ...] = ("auto",)
    voxel: float = 0.01
    quick: bool = False
    seed: int = 0

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(1 <= self.n_cameras <= len(CAMERAS), "n_cameras", self.n_cameras, f"an integer in [1, {len(CAMERAS)}]")
        check(self.width >= 32 and self.height >= 32, "width/height", (self.width, self.height), ">= 32 pixels")
        check(10 <= self.hfov_deg <= 120, "hfov_deg", self.hfov_deg, "in [10, 120] deg")
        check(self.noise_m >= 0, "noise_m", self.noise_m, ">= 0 m")
        check_methods(self.methods)
        check(self.voxel > 0, "voxel", self.voxel, "> 0 m")


CONFIG = Table51Config


def run(cfg: Table51Config, ctx) -> Result:
    """Render, calibrate, compare with the cameras' true poses; rows: errors per camera and path, total seconds."""
    model, q0 = load_kr10(), np.asarray(cfg.q0, float)
    caps = sg.RobotVolume(model, "cpu").world_capsules_q(q0[None])
    obstacles = [sg.Box((0.0, 0.0, -0.05), (3.0, 3.0, 0.05))]
    if cfg.clutter:
        obstacles.append(sg.Box((0.9, -0.6, 0.35), (0.2, 0.3, 0.35)))
    boxes = sg.BoxSet(obstacles, "cpu")
    w, h = (320, 240) if cfg.quick else (cfg.width, cfg.height)
    intr = sg.Intrinsics.from_fov(w, h, cfg.hfov_deg)
    rows, metrics, lines = [], {}, []
    for k in range(1 if cfg.quick else cfg.n_cameras):
        eye, target = CAMERAS[k]
        cam = sg.DepthCamera(intr, tuple(map(tuple, sg.look_at(eye, target))), noise_std_m=cfg.noise_m)
        pts = sg.depth_to_points(sg.render_depth(cam, boxes, caps, seed=cfg.seed + k).numpy(), intr)
        for method in cfg.methods:
            g, r = METHODS[method]
            cal = sg.calibrate_sensor(
                pts, model, q0, cfg.voxel, global_method=g, refine=r, device=ctx.device, seed=cfg.seed
            )
            et, er = transform_error(cal.T_base_sensor, cam.pose)
            key = f"camera{k}/{method}"
            metrics[key] = {
                "translation_mm": 1e3 * et,
                "rotation_deg": er,
                "timings_s": cal.timings,
                "path": cal.registration.path,
                "fitness": cal.registration.fitness,
                "n_points": len(pts),
                "T_base_sensor": cal.T_base_sensor,
                "T_true": cam.pose,
            }
            rows += [
                at_most(f"{key}: translation error", 1e3 * et, BAR_MM, None, "mm"),
                at_most(f"{key}: rotation error", er, BAR_DEG, None, "°"),
                Row(f"{key}: total time (thesis: with cutoff)", cal.timings["total"], THESIS_S["total"][1], "s"),
            ]
            tm = " | ".join(f"{cal.timings.get(s, 0.0):.3f}" for s in STAGES)
            lines.append(f"| {key} → {cal.registration.path} | {len(pts)} | {1e3 * et:.2f} | {er:.4f} | {tm} |")
    for j, label in enumerate(("thesis, without cutoff", "thesis, with cutoff")):
        lines.append(f"| {label} (Table 5.1) | | | | " + " | ".join(f"{THESIS_S[s][j]:.3f}" for s in STAGES) + " |")
    notes = "\n".join(
        [
            f"Simulated {w}×{h} depth cameras ({cfg.hfov_deg}° hfov, σ = {cfg.noise_m * 1e3:g} mm) 2.5–3 m from "
            f"the KR10 at q0 = {list(cfg.q0)}, floor{' + a box obstacle' if cfg.clutter else ''} in view.",
            "",
            "Seconds per stage:",
            "",
            "| camera / method → path | points | t error [mm] | R error [°] | " + " | ".join(STAGES.values()) + " |",
            "|---|---|---|---|" + "---|" * len(STAGES),
            *lines,
        ]
    )
    return Result(metrics, rows, notes=notes)
