"""``cfw safety reproduce`` (thesis Table 5.2) and ``cfw safety bench`` (cycle-time benchmark)."""

from __future__ import annotations

import argparse
import logging
import sys

from cfw_learn import atomic_write_json, atomic_write_text
from safety_gpu import BenchConfig, Table52Config, format_bench, reproduce_table52, run_bench

from ._command import RunContext, command

log = logging.getLogger(__name__)


def _say(ctx: RunContext, text: str) -> None:
    (sys.stderr if ctx.json else sys.stdout).write(text + "\n")


def _reproduce_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("experiment")
    g.add_argument("--sd", dest="cfg_separation_m", type=float, default=None, metavar="M", help="S_d in metres (0.25)")
    g.add_argument("--voxel", dest="cfg_voxel_size", type=float, default=None, metavar="M", help="voxel edge (0.02)")
    g.add_argument("--sensors", dest="cfg_n_cameras", type=int, default=None, metavar="N", help="depth cameras 1-4")
    g.add_argument("--rate", dest="cfg_camera_rate_hz", type=float, default=None, metavar="HZ", help="frame rate")
    g.add_argument("--latency", dest="cfg_camera_latency_s", type=float, default=None, metavar="S", help="latency")
    g.add_argument("--noise", dest="cfg_camera_noise_m", type=float, default=None, metavar="M", help="depth noise σ")
    g.add_argument("--trajectory", dest="cfg_trajectory", choices=("lin", "joint"), default=None,
                   help="tcp straight line (lin) or joint-space line (joint)")  # fmt: skip
    g.add_argument("--formula", dest="cfg_formula", choices=("thesis", "iso"), default=None, help="Eq 5.2 or ISO")
    g.add_argument("--stopping-time", dest="cfg_stopping_time", choices=("ramp", "literal"), default=None,
                   help="Eq 5.2 T_B: ramp equivalent (T_stop/2) or literal T_stop")  # fmt: skip
    g.add_argument("--speed-source", dest="cfg_speed_source", choices=("ee", "fastest"), default=None)
    g.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="smoke size: first and last speed, 160x120 images")  # fmt: skip


@command(
    "safety reproduce",
    Table52Config,
    add_arguments=_reproduce_args,
    default_rerun="safety.rrd",
)
def reproduce(cfg: Table52Config, ctx: RunContext) -> dict:
    """Run Table 5.2; writes ``table52.txt`` and returns the metrics."""
    from tqdm import tqdm

    def progress(items):
        return tqdm(items, desc="Table 5.2 speeds", file=sys.stderr, disable=ctx.json)

    m = reproduce_table52(cfg, ctx.device, ctx.rerun, progress=progress)
    atomic_write_text(ctx.path("table52.txt"), m["table"] + "\n")
    _say(ctx, m["table"])
    util = m["workspace_utilization_dynamic_over_static"]
    util = "n/a (the robot never moved)" if util is None else f"{util:.3f}"
    _say(ctx, f"never below S_d = {m['separation_cm']:.1f} cm: {m['never_below_separation']}; "
              f"dynamic/static reserved voxels: {util}")  # fmt: skip
    return m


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
