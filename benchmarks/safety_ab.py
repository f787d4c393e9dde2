"""A/B of the safety cycle: this checkout's ``safety_gpu`` against another copy of it, side by side in one process.

Both packages build the same ``cfw safety bench`` scene (the Table 5.2 cell, its 640×480 uint16 depth image,
the robot mid-path at 0.5 m/s) and time the same full cycle (``update_depth`` + ``check``) in interleaved blocks,
so that load on a shared machine hits both alike. Case (a) is the CPU cycle; ``--device cuda`` times the same
uncaptured cycle on the GPU (case (b)'s CUDA-graph number comes from ``cfw safety bench --device cuda``).

Usage::

    git archive <ref> safety_gpu | tar -x -C /tmp/old      # the copy to compare with
    python benchmarks/safety_ab.py --old /tmp/old/safety_gpu --blocks 10 --cycles 1000 --json ab.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np


def load_package(name: str, path: Path):
    """Import the package at ``path`` under the module name ``name``."""
    spec = importlib.util.spec_from_file_location(name, path / "__init__.py", submodule_search_locations=[str(path)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


class Cycle:
    """One package's bench scene and monitor; ``run(n)`` times ``n`` cycles (ms per cycle)."""

    def __init__(self, pkg_name: str, device: str):
        bench = sys.modules[f"{pkg_name}._bench"]
        cfg = bench.BenchConfig(cases=("a",), baseline_cycles=0)
        self.scene = bench.Scene(cfg, device)
        self.mon = bench._monitor(self.scene, 1)
        self.img, self.cam = self.scene.depth_mm[0], self.scene.cams[0]
        self.t = 0.0
        self.sync = None
        if device.startswith("cuda"):
            import warp as wp

            self.sync = lambda: wp.synchronize_device(device)

    def run(self, n: int) -> np.ndarray:
        out = np.empty(n)
        sc, mon, c = self.scene, self.mon, self.cam
        for i in range(n):
            t0 = time.perf_counter()
            self.t += 1e-3
            mon.update_depth(0, self.img, c.intrinsics, c.pose, self.t, sc.q, depth_scale=0.001)
            res = mon.check(sc.q, sc.qd, self.t)
            if self.sync:
                self.sync()
            out[i] = time.perf_counter() - t0
        self.last = res
        return 1e3 * out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", type=Path, required=True, help="the other copy's safety_gpu folder")
    p.add_argument("--blocks", type=int, default=10)
    p.add_argument("--cycles", type=int, default=1000, help="cycles per block and package")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    here = Path(__file__).resolve().parents[1] / "safety_gpu"
    load_package("safety_gpu_new", here)
    load_package("safety_gpu_old", a.old.resolve())
    cycles = {"old": Cycle("safety_gpu_old", a.device), "new": Cycle("safety_gpu_new", a.device)}
    for c in cycles.values():
        c.run(a.warmup)
    samples: dict[str, list[np.ndarray]] = {"old": [], "new": []}
    for b in range(a.blocks):
        for name in ("old", "new") if b % 2 == 0 else ("new", "old"):
            samples[name].append(cycles[name].run(a.cycles))
    cpu = sys.modules["safety_gpu_new._bench"]._cpu_name()
    out = {"device": a.device, "blocks": a.blocks, "cycles_per_block": a.cycles, "cpu": cpu}
    for name, blocks in samples.items():
        x = np.concatenate(blocks)
        out[name] = {"p50_ms": float(np.percentile(x, 50)), "p99_ms": float(np.percentile(x, 99)),
                     "max_ms": float(x.max()), "mean_ms": float(x.mean()),
                     "block_p50_ms": [float(np.percentile(bk, 50)) for bk in blocks],
                     "decision": str(cycles[name].last.reason)}  # fmt: skip
    out["ratio_new_over_old"] = {k: out["new"][k] / out["old"][k] for k in ("p50_ms", "p99_ms", "mean_ms")}
    # Paired by block (each pair ran back to back): robust to load that changes between blocks.
    pairs = [n / o for n, o in zip(out["new"]["block_p50_ms"], out["old"]["block_p50_ms"], strict=True)]
    out["ratio_new_over_old"]["block_p50_median"] = float(np.median(pairs))
    print(json.dumps(out, indent=2))
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
