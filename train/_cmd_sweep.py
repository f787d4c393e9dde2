"""``cfw sweep run SWEEP.yaml``: a hyperparameter sweep over whole commands (:mod:`train._sweep`).

The sweep file is the command's config (``--set`` edits it like any other); ``--scale local|auto|ADDRESS`` says
where the trials run (default: a new local Ray instance). Writes ``results.md``, ``results.json``, ``best.json``,
``best_config.yaml``, one folder per seed run under ``runs/`` and Tune's state under ``tune/``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._command import RunContext, command
from ._sweep import SweepConfig, run_sweep


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, metavar="SWEEP.yaml", help="the sweep (train._sweep.SweepConfig)")
    p.add_argument(
        "--scale",
        dest="opt_scale",
        default="local",
        metavar="local|auto|ADDRESS",
        help="where the trials run: a new local Ray instance (default), this cluster, an address",
    )


@command("sweep run", SweepConfig, add_arguments=_args)
def run(cfg: SweepConfig, ctx: RunContext) -> dict:
    """Run or resume the sweep; print the table."""
    from ._scale import ray_available

    address = str(ctx.options.get("scale") or "local")
    if not ray_available():
        raise ValueError("cfw sweep run needs Ray and Optuna: pip install 'cfw-learn[scale]'")
    res = run_sweep(cfg, ctx.out, ctx.device, address=address, progress=not ctx.json)
    (sys.stderr if ctx.json else sys.stdout).write((ctx.out / "results.md").read_text())
    return {k: res[k] for k in ("command", "metric", "mode", "trials", "failed", "concurrent", "wall_s", "best")}
