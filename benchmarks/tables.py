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


if __name__ == "__main__":
    kind, path, title = sys.argv[1:4]
    print({"kinematics": kinematics}[kind](path, title))
