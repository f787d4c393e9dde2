"""Batched FK + Jacobian throughput: Warp kernel vs pytorch-kinematics vs a MuJoCo C loop, one process.

    python benchmarks/kinematics.py --device cpu --out runs/bench_kinematics.json
    python benchmarks/kinematics.py --device cuda --sizes 1 1000 65536 1048576

``warp_*`` rows include input validation (one device sync); ``warp_f32_launch_only`` is the
``validate=False`` path with preallocated outputs. Each figure is the best of ``--repeat`` timed calls
after a warm-up (kernel compile/cache load);
CUDA timings synchronize the device. MuJoCo runs single-threaded on the CPU in every case
(``mj_kinematics`` + ``mj_comPos`` + ``mj_jacSite`` per configuration).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from cfw_learn import Kinematics, atomic_write_json, load_kr10, resolve_device


def _best(fn, repeat: int, sync) -> float:
    fn()
    sync()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t)
    return best


def _mujoco_loop(model, q: np.ndarray) -> None:
    m = _mujoco_loop.m
    d = _mujoco_loop.d
    jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
    sid = _mujoco_loop.sid
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, sid)


def gpu_name() -> str | None:
    try:
        return (
            subprocess.run(
                ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=20,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1000, 65536])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--mujoco-max", type=int, default=65536, help="largest batch timed for the MuJoCo loop")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_kinematics.json"))
    args = ap.parse_args()

    dev = resolve_device(args.device)
    model = load_kr10("drill")
    m = mujoco.MjModel.from_xml_string(model.to_mjcf())
    _mujoco_loop.m, _mujoco_loop.d, _mujoco_loop.sid = m, mujoco.MjData(m), m.site("tcp").id
    sync = torch.cuda.synchronize if dev.is_cuda else (lambda: None)
    impls = {
        f"warp_{p}": Kinematics(model, dev, dtype=dt, backend="warp")
        for p, dt in (("f32", torch.float32), ("f64", torch.float64))
    }
    impls.update(
        {
            f"pytorch_kinematics_{p}": Kinematics(model, dev, dtype=dt, backend="torch")
            for p, dt in (("f32", torch.float32), ("f64", torch.float64))
        }
    )
    rows = []
    for B in args.sizes:
        q = model.random_q(B, rng=B)
        row = {"B": B}
        for name, kin in impls.items():
            qt = torch.as_tensor(q, dtype=kin.dtype, device=dev.torch)
            t = _best(lambda kin=kin, qt=qt: kin.fk_jacobian(qt), args.repeat, sync)
            row[name] = {"s": t, "per_s": B / t}
        # Launch-only path (no validation sync, preallocated outputs): what a hot loop / CUDA graph sees.
        kin = impls["warp_f32"]
        qt = torch.as_tensor(q, dtype=torch.float32, device=dev.torch)
        out = (torch.empty((B, 11, 4, 4), dtype=torch.float32, device=dev.torch),
               torch.empty((B, 6, 6), dtype=torch.float32, device=dev.torch))  # fmt: skip
        t = _best(lambda kin=kin, qt=qt, out=out: kin.fk_jacobian(qt, validate=False, out=out), args.repeat, sync)
        row["warp_f32_launch_only"] = {"s": t, "per_s": B / t}
        if B <= args.mujoco_max:
            t = _best(lambda q=q: _mujoco_loop(model, q), max(1, min(args.repeat, 3)), lambda: None)
            row["mujoco_c_loop"] = {"s": t, "per_s": B / t}
        rows.append(row)
        print(json.dumps(row))
    result = {
        "benchmark": "kinematics (FK all frames + 6x6 tcp Jacobian)",
        "device": str(dev),
        "gpu": gpu_name() if dev.is_cuda else None,
        "cpu": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "rows": rows,
    }
    atomic_write_json(args.out, result)
    names = [k for k in rows[0] if k != "B"]
    print(f"\n{'B':>9} " + " ".join(f"{n:>24}" for n in names) + "   (configs/s)")
    for r in rows:
        print(f"{r['B']:>9} " + " ".join(f"{r[n]['per_s']:>24.3e}" if n in r else f"{'-':>24}" for n in names))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
