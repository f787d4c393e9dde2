"""Render benchmark JSON files as the Markdown tables of docs/BENCHMARKS.md.

python benchmarks/tables.py kinematics runs/gpu/bench_kinematics_cuda.json "NVIDIA H100 80GB HBM3"
"""

from __future__ import annotations

import json
import sys


def kinematics(path: str, title: str) -> str:
    """Table of configurations/s per batch size and implementation."""
    rows = json.load(open(path))["rows"]
    names = list(dict.fromkeys(k for r in rows for k in r if k != "B"))
    out = [f"**{title}** — configurations/s (FK of all 11 frames + 6×6 tcp Jacobian)", ""]
    out.append("| B | " + " | ".join(names) + " |")
    out.append("|---:|" + "---:|" * len(names))
    for r in rows:
        cells = [f"{r[n]['per_s']:.3g}" if n in r else "–" for n in names]
        out.append(f"| {r['B']:,} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def forward_dynamics(path: str, title: str) -> str:
    """Table of FD evaluations/s (and controller world-steps/s) per implementation and world count."""
    rows = json.load(open(path))["rows"]
    rate = {(r["impl"], r["dtype"], r["n"]): r.get("evals_per_s", r.get("env_steps_per_s")) for r in rows}
    impls = list(dict.fromkeys((r["impl"], r["dtype"]) for r in rows))
    ns = sorted({r["n"] for r in rows})
    out = [f"**{title}** — evaluations/s (`ctrl_*`: controller world-steps/s)", ""]
    out.append("| implementation | dtype | " + " | ".join(f"n = {n:,}" for n in ns) + " |")
    out.append("|---|---|" + "---:|" * len(ns))
    for im, dt in impls:
        cells = [f"{rate[(im, dt, n)]:.3g}" if (im, dt, n) in rate else "–" for n in ns]
        out.append(f"| {im} | {dt} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    kind, path, title = sys.argv[1:4]
    print({"kinematics": kinematics, "fd": forward_dynamics}[kind](path, title))
