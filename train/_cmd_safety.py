"""``cfw safety reproduce`` (Table 5.2), ``cfw safety scenarios`` (the scenario study), ``cfw safety bench``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from cfw_learn import atomic_write_json, atomic_write_text
from safety_gpu import BenchConfig, StudyConfig, Table52Config, format_bench, run_bench, run_study

from ._command import RunContext, command

log = logging.getLogger(__name__)


def _say(ctx: RunContext, text: str) -> None:
    (sys.stderr if ctx.json else sys.stdout).write(text + "\n")


def _progress(ctx: RunContext, desc: str):
    from tqdm import tqdm

    return lambda items: tqdm(items, desc=desc, file=sys.stderr, disable=ctx.json)


def _reproduce_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("experiment")
    g.add_argument("--sd", dest="cfg_separation_m", type=float, default=None, metavar="M", help="S_d in metres (0.25)")
    g.add_argument("--voxel", dest="cfg_voxel_size", type=float, default=None, metavar="M", help="voxel edge (0.02)")
    g.add_argument("--sensors", dest="cfg_n_cameras", type=int, default=None, metavar="N", help="depth cameras 1-4")
    g.add_argument("--rate", dest="cfg_camera_rate_hz", type=float, default=None, metavar="HZ", help="frame rate")
    g.add_argument("--latency", dest="cfg_camera_latency_s", type=float, default=None, metavar="S", help="latency")
    g.add_argument("--noise", dest="cfg_camera_noise_m", type=float, default=None, metavar="M", help="depth noise σ")
    g.add_argument("--repetitions", dest="cfg_repetitions", type=int, default=None, metavar="N", help="runs per speed")
    g.add_argument("--trajectory", dest="cfg_trajectory", choices=("lin", "joint"), default=None,
                   help="tcp straight line (lin) or joint-space line (joint)")  # fmt: skip
    g.add_argument("--formula", dest="cfg_formula", choices=("thesis", "iso"), default=None, help="Eq 5.2 or ISO")
    g.add_argument("--protect", dest="cfg_protect", choices=("robot", "tcp"), default=None,
                   help="every capsule keeps S_d (robot) or Algorithm 1 along the tcp path (tcp)")  # fmt: skip
    g.add_argument("--margin", dest="cfg_margin", choices=("worst", "mean"), default=None,
                   help="T_R/T_B: the worst case or the mean of the timing model")  # fmt: skip
    g.add_argument("--stopping-time", dest="cfg_stopping_time", choices=("ramp", "literal"), default=None,
                   help="Eq 5.2 T_B: ramp equivalent (T_stop/2) or literal T_stop")  # fmt: skip
    g.add_argument("--speed-source", dest="cfg_speed_source", choices=("ee", "fastest"), default=None)
    g.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="smoke size: first and last speed, one repetition, 160x120 images")  # fmt: skip


@command(
    "safety reproduce",
    Table52Config,
    add_arguments=_reproduce_args,
    default_rerun="safety.rrd",
)
def reproduce(cfg: Table52Config, ctx: RunContext) -> dict:
    """Run one Table 5.2 configuration beside the thesis' numbers; writes ``table52.txt``."""
    from .experiments import table52

    m = table52.reproduce(cfg, ctx.device, ctx.rerun, progress=_progress(ctx, "Table 5.2 runs"))
    atomic_write_text(ctx.path("table52.txt"), m["table"] + "\n")
    _say(ctx, m["table"])
    util = m["workspace_utilization_dynamic_over_static"]
    util = "n/a (the robot never moved)" if util is None else f"{util:.3f}"
    _say(ctx, f"never below S_d = {m['separation_cm']:.1f} cm: {m['never_below_separation']}; "
              f"dynamic/static reserved voxels: {util}")  # fmt: skip
    return m


def _scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("study")
    g.add_argument("--runs", dest="cfg_runs", type=int, default=None, metavar="N", help="runs (1000)")
    g.add_argument("--tcp-runs", dest="cfg_tcp_runs", type=int, default=None, metavar="N",
                   help="static runs repeated with protect=tcp")  # fmt: skip
    g.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="CI size: 16 runs + 6 tcp runs + 2 without zones")  # fmt: skip


def plot_study(res: dict, sd_cm: float, path: Path) -> Path:
    from matplotlib.figure import Figure

    recs = [r for r in res["records"] if not r["skipped"]]
    kinds = sorted({r["kind"] for r in recs})
    fig = Figure(figsize=(4.0 * len(kinds), 3.8), dpi=100)
    for i, kind in enumerate(kinds):
        ax = fig.add_subplot(1, len(kinds), i + 1)
        for variant, color in (("robot", "C0"), ("tcp", "C3"), ("no_zones", "C2")):
            rs = [r for r in recs if r["kind"] == kind and r["variant"] == variant]
            if rs:
                ax.plot([r["speed_scale"] for r in rs], [r["stop_distance_cm"] for r in rs], ".", color=color,
                        alpha=0.6, label=f"{variant} ({len(rs)})")  # fmt: skip
        ax.axhline(sd_cm, color="k", lw=1, ls="--", label="S_d")
        ax.set_title(kind)
        ax.set_xlabel("speed factor k (q̇0 × k)")
        ax.set_ylabel("distance at rest (cm)" if i == 0 else "")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path


def summary_text(summary: dict) -> str:
    """The study's summary as a table (per variant and kind)."""
    lines = [f"{'variant/kind':18} {'runs':>5} {'stops':>5} {'< S_d':>5} {'min cm':>7} {'mean cm':>8} "
             f"{'v@stop m/s':>10} {'slowed first':>12}"]  # fmt: skip
    for key, e in sorted(summary.items()):
        v = e["mean_v_at_stop_decision_mps"]
        v = "-" if v is None else format(v, ".3f")
        lines.append(f"{key:18} {e['runs']:5d} {e['detected']:5d} {e['below_sd']:5d} {e['min_cm']:7.2f} "
                     f"{e['mean_cm']:8.2f} {v:>10} {e['slowed_first']:12d}")  # fmt: skip
    return "\n".join(lines)


@command("safety scenarios", StudyConfig, add_arguments=_scenario_args)
def scenarios(cfg: StudyConfig, ctx: RunContext) -> dict:
    """Run the study; writes ``scenarios.json`` (every run) and ``scenarios.png`` (distance at rest vs speed)."""
    res = run_study(cfg, ctx.device, progress=_progress(ctx, "scenario runs"))
    atomic_write_json(ctx.path("scenarios.json"), res)
    sd_cm = 100 * cfg.separation_m
    plot_study(res, sd_cm, ctx.path("scenarios.png"))
    text = summary_text(res["summary"])
    atomic_write_text(ctx.path("scenarios.txt"), text + "\n")
    _say(ctx, text)
    robot = [e for k, e in res["summary"].items() if k.startswith("robot/")]
    return {"summary": res["summary"], "runs": sum(e["runs"] for e in robot),
            "below_sd_default": sum(e["below_sd"] for e in robot), "separation_cm": sd_cm}  # fmt: skip


def _bench_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("benchmark")
    g.add_argument("--cycles", dest="cfg_cycles", type=int, default=None, metavar="N", help="timed cycles (10000)")
    g.add_argument("--baseline-cycles", dest="cfg_baseline_cycles", type=int, default=None, metavar="N")
    g.add_argument("--cases", dest="cfg_cases", type=lambda s: [c.strip() for c in s.split(",")], default=None,
                   metavar="a,b,c", help="cases to run")  # fmt: skip
    g.add_argument("--points", dest="cfg_n_points", type=int, default=None, metavar="N", help="points of case c")
    g.add_argument("--size", dest="cfg_width", type=int, default=None, metavar="W", help="image width (height 3/4 W)")


@command("safety bench", BenchConfig, add_arguments=_bench_args)
def bench(cfg: BenchConfig, ctx: RunContext) -> dict:
    """Run the benchmark; writes ``bench.json`` and ``bench.txt``."""
    if cfg.width != 640 and cfg.height == 480:
        import dataclasses

        cfg = dataclasses.replace(cfg, height=max(8, cfg.width * 3 // 4))
    res = run_bench(cfg, ctx.device)
    text = format_bench(res)
    atomic_write_json(ctx.path("bench.json"), res)
    atomic_write_text(ctx.path("bench.txt"), text + "\n")
    _say(ctx, text)
    return res
