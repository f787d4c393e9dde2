"""Thesis Table 5.2 (§5.1.3): stop distance vs speed with the dynamic swept volume, as the thesis measured it.

The KR10 repeats one linear motion toward a static box at ``q̇0 × k`` (Eq 5.1), ``S_d = 25 cm``, 2 cm voxels.
The thesis' cell had noise that a deterministic simulation does not: the collision detection ran every
30–50 ms (§5.1.2), the stop itself varies, the depth camera is noisy and the robot reacts a cycle or two after
the command. This experiment runs the scenario three ways (library: :func:`safety_gpu.reproduce_table52`):

* **deterministic** — a check every 4 ms control cycle, exact stop: the row that earlier versions reported;
* **with the cell's noise, mean margin** — :class:`safety_gpu.CellTiming` with the thesis' detection cycle,
  the monitor's ``T_R``/``T_B`` the *expected* reaction and stopping times: the stops scatter around ``S_d``
  as the thesis' do; compared with the thesis' mean and σ;
* **with the cell's noise, worst-case margin** — ``T_R``/``T_B`` the worst case of the same noise model
  (the longest cycle twice + the longest reaction; the longest stop): every stop ≥ ``S_d`` by construction.

Noise defaults and why: detection cycle ``U(30, 50) ms``, its decision ready at the end of the cycle (the
thesis' "kept between 30 and 50 msec"); robot reaction ``U(4, 8) ms`` (one to two KUKA RSI cycles); stop
duration 0.3 s × ``(1 + ε)``, ``ε ~ N(0, 10 %)`` clipped at ±2σ (manufacturer stopping data scatter with
load and speed, ISO 10218-1 Annex B); depth noise σ 2 mm (an RGB-D camera at 1.5–2 m); random phase between
the motion and the detection cycle.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from cfw_learn import Config, atomic_write_json, atomic_write_text, check
from safety_gpu import CellTiming, Table52Config, reproduce_table52

from . import Result, Row

log = logging.getLogger(__name__)

THESIS_QD0 = (0.38, 0.37, 0.47, 0.67, 0.54, 0.86)
"""``q̇0`` (rad/s), thesis Eq 5.1."""
THESIS_SCALES = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.5, 3.0)
"""The speed factors of Table 5.2."""
THESIS_STOP_CM = (24.5328, 22.9231, 28.1432, 25.0431, 23.8214, 27.2822, 25.8112, 25.1354, 26.2139)
"""Table 5.2's measured stop distances (cm)."""
THESIS_SD_M = 0.25
THESIS_VOXEL_M = 0.02
THESIS_DETECT_CYCLE_S = (0.030, 0.050)
"""§5.1.2: the collision detection's execution time is "kept between 30 and 50 msec"."""
THESIS_MEAN_CM = float(np.mean(THESIS_STOP_CM))  # 25.434
THESIS_STD_CM = float(np.std(THESIS_STOP_CM))  # 1.5443: the published σ is the population one
THESIS_MIN_CM = float(min(THESIS_STOP_CM))


@dataclasses.dataclass
class Table52Reproduction(Config):
    """``cfw reproduce table5.2``.

    Attributes:
        repetitions: Seeded runs per speed factor (for each noisy variant).
        timing: The cell's safety-loop timing and noise (defaults: the thesis' cell, module docstring).
        camera_noise_m: Depth noise σ (m).
        camera_width: Image width of the noisy runs (px).
        camera_height: Image height of the noisy runs (px).
        seed: Base seed.
        quick: CI size (two speed factors, two repetitions, small images).
    """

    repetitions: int = 20
    timing: CellTiming = dataclasses.field(
        default_factory=lambda: CellTiming(detect_cycle_s=THESIS_DETECT_CYCLE_S, detect_latency="cycle",
                                           robot_reaction_s=(0.004, 0.008), brake_ramp_s=0.3, brake_spread=0.10)
    )  # fmt: skip
    camera_noise_m: float = 0.002
    camera_width: int = 160
    camera_height: int = 120
    seed: int = 0
    quick: bool = False

    def validate(self) -> None:
        """Check ranges (the timing is validated by :class:`safety_gpu.CellTiming`, a nested config)."""
        super().validate()
        check(1 <= self.repetitions <= 1000, "repetitions", self.repetitions, "an integer in [1, 1000]")


CONFIG = Table52Reproduction


def thesis_config(**overrides) -> Table52Config:
    """The thesis' scenario: ``S_d``, voxels, ``q̇0`` and speed factors of Table 5.2 (+ overrides)."""
    base = Table52Config(separation_m=THESIS_SD_M, voxel_size=THESIS_VOXEL_M, speed_scales=THESIS_SCALES,
                         base_joint_speeds=THESIS_QD0)  # fmt: skip
    return dataclasses.replace(base, **overrides)


def thesis_table(m: dict) -> str:
    """One result of :func:`safety_gpu.reproduce_table52` beside Table 5.2 (cm; per speed: min / mean / σ)."""
    thesis = dict(zip(THESIS_SCALES, THESIS_STOP_CM, strict=True))
    reps = m["repetitions"]
    head = f"{'max joint vel.':>15} {'tcp m/s':>8} {'S_v cm':>7} "
    head += f"{'stop cm':>8} " if reps == 1 else f"{'min':>7} {'mean':>7} {'σ':>6} "
    lines = [head + f"{'thesis cm':>9}  closest / reason"]
    for k in m["speed_scales"]:
        rows = [r for r in m["rows"] if r["speed_scale"] == k]
        st = m["per_speed"][f"{k:g}"]
        r0 = rows[0]
        th = thesis.get(k)
        mid = f"{st['mean_cm']:8.2f} "
        if reps > 1:
            mid = f"{st['min_cm']:7.2f} {st['mean_cm']:7.2f} {st['std_cm']:6.2f} "
        lines.append(f"{'q0 x ' + format(k, '.1f'):>15} {r0['tcp_speed_mps']:8.3f} {r0['S_v_cm']:7.2f} " + mid
                     + f"{f'{th:.4f}' if th else '-':>9}  {r0['closest_capsule']} / {r0['reason']}")  # fmt: skip
    lines.append(f"{'mean':>15} {'':8} {'':7} {m['mean_cm']:8.3f} {THESIS_MEAN_CM:9.4f}")
    lines.append(f"{'std (n-1)':>15} {'':8} {'':7} {m['std_cm']:8.3f} {np.std(THESIS_STOP_CM, ddof=1):9.4f}")
    lines.append(f"{'std (n)':>15} {'':8} {'':7} {m['std_pop_cm']:8.3f} {THESIS_STD_CM:9.4f}")
    lines.append(f"{'min':>15} {'':8} {'':7} {m['min_cm']:8.3f} {THESIS_MIN_CM:9.4f}")
    mod = m["model"]
    lines.append(f"runs: {len(m['rows'])} ({reps} per speed), T_R = {1e3 * mod['T_R_s']:.1f} ms, "
                 f"T_B = {mod['T_B_s']:.3f} s ({mod['margin']} of the timing model)")  # fmt: skip
    return "\n".join(lines)


def reproduce(cfg: Table52Config, device="cpu", rerun=None, progress=None) -> dict:
    """Run one configuration of the scenario and compare it with Table 5.2 (adds ``table``: the comparison)."""
    m = reproduce_table52(cfg, device, rerun, progress=progress)
    m["table"] = thesis_table(m)
    m["thesis"] = {"stop_distance_cm": list(THESIS_STOP_CM), "mean_cm": THESIS_MEAN_CM, "std_cm": THESIS_STD_CM,
                   "min_cm": THESIS_MIN_CM}  # fmt: skip
    return m


def _plot(results: dict[str, dict], path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.5), dpi=110)
    ax = fig.add_subplot()
    ax.axhline(100 * THESIS_SD_M, color="k", lw=1, ls="--", label="S_d")
    ax.plot(THESIS_SCALES, THESIS_STOP_CM, "ks", ms=7, label="thesis Table 5.2")
    style = {"deterministic": ("C0", "o"), "noise_mean_margin": ("C1", "."), "noise_worst_margin": ("C2", ".")}
    for name, m in results.items():
        color, marker = style[name]
        k = np.array([r["speed_scale"] for r in m["rows"]])
        d = np.array([r["stop_distance_cm"] for r in m["rows"]])
        jitter = 0.0 if name == "deterministic" else 0.03 * (1 if name.endswith("worst_margin") else -1)
        ax.plot(k + jitter, d, marker, color=color, alpha=0.6 if marker == "." else 1.0, label=name.replace("_", " "))
    ax.set_xlabel("max joint velocities  q̇0 × k")
    ax.set_ylabel("stop distance to the obstacle (cm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return path


def run(cfg: Table52Reproduction, ctx) -> Result:
    """The three configurations, their comparison with the thesis, ``table52.txt`` and ``table52.png``."""
    from tqdm import tqdm

    def progress(desc):
        return lambda items: tqdm(items, desc=desc, file=sys.stderr, disable=ctx.json)

    quick = {"speed_scales": (THESIS_SCALES[0], THESIS_SCALES[-1]), "camera_width": 96, "camera_height": 72}
    quick = quick if cfg.quick else {}
    reps = 2 if cfg.quick else cfg.repetitions
    noisy = {"timing": cfg.timing, "repetitions": reps, "camera_noise_m": cfg.camera_noise_m, "seed": cfg.seed,
             "camera_width": cfg.camera_width, "camera_height": cfg.camera_height, **quick}  # fmt: skip
    configs = {
        "deterministic": thesis_config(**{k: v for k, v in quick.items()}),
        "noise_mean_margin": thesis_config(margin="mean", **noisy),
        "noise_worst_margin": thesis_config(margin="worst", **noisy),
    }
    results = {name: reproduce(c, ctx.device, progress=progress(name)) for name, c in configs.items()}
    det, nm, nw = results["deterministic"], results["noise_mean_margin"], results["noise_worst_margin"]
    text = "\n\n".join(f"## {name}\n{m['table']}" for name, m in results.items())
    atomic_write_text(ctx.path("table52.txt"), text + "\n")
    atomic_write_json(ctx.path("table52_runs.json"), {k: {kk: vv for kk, vv in m.items() if kk != "table"}
                                                     for k, m in results.items()})  # fmt: skip
    _plot(results, ctx.path("table52.png"))
    sd = 100 * THESIS_SD_M
    rep_std = np.asarray(nm["per_repetition_std_cm"])
    wm = nw["model"]
    rows = [
        Row("mean stop distance, cell noise (mean T_R/T_B)", nm["mean_cm"], THESIS_MEAN_CM, "cm",
            "within 1 cm of the thesis", abs(nm["mean_cm"] - THESIS_MEAN_CM) <= 1.0),
        Row("σ of the stop distance, cell noise (all runs)", nm["std_cm"], THESIS_STD_CM, "cm",
            "in [1.0, 2.0]" + (" (not judged on the --quick sample)" if cfg.quick else ""),
            None if cfg.quick else 1.0 <= nm["std_cm"] <= 2.0),
        Row("σ of one 9-speed table, median over repetitions", float(np.median(rep_std)), THESIS_STD_CM, "cm"),
        Row("min stop distance, cell noise (mean T_R/T_B)", nm["min_cm"], THESIS_MIN_CM, "cm"),
        Row(f"min stop distance, worst-case margin (T_R = {1e3 * wm['T_R_s']:.0f} ms, T_B = {wm['T_B_s']:.3f} s)",
            nw["min_cm"], None, "cm", f"≥ S_d = {sd:.0f}", nw["min_cm"] >= sd),
        Row("mean / σ stop distance, worst-case margin", f"{nw['mean_cm']:.2f} / {nw['std_cm']:.2f}", None, "cm"),
        Row("deterministic run (4 ms checks): mean", det["mean_cm"], THESIS_MEAN_CM, "cm"),
        Row("deterministic run: σ / min", f"{det['std_cm']:.3f} / {det['min_cm']:.2f}", None, "cm",
            f"min ≥ S_d = {sd:.0f}", det["min_cm"] >= sd),
    ]  # fmt: skip
    metrics = {name: {k: v for k, v in m.items() if k not in ("rows", "table", "stop_distance_cm")}
               for name, m in results.items()}  # fmt: skip
    notes = (f"{len(nm['rows'])} + {len(nw['rows'])} noisy runs ({reps} per speed factor) and {len(det['rows'])} "
             "deterministic ones. The mean-margin monitor uses the expected T_R/T_B of the timing model, as a "
             "monitor tuned to typical behaviour would; the worst-case one covers every draw of the same "
             "model.")  # fmt: skip
    return Result(metrics=metrics, rows=rows, artifacts=["table52.txt", "table52.png", "table52_runs.json"],
                  notes=notes)  # fmt: skip
