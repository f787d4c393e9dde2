"""Scale-out benchmarks (docs/SCALE.md): orchestration, sharded tuning throughput per GPU count.

``python benchmarks/scale.py orchestration --out DIR`` — CI-sized: latency-bound mock shards (``--latency`` s of
sleep each) on 1, 2, 4, 8 logical workers of one local Ray pool; speed-up vs 1 worker; JSON + PNG. It measures the
orchestration (dispatch, gather, Ray round trips), not the machine.

``python benchmarks/scale.py tune --gpus 1 2 4 --worlds 262144 --out DIR`` — on a multi-GPU machine: world-steps/s
of :class:`envs.ShardedEvaluate` over the tuner's pinned worlds with 1, 2, 4 GPU actors of one pool (the 1-GPU row
is the baseline, same machine, same pool), next to the unsharded :func:`envs.evaluate_params` in this process.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class Sleeper:
    """A latency-bound shard: sleeps, returns one 'world'."""

    def shard(self, seconds: float, i: int) -> dict:
        time.sleep(seconds)
        return {"i": i, "worlds": 1}


def orchestration(args: argparse.Namespace) -> dict:
    import ray

    from train._scale import ShardPool

    n_max = max(args.workers)
    ray.init(address="local", num_cpus=n_max, include_dashboard=False, log_to_driver=False,
             object_store_memory=128 * 1024**2,
             runtime_env={"env_vars": {"PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'benchmarks'}"}})  # fmt: skip
    rows = []
    try:
        with ShardPool(Sleeper, workers=n_max, threads=None) as pool:
            pool.map("shard", [(0.01, i) for i in range(2 * n_max)])  # warm every actor
            for n in args.workers:
                t0 = time.perf_counter()
                pool.map("shard", [(args.latency, i) for i in range(args.shards)], workers=n)
                rows.append({"workers": n, "wall_s": time.perf_counter() - t0})
    finally:
        ray.shutdown()
    t1 = next(r["wall_s"] for r in rows if r["workers"] == 1)
    for r in rows:
        r["speedup"] = t1 / r["wall_s"]
        r["efficiency"] = r["speedup"] / r["workers"]
    return {"kind": "orchestration", "latency_s": args.latency, "shards": args.shards, "rows": rows}


def tune(args: argparse.Namespace) -> dict:
    import numpy as np
    import ray
    import torch

    import envs
    from envs._tuning import TuneConfig, _grid
    from train._scale import ShardPool

    tc = TuneConfig().resolved()
    env = dataclasses.replace(tc.env, target_force=(20.0, 20.0), episode_seconds=tc.episode_seconds, profile="step")
    g = _grid(env, tc)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(g), args.worlds)
    lp, K = g[idx], rng.choice(np.asarray(tc.stiffnesses), args.worlds)
    steps = env.max_steps
    rows = []
    dev = args.device
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    envs.evaluate_params(env, lp[:4096], K[:4096], dev, 0)  # warm-up
    sync()
    t0 = time.perf_counter()
    envs.evaluate_params(env, lp, K, dev, 0)  # the unsharded reference in this process (one device)
    sync()
    wall = time.perf_counter() - t0
    rows.append({"impl": f"evaluate_params (1 {dev}, no Ray)", "gpus": 1, "wall_s": wall,
                 "world_steps_per_s": args.worlds * steps / wall})  # fmt: skip
    ray.init(address="local", include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})  # fmt: skip
    gpu = 1.0 if dev == "cuda" else 0.0
    try:
        with ShardPool(
            functools.partial(envs.PinnedWorlds, dev),
            gpus_per_worker=gpu,
            cpus_per_worker=1.0 - gpu,
            workers=max(args.gpus),
        ) as pool:
            for n in args.gpus:
                run = functools.partial(pool.map, workers=n)
                ev = envs.ShardedEvaluate(run, workers=n, shard_worlds=args.shard)
                ev(env, lp[: n * args.shard], K[: n * args.shard], dev, 0)  # warm every actor's batch
                t0 = time.perf_counter()
                ev(env, lp, K, dev, 0)
                wall = time.perf_counter() - t0
                rows.append({"impl": f"ShardedEvaluate ({n} {dev} actors)", "gpus": n, "wall_s": wall,
                             "world_steps_per_s": args.worlds * steps / wall})  # fmt: skip
            info = pool.info
    finally:
        ray.shutdown()
    base = next(r for r in rows if r["impl"].startswith("ShardedEvaluate (1 "))["world_steps_per_s"]  # same pool
    for r in rows:
        r["vs_1_gpu_actor"] = r["world_steps_per_s"] / base
    name = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
    return {"kind": "tune", "worlds": args.worlds, "steps": steps, "shard": args.shard, "rows": rows,
            "device_name": name, "workers": info}  # fmt: skip


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfw_learn import atomic_write_bytes

    rows = res["rows"]
    n = [r["workers"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(n, [r["speedup"] for r in rows], "o-", label="measured")
    ax.plot(n, n, "k--", lw=1, label="ideal (N)")
    ax.plot(n, [0.9 * x for x in n], ":", color="tab:red", lw=1, label="0.9 N (bar)")
    ax.set(xlabel="workers (Ray actors)", ylabel="speed-up vs 1 worker", xscale="log", yscale="log",
           title=f"orchestration: {res['shards']} shards of {res['latency_s']:g} s latency")  # fmt: skip
    ax.minorticks_off()
    ax.set_xticks(n, [str(x) for x in n])
    ax.set_yticks(n, [str(x) for x in n])
    ax.legend(fontsize=8)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    o = sub.add_parser("orchestration")
    o.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8])
    o.add_argument("--shards", type=int, default=32)
    o.add_argument("--latency", type=float, default=0.25)
    t = sub.add_parser("tune")
    t.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4])
    t.add_argument("--worlds", type=int, default=1 << 18)
    t.add_argument("--shard", type=int, default=16384)
    t.add_argument("--device", default="cuda", help="cuda (one actor per GPU) or cpu (one per CPU: a dry run)")
    for q in (o, t):
        q.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    res = orchestration(args) if args.what == "orchestration" else tune(args)
    from cfw_learn import atomic_write_json

    atomic_write_json(args.out / f"scale_{args.what}.json", res)
    if args.what == "orchestration":
        plot(res, args.out / "scale_orchestration.png")
    for r in res["rows"]:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
