"""``cfw pbd calibrate-pen | box | localize`` and ``cfw safety calibrate-sensor`` (THESIS_MAP §4.2, §5.1.1).

Each runs on simulated recordings with known ground truth by default (the thesis' Tables 4.2–4.5 and 5.1,
reproduced), or on recorded arrays given by path, and writes ``metrics.json``, ``tables.md`` and its artifacts.
``--results-md FILE`` updates this command's block inside the section "Programming by demonstration and
calibration (issue 7)" of that file (e.g. ``docs/RESULTS.md``), leaving the rest of the file untouched.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

import cfw_learn as cl
import safety_gpu as sg
from cfw_learn import Config, atomic_write_json, atomic_write_text, check, pbd

from ._command import RunContext, command, upsert_results_md

log = logging.getLogger(__name__)

SECTION = "## Programming by demonstration and calibration (issue 7)"
METHODS = {"multistart": ("multistart", "torch"), "open3d": ("open3d", "open3d"), "auto": ("auto", "auto")}


# ------------------------------------------------------------------------------------------ helpers
def _cmdline() -> str:
    return "cfw " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv and "cfw" in sys.argv[0] else ""


def _finish(ctx: RunContext, cfg, block: str, title: str, table: str, metrics: dict) -> dict:
    cmd = _cmdline() or f"cfw {ctx.name}" + (" --set quick=true" if getattr(cfg, "quick", False) else "")
    text = f"### {title}\n\nProduced by `{cmd}` (device {ctx.device}).\n\n{table}"
    atomic_write_text(ctx.path("tables.md"), text + "\n")
    if cfg.results_md:
        upsert_results_md(cfg.results_md, SECTION, f"issue7:{block}", text)
    metrics["tables_md"] = str(ctx.path("tables.md"))
    return metrics


def _stats_row(name: str, st: dict, fmt: str = ".4g") -> str:
    return f"| {name} | " + " | ".join(f"{st[k]:{fmt}}" for k in ("mean", "std", "rms", "min", "max")) + " |"


_STATS_HEAD = "| | mean | std | RMS | min | max |\n|---|---|---|---|---|---|"


def _results_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results-md", dest="cfg_results_md", default=None, metavar="FILE", help="update FILE's section")
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _check_methods(methods) -> None:
    check(
        len(methods) >= 1 and all(m in METHODS for m in methods), "methods", methods, f"a subset of {sorted(METHODS)}"
    )


# ------------------------------------------------------------------------------------ calibrate-pen
@dataclasses.dataclass
class PenConfig(Config):
    """``cfw pbd calibrate-pen`` options (simulated recordings unless ``recording`` is given).

    Attributes:
        quick: Small recordings for a smoke run.
        seed: Simulation seed.
        n_pivot: Pivot samples.
        pivot_cone_deg: Pivot tilt range (± deg about x and y).
        mount_error_deg: Rotation error of the marker mount (Table 4.3: 30°).
        n_per_hole: Samples per hole of the orientation tool.
        hole_play_deg: Tilt of the tip in a hole (σ per axis, deg) in the noisy runs.
        noise_pos_mm: Mocap position noise σ (mm) of the noisy runs.
        noise_rot_deg: Mocap rotation noise σ per axis (deg) of the noisy runs.
        outlier_fraction: Gross-error fraction of the noisy pivot recording.
        line_lines: Lines used on the line tool.
        line_positions: Positions per line (master moves one hole at a time).
        line_samples: Samples per position.
        line_pivot_n: Samples of each phase-1 pivot recording of the line pen.
        line_pivot_cone_deg: Phase-1 tilt ranges (deg): the second pin limits the tilt toward it.
        line_roll_deg: Roll of the line pen about its tip line on the tool (± deg).
        recording: ``.npz`` with ``pivot`` (N, 4, 4 | N, 7) and optionally ``holes`` (r, N, 4, 4) + ``z_ref`` (r, 3).
        results_md: Markdown file whose issue-7 section gets the tables.
    """

    quick: bool = False
    seed: int = 0
    n_pivot: int = 200
    pivot_cone_deg: float = 30.0
    mount_error_deg: float = 30.0
    n_per_hole: int = 30
    hole_play_deg: float = 0.5
    noise_pos_mm: float = 0.15
    noise_rot_deg: float = 0.25
    outlier_fraction: float = 0.05
    line_lines: int = 7
    line_positions: int = 9
    line_samples: int = 20
    line_pivot_n: int = 100
    line_pivot_cone_deg: tuple[float, float] = (20.0, 3.0)
    line_roll_deg: float = 20.0
    recording: str = ""
    results_md: str = ""

    def validate(self) -> None:
        """Check ranges."""
        check(self.n_pivot >= 10, "n_pivot", self.n_pivot, "an integer >= 10")
        check(0 < self.pivot_cone_deg <= 80, "pivot_cone_deg", self.pivot_cone_deg, "in (0, 80] deg")
        check(0 <= self.mount_error_deg <= 90, "mount_error_deg", self.mount_error_deg, "in [0, 90] deg")
        check(self.n_per_hole >= 1, "n_per_hole", self.n_per_hole, "an integer >= 1")
        for name in ("hole_play_deg", "noise_pos_mm", "noise_rot_deg"):
            check(math.isfinite(getattr(self, name)) and getattr(self, name) >= 0, name, getattr(self, name), ">= 0")
        check(0 <= self.outlier_fraction < 0.5, "outlier_fraction", self.outlier_fraction, "in [0, 0.5)")
        check(self.line_lines >= 1, "line_lines", self.line_lines, "an integer >= 1")
        check(4 <= self.line_positions <= 9, "line_positions", self.line_positions, "in [4, 9] (12-hole lines)")
        check(self.line_samples >= 1, "line_samples", self.line_samples, "an integer >= 1")
        check(self.line_pivot_n >= 10, "line_pivot_n", self.line_pivot_n, "an integer >= 10")
        check(
            all(0 < c <= 80 for c in self.line_pivot_cone_deg),
            "line_pivot_cone_deg",
            self.line_pivot_cone_deg,
            "two tilt ranges in (0, 80] deg",
        )
        check(self.recording == "" or Path(self.recording).is_file(), "recording", self.recording, "an existing .npz")


def _pen_real(cfg: PenConfig, ctx: RunContext) -> dict:
    data = np.load(cfg.recording)
    if "pivot" not in data:
        raise ValueError(f"recording {cfg.recording!r} has no 'pivot' array; expected (N, 4, 4) or (N, 7) poses")
    piv = pbd.pivot_calibration(data["pivot"])
    out = {"T_I_P": piv.T_I_P, "pivot_stats_mm": piv.stats_mm, "outliers": int((~piv.inliers).sum())}
    table = f"{_STATS_HEAD}\n{_stats_row('pivot residual [mm]', piv.stats_mm)}\n"
    if "holes" in data:
        o = pbd.orientation_calibration(data["holes"], data["z_ref"], piv.T_I_P)
        out.update(T_I_P=o.T_I_P, orientation_stats_deg=o.stats)
        table += _stats_row("axis error before [°]", o.stats["before"]) + "\n"
        table += _stats_row("axis error after [°]", o.stats["after"]) + "\n"
    atomic_write_json(ctx.path("pen_calibration.json"), out)
    return _finish(ctx, cfg, "pen", "Virtual-pen calibration of a recording", table, out)


@command(
    "pbd calibrate-pen",
    "virtual-pen calibration: pivot, orientation, line pen (Tables 4.2-4.5)",
    PenConfig,
    add_arguments=_results_arg,
)
def calibrate_pen(cfg: PenConfig, ctx: RunContext) -> dict:
    """Reproduce Tables 4.2–4.5 on simulated recordings (or calibrate a recording)."""
    if cfg.recording:
        return _pen_real(cfg, ctx)
    q = cfg.quick
    rng = np.random.default_rng(cfg.seed)
    noise = pbd.MocapNoise(cfg.noise_pos_mm * 1e-3, cfg.noise_rot_deg)
    noisy_out = pbd.MocapNoise(cfg.noise_pos_mm * 1e-3, cfg.noise_rot_deg, cfg.outlier_fraction)
    T_IP = pbd.point_pen(mount_error_deg=cfg.mount_error_deg)
    n = 40 if q else cfg.n_pivot
    cone = (cfg.pivot_cone_deg, cfg.pivot_cone_deg)
    # Table 4.2: pivot, noise-free, and with mocap-like noise + outliers
    free = pbd.simulate_pivot(T_IP, n, cone_deg=cone, seed=rng)
    noisy = pbd.simulate_pivot(T_IP, n, cone_deg=cone, slip_m=1e-4, noise=noisy_out, seed=rng)
    piv = {
        "nelder-mead, start P=0": pbd.pivot_calibration(free, init="zero"),
        "nelder-mead, start lstsq": pbd.pivot_calibration(free),
        "closed-form lstsq": pbd.pivot_calibration(free, method="lstsq"),
        "noisy + outliers, nelder-mead": pbd.pivot_calibration(noisy),
    }
    tip_err = {k: 1e3 * float(np.linalg.norm(r.p_I - T_IP[:3, 3])) for k, r in piv.items()}
    # Tables 4.3 / 4.4: orientation with a mounting error
    pos, z = pbd.hole_tool()
    nh = 5 if q else cfg.n_per_hole
    h_free = pbd.simulate_holes(T_IP, pos, z, nh, seed=rng)
    o_free = pbd.orientation_calibration(h_free.T_0_I, h_free.z_ref, piv["nelder-mead, start lstsq"].T_I_P)
    piv_noisy = pbd.pivot_calibration(pbd.simulate_pivot(T_IP, n, cone_deg=cone, slip_m=1e-4, noise=noise, seed=rng))
    h_noisy = pbd.simulate_holes(T_IP, pos, z, nh, play_deg=cfg.hole_play_deg, noise=noise, seed=rng)
    o_noisy = pbd.orientation_calibration(h_noisy.T_0_I, h_noisy.z_ref, piv_noisy.T_I_P)
    # Table 4.5: line pen, phase 1 -> phase 2
    T1, T2 = pbd.line_pen()
    lc = cfg.line_pivot_cone_deg
    n_lp = 40 if q else cfg.line_pivot_n
    ph1 = pbd.line_pen_phase1(
        pbd.simulate_pivot(T1, n_lp, cone_deg=lc, spin_deg=10.0, slip_m=1e-4, noise=noise, seed=rng),
        pbd.simulate_pivot(T2, n_lp, cone_deg=lc, spin_deg=10.0, slip_m=1e-4, noise=noise, seed=rng),
    )
    tool = pbd.line_tool(n_lines=2 if q else cfg.line_lines)
    rec = pbd.simulate_line_tool(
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
    line = pbd.line_pen_calibration(rec, ph1[0].p_I, ph1[1].p_I, line_dirs=tool.directions)
    t_line = time.perf_counter() - t0

    L = [
        "**Table 4.2 — pivot calibration** (distances of the transformed points to their mean, mm; thesis "
        "simulation column: RMS 1.6788e-4 mm, measured column: RMS 1.2718 mm).",
        "",
        "| run | std | RMS | min | max | tip error vs truth [mm] | outliers rejected |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, r in piv.items():
        s = r.stats_mm
        L.append(
            f"| {k} | {s['std']:.4g} | {s['rms']:.4g} | {s['min']:.4g} | {s['max']:.4g} | {tip_err[k]:.3g} "
            f"| {int((~r.inliers).sum())} |"
        )
    for title, o in (
        ("Table 4.3 — orientation, noise-free, 30° mounting error** (thesis after: RMS 0.2581e-4°)", o_free),
        ("Table 4.4 — orientation, mocap-like noise** (thesis after: RMS 1.2215°)", o_noisy),
    ):
        L += ["", f"**{title}; tip-axis error vs the hole axis, deg:", "", _STATS_HEAD]
        L += [_stats_row("before", o.stats["before"]), _stats_row("after", o.stats["after"])]
    L += [
        "",
        "**Table 4.5 — line pen** (angle of the master→slave line vs the tool line, deg; thesis RMS "
        "16.3120° → 0.7380°; 'vs mean' is the thesis' definition):",
        "",
        _STATS_HEAD,
    ]
    for k in ("phase1", "phase2", "lstsq"):
        L.append(_stats_row(k if k != "lstsq" else "linear cross-check", line.stats[k]))
    for k in ("phase1", "phase2"):
        L.append(_stats_row(f"{k} vs mean", pbd.error_stats(line.dir_err_vs_mean_deg[k])))
    L += [
        "",
        f"Noise (noisy runs): {cfg.noise_pos_mm} mm / {cfg.noise_rot_deg}° per axis, hole play "
        f"{cfg.hole_play_deg}°, pivot slip 0.1 mm, {cfg.outlier_fraction:.0%} outliers in the noisy pivot; "
        f"line-pen phase 2 took {t_line:.1f} s ({line.nm_iterations} Nelder–Mead iterations).",
    ]
    metrics = {
        "pivot": {k: {"stats_mm": r.stats_mm, "tip_error_mm": tip_err[k]} for k, r in piv.items()},
        "pivot_noise_free_rms_mm": piv["nelder-mead, start P=0"].stats_mm["rms"],
        "orientation_noise_free": o_free.stats,
        "orientation_noisy": o_noisy.stats,
        "line_pen": line.stats,
        "line_pen_phase2_rms_deg": line.stats["phase2"]["rms"],
    }
    atomic_write_json(
        ctx.path("pen_calibration.json"),
        {"T_I_P_point_pen": o_noisy.T_I_P, "line_p1": line.p1, "line_p2": line.p2, "truth_T_I_P": T_IP},
    )
    return _finish(ctx, cfg, "pen", "Virtual-pen calibration (Tables 4.2–4.5)", "\n".join(L), metrics)


# ---------------------------------------------------------------------------------------------- box
@dataclasses.dataclass
class BoxConfig(Config):
    """``cfw pbd box`` options.

    Attributes:
        p1: First marked point (m) (``P1 − P2`` = depth edge).
        p2: Corner point (m).
        p3: Third point (m) (``P3 − P2`` = width edge).
        p4: Height point (m), empty to use ``height``.
        height: Height along ``x × y'`` (m) when ``p4`` is empty.
        safety_scale: ``s`` ≥ 1.
        name: Object id.
        scene: Existing scene JSON to add the box to (else a new scene).
        noise_mm: Pen noise σ (mm) of the simulated marking check.
        trials: Simulated noisy markings.
        quick: Fewer trials.
        seed: Simulation seed.
        results_md: Markdown file whose issue-7 section gets the tables.
    """

    p1: tuple[float, float, float] = (0.9, -0.3, 0.4)
    p2: tuple[float, float, float] = (0.6, -0.3, 0.4)
    p3: tuple[float, float, float] = (0.6, 0.2, 0.4)
    p4: tuple[float, ...] = ()
    height: float = -0.4
    safety_scale: float = 1.1
    name: str = "box"
    scene: str = ""
    noise_mm: float = 0.5
    trials: int = 200
    quick: bool = False
    seed: int = 0
    results_md: str = ""

    def validate(self) -> None:
        """Check ranges."""
        check(len(self.p4) in (0, 3), "p4", self.p4, "empty or 3 coordinates")
        check(self.safety_scale >= 1, "safety_scale", self.safety_scale, ">= 1")
        check(self.noise_mm >= 0, "noise_mm", self.noise_mm, ">= 0 mm")
        check(self.trials >= 1, "trials", self.trials, "an integer >= 1")


@command(
    "pbd box",
    "obstacle box from 3 (+1) marked points (Eq 4.10-4.15) into a scene JSON + MoveIt export",
    BoxConfig,
    add_arguments=_results_arg,
)
def box(cfg: BoxConfig, ctx: RunContext) -> dict:
    """Build the box, add it to the scene, export; check exactness and noise behaviour on simulated markings."""
    b = pbd.box_from_points(
        cfg.p1,
        cfg.p2,
        cfg.p3,
        p4=cfg.p4 or None,
        height=None if cfg.p4 else cfg.height,
        safety_scale=cfg.safety_scale,
        name=cfg.name,
    )
    scene = pbd.load_scene(cfg.scene) if cfg.scene else pbd.Scene()
    scene.add(b)
    pbd.save_scene(ctx.path("scene.json"), scene)
    atomic_write_json(ctx.path("moveit_collision_objects.json"), scene.to_moveit())
    # simulated check: a known box marked with pen noise
    rng = np.random.default_rng(cfg.seed)
    R = cl.rpy_to_matrix(np.array([0.1, -0.2, 0.7]))
    c0, size = np.array([0.7, 0.1, 0.3]), np.array([0.4, 0.3, 0.25])
    corner = lambda s: c0 + R @ (np.asarray(s) * size / 2)  # noqa: E731
    pts = [corner((1, -1, 1)), corner((-1, -1, 1)), corner((-1, 1, 1)), corner((-1, -1, -1))]
    exact = pbd.box_from_points(*pts, safety_scale=1.0)
    errs = {"centre_mm": [], "size_mm": [], "axis_deg": [], "orthonormality": []}
    for _ in range(20 if cfg.quick else cfg.trials):
        nb = pbd.box_from_points(*(p + rng.normal(0, cfg.noise_mm * 1e-3, 3) for p in pts), safety_scale=1.0)
        errs["centre_mm"].append(1e3 * np.linalg.norm(nb.center - c0))
        errs["size_mm"].append(1e3 * np.abs(np.asarray(nb.size) - size).max())
        errs["axis_deg"].append(pbd.transform_error(nb.T_frame_box, exact.T_frame_box)[1])
        errs["orthonormality"].append(np.abs(nb.rotation.T @ nb.rotation - np.eye(3)).max())
    exact_err = (
        1e3 * np.linalg.norm(exact.center - c0),
        1e3 * np.abs(np.asarray(exact.size) - size).max(),
        np.degrees(np.linalg.norm(cl.matrix_to_axis_angle(exact.rotation.T @ R))),
    )
    L = [
        "| box | centre [m] | quaternion xyzw | size D×W×H [m] | scaled (s) [m] |",
        "|---|---|---|---|---|",
        f"| {b.name} | {np.round(b.center, 4).tolist()} | {np.round(b.pose7[3:], 4).tolist()} | "
        f"{np.round(b.size, 4).tolist()} | {np.round(b.scaled_size, 4).tolist()} ({b.safety_scale}) |",
        "",
        f"Right-angle marks of a known 0.4×0.3×0.25 m box: centre error {exact_err[0]:.2e} mm, size error "
        f"{exact_err[1]:.2e} mm, rotation error {exact_err[2]:.2e}°.",
        "",
        f"{len(errs['centre_mm'])} markings with {cfg.noise_mm} mm pen noise:",
        "",
        _STATS_HEAD,
    ]
    L += [_stats_row(k, pbd.error_stats(v)) for k, v in errs.items()]
    metrics = {
        "box": b.to_dict(),
        "n_boxes": len(scene.boxes),
        "exact_errors": exact_err,
        "noisy": {k: pbd.error_stats(v) for k, v in errs.items()},
    }
    return _finish(ctx, cfg, "box", "Obstacle boxes from marked points (Eq 4.10–4.15)", "\n".join(L), metrics)


# ------------------------------------------------------------------------------------------ localize
@dataclasses.dataclass
class LocalizeConfig(Config):
    """``cfw pbd localize`` options.

    Attributes:
        objects: Known objects: ``kr10_base`` and/or ``mould``.
        methods: Registration paths: ``multistart`` (torch), ``open3d`` (FPFH + RANSAC + ICP), ``auto``.
        trials: Random poses per object.
        n_strokes: Pen strokes per scan.
        stroke_length: Stroke length (m).
        noise_mm: Pen-tip noise σ (mm).
        outlier_fraction: Lifted-pen outliers.
        voxel: Registration voxel (m).
        scan: ``.npy`` (N, 3) scan to localize (with the first of ``objects``) instead of the simulation.
        quick: One trial of one object.
        seed: Simulation seed.
        results_md: Markdown file whose issue-7 section gets the tables.
    """

    objects: tuple[str, ...] = ("kr10_base", "mould")
    methods: tuple[str, ...] = ("auto",)
    trials: int = 5
    n_strokes: int = 12
    stroke_length: float = 0.25
    noise_mm: float = 0.3
    outlier_fraction: float = 0.02
    voxel: float = 0.004
    scan: str = ""
    quick: bool = False
    seed: int = 0
    results_md: str = ""

    def validate(self) -> None:
        """Check ranges."""
        check(
            len(self.objects) >= 1 and set(self.objects) <= {"kr10_base", "mould"},
            "objects",
            self.objects,
            "a subset of ['kr10_base', 'mould']",
        )
        _check_methods(self.methods)
        check(self.trials >= 1, "trials", self.trials, "an integer >= 1")
        check(self.n_strokes >= 1, "n_strokes", self.n_strokes, "an integer >= 1")
        check(self.voxel > 0, "voxel", self.voxel, "> 0 m")
        check(self.scan == "" or Path(self.scan).is_file(), "scan", self.scan, "an existing .npy (N, 3) file")


_SOLIDS = {"kr10_base": pbd.kr10_base_solid, "mould": pbd.mould_solid}
# partial scans: not the bottom (on the table) and not the side against the wall (y < -0.05 m of the object)
_REGION = {
    "kr10_base": lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.05),
    "mould": lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.09),
}


@command(
    "pbd localize",
    "localize known objects (KR10 base, a mould) from pen-scribble clouds (§4.2.3.3)",
    LocalizeConfig,
    add_arguments=_results_arg,
)
def localize(cfg: LocalizeConfig, ctx: RunContext) -> dict:
    """Localization errors per object and registration path on simulated partial, noisy scribble scans."""
    if cfg.scan:
        solid = _SOLIDS[cfg.objects[0]]()
        model, normals = solid.surface(0.002)
        g, r = METHODS[cfg.methods[0]]
        T, res = pbd.localize(
            np.load(cfg.scan), model, normals, cfg.voxel, global_method=g, refine=r, device=ctx.device
        )
        out = {"T_scan_object": T, "fitness": res.fitness, "rmse_m": res.rmse, "path": res.path}
        atomic_write_json(ctx.path("pose.json"), out)
        return _finish(
            ctx, cfg, "localize-scan", "Localization of a scan", f"`{res.path}`: fitness {res.fitness:.3f}", out
        )
    rng = np.random.default_rng(cfg.seed)
    rows, metrics = [], {}
    for name in cfg.objects[:1] if cfg.quick else cfg.objects:
        solid = _SOLIDS[name]()
        model, normals = solid.surface(0.002, seed=0)
        scans = []  # the same scans for every method
        for _ in range(1 if cfg.quick else cfg.trials):
            T_true = pbd.random_pose(rng)
            scan, _ = pbd.simulate_scribbles(
                solid, T_true, cfg.n_strokes, cfg.stroke_length, region=_REGION[name],
                noise_m=cfg.noise_mm * 1e-3, outlier_fraction=cfg.outlier_fraction, seed=rng,
            )  # fmt: skip
            scans.append((T_true, scan))
        for method in cfg.methods:
            g, r = METHODS[method]
            et, er, tt, fit, paths = [], [], [], [], set()
            for k, (T_true, scan) in enumerate(scans):
                T, res = pbd.localize(
                    scan, model, normals, cfg.voxel, global_method=g, refine=r, device=ctx.device, seed=k
                )
                e = pbd.transform_error(T, T_true)
                et.append(1e3 * e[0]), er.append(e[1]), tt.append(res.timings["total"]), paths.add(res.path)
                fit.append(res.fitness)
            metrics[f"{name}/{method}"] = {
                "translation_mm": pbd.error_stats(et), "rotation_deg": pbd.error_stats(er),
                "time_s": pbd.error_stats(tt),
                "per_trial": {"translation_mm": et, "rotation_deg": er, "fitness": fit},
                "paths": sorted(paths), "n_points": [len(s) for _, s in scans],
            }  # fmt: skip
            rows.append(
                f"| {name} | {method} → {', '.join(sorted(paths))} | {len(et)} | {np.mean(et):.3f} | "
                f"{np.max(et):.3f} | {np.mean(er):.4f} | {np.max(er):.4f} | {np.mean(tt):.2f} |"
            )
    L = [
        "Translation error of the object origin and rotation error vs the true pose (random poses, partial "
        f"scans: {cfg.n_strokes} strokes × {cfg.stroke_length} m, {cfg.noise_mm} mm noise, "
        f"{cfg.outlier_fraction:.0%} lifted-pen outliers, no bottom / back face; thesis workpiece localization "
        "1.47 ± 1.74 mm).",
        "",
        "| object | method → path | trials | mean t [mm] | max t [mm] | mean R [°] | max R [°] | mean time [s] |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    return _finish(ctx, cfg, "localize", "Localization from pen scribbles (§4.2.3.3)", "\n".join(L), metrics)


# ----------------------------------------------------------------------------------- calibrate-sensor
@dataclasses.dataclass
class SensorConfig(Config):
    """``cfw safety calibrate-sensor`` options.

    Attributes:
        q0: Robot configuration during the capture (rad).
        n_cameras: Simulated depth cameras (1-3), around the robot at 2.5-3 m.
        width: Image width (pixels).
        height: Image height (pixels).
        hfov_deg: Horizontal field of view (deg).
        noise_m: Depth noise σ (m).
        clutter: Add a box obstacle near the robot (the floor is always there).
        methods: Registration paths: ``multistart`` (torch), ``open3d`` (FPFH + RANSAC + ICP), ``auto``.
        voxel: Registration voxel (m).
        cloud: ``.npy`` (N, 3) sensor-frame cloud to calibrate instead of the simulation.
        quick: One small camera image.
        seed: Noise seed.
        results_md: Markdown file whose issue-7 section gets the tables.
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
    cloud: str = ""
    quick: bool = False
    seed: int = 0
    results_md: str = ""

    def validate(self) -> None:
        """Check ranges."""
        check(1 <= self.n_cameras <= 3, "n_cameras", self.n_cameras, "an integer in [1, 3]")
        check(self.width >= 32 and self.height >= 32, "width/height", (self.width, self.height), ">= 32 pixels")
        check(10 <= self.hfov_deg <= 120, "hfov_deg", self.hfov_deg, "in [10, 120] deg")
        check(self.noise_m >= 0, "noise_m", self.noise_m, ">= 0 m")
        _check_methods(self.methods)
        check(self.voxel > 0, "voxel", self.voxel, "> 0 m")
        check(self.cloud == "" or Path(self.cloud).is_file(), "cloud", self.cloud, "an existing .npy (N, 3) file")


_CAMERAS = (
    ((2.4, 1.2, 1.6), (0.3, 0.0, 0.6)),
    ((-1.5, -2.0, 1.8), (0.3, 0.0, 0.5)),
    ((0.5, 2.5, 2.2), (0.3, 0.0, 0.5)),
)
_TABLE51 = {
    "cutoff": (0.0, 0.345),
    "filtration": (0.013, 0.007),
    "normals": (0.017, 0.008),
    "features": (0.103, 0.057),
    "global": (34.650, 23.376),
    "fine": (89.661, 41.853),
    "total": (124.444, 65.646),
}
_STAGE = {
    "cutoff": "Cutoff",
    "filtration": "Filtration",
    "normals": "Normal computing",
    "features": "Feature computing",
    "global": "Robot detection (global)",
    "fine": "Fine tuning (ICP)",
    "total": "Total",
}


@command(
    "safety calibrate-sensor",
    "sensor extrinsics T_S,k from the robot's cloud at q0 (§5.1.1, Table 5.1)",
    SensorConfig,
    add_arguments=_results_arg,
)
def calibrate_sensor(cfg: SensorConfig, ctx: RunContext) -> dict:
    """Calibrate simulated depth cameras (safety_gpu's ray caster) against the KR10's synthetic cloud."""
    model = cl.load_kr10()
    q0 = np.asarray(cfg.q0, float)
    if cfg.cloud:
        g, r = METHODS[cfg.methods[0]]
        cal = sg.calibrate_sensor(
            np.load(cfg.cloud), model, q0, cfg.voxel, global_method=g, refine=r, device=ctx.device
        )
        out = {
            "T_base_sensor": cal.T_base_sensor,
            "timings_s": cal.timings,
            "fitness": cal.registration.fitness,
            "path": cal.registration.path,
        }
        atomic_write_json(ctx.path("sensor_extrinsics.json"), out)
        return _finish(ctx, cfg, "sensor-cloud", "Sensor calibration of a cloud", f"`{cal.registration.path}`", out)

    caps = sg.RobotVolume(model, "cpu").world_capsules_q(q0[None])
    obstacles = [sg.Box((0.0, 0.0, -0.05), (3.0, 3.0, 0.05))]
    if cfg.clutter:
        obstacles.append(sg.Box((0.9, -0.6, 0.35), (0.2, 0.3, 0.35)))
    boxes = sg.BoxSet(obstacles, "cpu")
    w, h = (320, 240) if cfg.quick else (cfg.width, cfg.height)
    intr = sg.Intrinsics.from_fov(w, h, cfg.hfov_deg)
    rows, metrics, extr = [], {}, {}
    for k in range(1 if cfg.quick else cfg.n_cameras):
        eye, target = _CAMERAS[k]
        cam = sg.DepthCamera(intr, tuple(map(tuple, sg.look_at(eye, target))), noise_std_m=cfg.noise_m)
        pts = sg.depth_to_points(sg.render_depth(cam, boxes, caps, seed=cfg.seed + k).numpy(), intr)
        for method in cfg.methods:
            g, r = METHODS[method]
            cal = sg.calibrate_sensor(
                pts, model, q0, cfg.voxel, global_method=g, refine=r, device=ctx.device, seed=cfg.seed
            )
            et, er = pbd.transform_error(cal.T_base_sensor, cam.pose)
            key = f"camera{k}/{method}"
            metrics[key] = {
                "translation_mm": 1e3 * et,
                "rotation_deg": er,
                "timings_s": cal.timings,
                "path": cal.registration.path,
                "fitness": cal.registration.fitness,
                "n_points": len(pts),
            }
            extr[key] = {"T_base_sensor": cal.T_base_sensor, "T_true": cam.pose}
            rows.append((key, cal, et, er))
    atomic_write_json(ctx.path("sensor_extrinsics.json"), extr)
    L = [
        f"Simulated {w}×{h} depth cameras ({cfg.hfov_deg}° hfov, σ = {cfg.noise_m * 1e3:g} mm) 2.5–3 m from the "
        f"KR10 at q0 = {list(cfg.q0)}, floor{' + a box obstacle' if cfg.clutter else ''} in view.",
        "",
        "| camera / method → path | points | t error [mm] | R error [°] | " + " | ".join(_STAGE.values()) + " |",
        "|---|---|---|---|" + "---|" * len(_STAGE),
    ]
    for key, cal, et, er in rows:
        tm = " | ".join(f"{cal.timings.get(s, 0.0):.3f}" for s in _STAGE)
        L.append(f"| {key} → {cal.registration.path} | {metrics[key]['n_points']} | {1e3 * et:.2f} | {er:.4f} | {tm} |")
    for j, label in enumerate(("thesis, without cutoff", "thesis, with cutoff")):
        L.append(f"| {label} (Table 5.1) | | | | " + " | ".join(f"{_TABLE51[s][j]:.3f}" for s in _STAGE) + " |")
    return _finish(
        ctx, cfg, "sensor", "Sensor calibration (§5.1.1, Table 5.1), seconds per stage", "\n".join(L), metrics
    )
