"""``cfw pbd calibrate-pen | box | localize`` (THESIS_MAP §4.2): recorded data, or the registered experiments.

Given recorded arrays (``recording`` / ``scan``), each command calibrates or localizes them. Otherwise it runs the
thesis experiments of :mod:`train.experiments` (``table4.2``–``table4.5``, ``sketch-box``, ``localization``:
simulated recordings with known ground truth) with the command's settings, the same as ``cfw reproduce NAME``.
Every command writes ``metrics.json``, ``tables.md`` and its artifacts under ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import Config, atomic_write_json, atomic_write_text, check, pbd

from ._cmd_reproduce import _metrics, _run_one, _section
from ._command import RunContext, command
from .experiments._pbd import STATS_HEAD, stats_row
from .experiments.localization import LocalizationConfig, locate
from .experiments.sketch_box import SketchBoxConfig
from .experiments.table4_2 import Table42Config
from .experiments.table4_3 import Table43Config
from .experiments.table4_4 import Table44Config
from .experiments.table4_5 import Table45Config


def _quick_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _tables(ctx: RunContext, title: str, body: str, metrics: dict[str, Any]) -> dict[str, Any]:
    atomic_write_text(ctx.path("tables.md"), f"# {title}\n\n{body.rstrip()}\n")
    return {**metrics, "tables_md": str(ctx.path("tables.md"))}


def _experiments(ctx: RunContext, cfg: Config, names: dict[str, type[Config]]) -> tuple[dict, list[str]]:
    """Run registered experiments with ``cfg``'s values of their config fields; their metrics and report sections."""
    metrics, parts = {}, []
    for name, cls in names.items():
        sub = cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})
        sub.validate()
        res, seconds = _run_one(name, sub, ctx)
        metrics[name], parts = _metrics(res), [*parts, _section(name, res, seconds)]
    return metrics, parts


# ------------------------------------------------------------------------------------ calibrate-pen
@dataclasses.dataclass
class PenConfig(Table42Config, Table44Config, Table45Config):
    """``cfw pbd calibrate-pen``: the settings of Tables 4.2–4.5 (:mod:`train.experiments`), or a recording.

    Attributes:
        recording: ``.npz`` with ``pivot`` (N, 4, 4 | N, 7) and optionally ``holes`` (r, N, 4, 4) + ``z_ref`` (r, 3).
    """

    recording: str = ""

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.recording == "" or Path(self.recording).is_file(), "recording", self.recording, "an existing .npz")


def _pen_recording(cfg: PenConfig, ctx: RunContext) -> dict:
    data = np.load(cfg.recording)
    if "pivot" not in data:
        raise ValueError(f"recording {cfg.recording!r} has no 'pivot' array; expected (N, 4, 4) or (N, 7) poses")
    piv = pbd.pivot_calibration(data["pivot"])
    out = {
        "T_I_P": piv.T_I_P,
        "pivot_stats_mm": piv.stats_mm,
        "outliers": int((~piv.inliers).sum()),
        "condition": piv.condition,
    }
    table = f"{STATS_HEAD}\n{stats_row('pivot residual [mm]', piv.stats_mm)}\n"
    if "holes" in data:
        o = pbd.orientation_calibration(data["holes"], data["z_ref"], piv.T_I_P)
        out.update(T_I_P=o.T_I_P, orientation_stats_deg=o.stats)
        table += stats_row("axis error before [°]", o.stats["before"]) + "\n"
        table += stats_row("axis error after [°]", o.stats["after"]) + "\n"
    atomic_write_json(ctx.path("pen_calibration.json"), out)
    return _tables(ctx, "Virtual-pen calibration of a recording", table, out)


@command("pbd calibrate-pen", PenConfig, add_arguments=_quick_arg)
def calibrate_pen(cfg: PenConfig, ctx: RunContext) -> dict:
    """Tables 4.2–4.5 on simulated recordings (the registered experiments), or calibrate a recording."""
    if cfg.recording:
        return _pen_recording(cfg, ctx)
    names = {"table4.2": Table42Config, "table4.3": Table43Config, "table4.4": Table44Config, "table4.5": Table45Config}
    metrics, parts = _experiments(ctx, cfg, names)
    t44, t45 = metrics["table4.4"], metrics["table4.5"]
    atomic_write_json(
        ctx.path("pen_calibration.json"),
        {
            "T_I_P_point_pen": t44["T_I_P"],
            "truth_T_I_P": t44["truth_T_I_P"],
            "line_p1": t45["p1"],
            "line_p2": t45["p2"],
        },
    )
    return _tables(ctx, "Virtual-pen calibration (Tables 4.2–4.5)", "\n".join(parts), metrics)


# ---------------------------------------------------------------------------------------------- box
@dataclasses.dataclass
class BoxConfig(SketchBoxConfig):
    """``cfw pbd box``: a box from marked points into a scene, and the ``sketch-box`` check (its settings).

    Attributes:
        p1: First marked point (m) (``P1 − P2`` = depth edge).
        p2: Corner point (m).
        p3: Third point (m) (``P3 − P2`` = width edge).
        p4: Height point (m), empty to use ``height``.
        height: Height along ``x × y'`` (m) when ``p4`` is empty.
        safety_scale: ``s`` ≥ 1.
        name: Object id.
        scene: Existing scene JSON to add the box to (else a new scene).
    """

    p1: tuple[float, float, float] = (0.9, -0.3, 0.4)
    p2: tuple[float, float, float] = (0.6, -0.3, 0.4)
    p3: tuple[float, float, float] = (0.6, 0.2, 0.4)
    p4: tuple[float, ...] = ()
    height: float = -0.4
    safety_scale: float = 1.1
    name: str = "box"
    scene: str = ""

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(len(self.p4) in (0, 3), "p4", self.p4, "empty or 3 coordinates")
        check(self.safety_scale >= 1, "safety_scale", self.safety_scale, ">= 1")
        check(self.scene == "" or Path(self.scene).is_file(), "scene", self.scene, "an existing scene JSON")


@command("pbd box", BoxConfig, add_arguments=_quick_arg)
def box(cfg: BoxConfig, ctx: RunContext) -> dict:
    """Build the box, add it to the scene, export it; then the simulated exactness / noise check."""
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
    metrics, parts = _experiments(ctx, cfg, {"sketch-box": SketchBoxConfig})
    head = [
        "| box | centre [m] | quaternion xyzw | size D×W×H [m] | scaled (s) [m] |",
        "|---|---|---|---|---|",
        f"| {b.name} | {np.round(b.center, 4).tolist()} | {np.round(b.pose7[3:], 4).tolist()} | "
        f"{np.round(b.size, 4).tolist()} | {np.round(b.scaled_size, 4).tolist()} ({b.safety_scale}) |",
    ]
    metrics.update(box=b.to_dict(), n_boxes=len(scene.boxes))
    return _tables(ctx, "Obstacle boxes from marked points (Eq 4.10–4.15)", "\n".join([*head, "", *parts]), metrics)


# ------------------------------------------------------------------------------------------ localize
@dataclasses.dataclass
class LocalizeConfig(LocalizationConfig):
    """``cfw pbd localize``: the ``localization`` experiment's settings, or a scan.

    Attributes:
        scan: ``.npy`` (N, 3) scan to localize (with the first of ``objects`` and ``methods``).
    """

    scan: str = ""

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.scan == "" or Path(self.scan).is_file(), "scan", self.scan, "an existing .npy (N, 3) file")


@command("pbd localize", LocalizeConfig, add_arguments=_quick_arg)
def localize(cfg: LocalizeConfig, ctx: RunContext) -> dict:
    """Localize a scan, or run the localization study (§4.2.3.3) on simulated partial scribble scans."""
    if not cfg.scan:
        metrics, parts = _experiments(ctx, cfg, {"localization": LocalizationConfig})
        return _tables(ctx, "Localization from pen scribbles (§4.2.3.3)", "\n".join(parts), metrics)
    t0 = time.perf_counter()
    T, res = locate(np.load(cfg.scan), cfg.objects[0], cfg.methods[0], cfg, ctx.device)
    out = {
        "T_scan_object": T,
        "fitness": res.fitness,
        "penetration": res.penetration,
        "accepted": res.accepted,
        "rmse_m": res.rmse,
        "path": res.path,
        "seconds": time.perf_counter() - t0,
    }
    atomic_write_json(ctx.path("pose.json"), out)
    text = f"`{res.path}`: fitness {res.fitness:.3f}, penetration {res.penetration:.3f}, accepted {res.accepted}"
    return _tables(ctx, "Localization of a scan", text, out)
