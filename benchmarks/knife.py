"""Knife estimator runtime: CPU batch-1 latency, CUDA batch-1 latency (graph vs eager), batched throughput.

    python benchmarks/knife.py --out runs/bench_knife.json                      # CPU (+ CUDA when present)
    python benchmarks/knife.py --checkpoint runs/knife/model.pt --device cuda --out runs/gpu/bench_knife.json
    python benchmarks/knife.py --quick                                          # smoke run, few calls

Rows, all in one process, side by side with their baselines:

- ``cpu``: a 640×480 RGB frame → ``KnifeEstimator`` (OpenCV preprocessing included) and the preprocessed
  ``(1, 3, S, S)`` input alone, batch 1, p50/p95/max over ``--calls`` calls after a warm-up, per thread count (torch
  and OpenCV) and per variant: ``default`` (the OpenCV DNN backend), ``torch_jit`` (torch: BN folded,
  TorchScript-frozen, channels-last), ``torch_eager`` (BN folded, channels-last), ``eager_nchw_unfused`` (the plain
  model). Goal: p95 ≤ 10 ms with 2 threads, preprocessing included.
- ``preprocess``: OpenCV preprocessing alone (latency of one frame, throughput of a batch; CPU op).
- ``cuda`` (when a GPU is present): batch 1 median, CUDA graph vs eager: a 640×480 frame preprocessed on the GPU
  inside the graph (``frame_640x480``, the CUDA default) and by OpenCV on the host (``frame_640x480_host_pre``),
  the preprocessed input from the host (H2D + D2H + sync included) and already on the device (goal ≤ 1 ms);
  throughput at batch 256/1024/4096 with the preprocessed
  input already on the device, fp32 / bf16 / fp16, graph and eager (goal ≥ 20 000 images/s).
- ``sim`` (``--sim``): ``knife_net.stream_throughput(...)``: streamed generator (physics + randomization + render
  + sensor + preprocessing) images/s.

Without ``--checkpoint`` the model is the default ``ModelConfig`` with random weights (convolutions re-initialized
fan-in so activations have a trained-like scale instead of vanishing); timing does not depend on the values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import knife_net
from cfw_learn import atomic_write_json, resolve_device
from knife_net import KnifeEstimator, ModelConfig, PreprocessParams, build_model, load_checkpoint, preprocess_image

RANGES = {"dx_mm": [0.0, 20.0], "dz_mm": [0.0, 30.0], "dphi_deg": [0.0, 45.0]}
GOAL_CPU_P95_MS = 10.0
GOAL_GPU_MEDIAN_MS = 1.0
GOAL_GPU_IMAGES_S = 20_000.0


def _latency(fn, n: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    ts = np.empty(n)
    for i in range(n):
        t = time.perf_counter_ns()
        fn()
        ts[i] = time.perf_counter_ns() - t
    ts *= 1e-6
    return {
        "p50_ms": float(np.percentile(ts, 50)),
        "p95_ms": float(np.percentile(ts, 95)),
        "p99_ms": float(np.percentile(ts, 99)),
        "max_ms": float(ts.max()),
        "mean_ms": float(ts.mean()),
        "calls": n,
    }


def _throughput(fn, batch: int, sync, min_s: float) -> dict[str, float]:
    fn()
    sync()
    reps, t0 = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        if reps >= 3:
            sync()
            dt = time.perf_counter() - t0
            if dt >= min_s:
                break
    return {"images_per_s": batch * reps / dt, "batch": batch, "reps": reps, "s_per_batch": dt / reps}


def _model_and_params(args) -> tuple[torch.nn.Module, PreprocessParams, dict[str, Any], str]:
    if args.checkpoint is not None:
        model, ckpt = load_checkpoint(args.checkpoint)
        pre = PreprocessParams.from_dict(ckpt["preprocess"])
        if args.input_size is not None:
            pre = dataclasses.replace(pre, input_size=args.input_size)
        return model, pre, ckpt["label_ranges"], str(args.checkpoint)
    torch.manual_seed(0)
    model = build_model(ModelConfig()).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                torch.nn.init.kaiming_normal_(m.weight, mode="fan_in")
    pre = PreprocessParams(roi=(0.1, 0.0, 0.9, 1.0), input_size=args.input_size or 128)
    return model, pre, RANGES, "random-init ModelConfig()"


CPU_VARIANTS = {
    "default": {},  # backend auto = OpenCV DNN on the CPU
    "torch_jit": {"backend": "torch"},
    "torch_eager": {"backend": "torch", "jit": False},
    "eager_nchw_unfused": {"backend": "torch", "jit": False, "fuse_bn": False, "channels_last": False},
}


def bench_cpu(model, pre, ranges, args, frame: np.ndarray) -> list[dict[str, Any]]:
    rows = []
    x1 = preprocess_image(frame, pre)[None]
    variants = list(CPU_VARIANTS) if args.cpu_variants == "all" else ["default"]
    for threads in args.threads:
        for name in variants:
            est = KnifeEstimator(model, pre, ranges, device="cpu", threads=threads, **CPU_VARIANTS[name])
            cases = (
                ("frame_640x480", lambda est=est: est(frame)),
                ("preprocessed", lambda est=est: est.predict_preprocessed(x1)),
            )
            for what, fn in cases:
                r = _latency(fn, args.calls, args.warmup)
                row = {"section": "cpu", "variant": name, "threads": threads, "input": what, "batch": 1, **r}
                if what == "frame_640x480" and name == "default" and threads == 2:
                    row["goal"] = f"p95 <= {GOAL_CPU_P95_MS} ms"
                    row["ok"] = r["p95_ms"] <= GOAL_CPU_P95_MS
                rows.append(row)
                _print_row(row)
    return rows


def bench_preprocess(pre, args, frame: np.ndarray) -> list[dict[str, Any]]:
    import cv2

    out = np.empty((3, pre.input_size, pre.input_size), np.float32)
    r = _latency(lambda: preprocess_image(frame, pre, out), args.calls, args.warmup)
    rows = [{"section": "preprocess", "variant": "preprocess_image", "input": "frame_640x480", "batch": 1,
             "cv2_threads": cv2.getNumThreads(), **r}]  # fmt: skip
    frames = np.repeat(frame[None], 64, axis=0)
    t = _throughput(lambda: knife_net.preprocess_batch(frames, pre), 64, lambda: None, args.min_s)
    rows.append({"section": "preprocess", "variant": "preprocess_batch", "input": "frame_640x480", **t})
    for row in rows:
        _print_row(row)
    return rows


def bench_cuda(model, pre, ranges, args, frame: np.ndarray, dev) -> list[dict[str, Any]]:
    rows = []
    sync = torch.cuda.synchronize
    s = pre.input_size
    x1_host = preprocess_image(frame, pre)[None]
    x1_dev = torch.from_numpy(x1_host).to(dev.torch)
    for graph in (True, False):
        est = KnifeEstimator(model, pre, ranges, device=dev, cuda_graph=graph, batch_size_max=max(args.batches))
        host_pre = KnifeEstimator(model, pre, ranges, device=dev, cuda_graph=graph, device_preprocess=False)
        name = "graph" if graph else "eager"
        cases = (
            ("frame_640x480", lambda est=est: est(frame)),
            ("frame_640x480_host_pre", lambda est=host_pre: est(frame)),
            ("host_preprocessed", lambda est=est: est.predict_preprocessed(x1_host)),
            ("device_preprocessed", lambda est=est: (est.predict_tensor(x1_dev), sync())),
        )
        for what, fn in cases:
            r = _latency(fn, args.calls, args.warmup)
            row = {"section": "cuda", "variant": f"fp32_{name}", "input": what, "batch": 1, **r}
            if graph and what in ("host_preprocessed", "frame_640x480"):
                row["goal"] = f"median <= {GOAL_GPU_MEDIAN_MS} ms"
                row["ok"] = r["p50_ms"] <= GOAL_GPU_MEDIAN_MS
            rows.append(row)
            _print_row(row)
        del est, host_pre
    for precision in args.precisions:
        for graph in (True, False) if precision == "fp32" else (True,):
            est = KnifeEstimator(
                model, pre, ranges, device=dev, cuda_graph=graph, precision=precision, batch_size_max=max(args.batches)
            )
            for b in args.batches:
                x = torch.randn((b, 3, s, s), device=dev.torch)
                t = _throughput(lambda est=est, x=x: est.predict_tensor(x), b, sync, args.min_s)
                row = {"section": "cuda", "variant": f"{precision}_{'graph' if graph else 'eager'}",
                       "input": "device_preprocessed", **t}  # fmt: skip
                if b == max(args.batches) and graph:
                    row["goal"] = f">= {GOAL_GPU_IMAGES_S:.0f} images/s"
                    row["ok"] = t["images_per_s"] >= GOAL_GPU_IMAGES_S
                rows.append(row)
                _print_row(row)
                del x
            del est
            torch.cuda.empty_cache()
    return rows


def bench_sim(args) -> dict[str, Any]:
    """``knife_net.stream_throughput`` on ``--device`` (4096 worlds on CUDA, 16 on the CPU)."""
    return knife_net.stream_throughput(device=args.device, batches=2 if args.quick else 4)


def _print_row(row: dict[str, Any]) -> None:
    lab = f"{row['section']:<10} {row.get('variant', ''):<20} {row.get('input', ''):<20}"
    lab += f" thr={row['threads']:<2}" if "threads" in row else " " * 7
    lab += f" B={row.get('batch', 1):<5}"
    if "p50_ms" in row:
        val = f"p50 {row['p50_ms']:8.3f} ms  p95 {row['p95_ms']:8.3f} ms  max {row['max_ms']:8.2f} ms"
    else:
        val = f"{row['images_per_s']:12.0f} images/s"
    ok = "" if "ok" not in row else f"  [{'ok' if row['ok'] else 'MISS'}: {row['goal']}]"
    print(f"{lab} {val}{ok}", file=sys.stderr, flush=True)  # stdout stays free for `cfw knife bench --json`


def summarize(rows: list[dict[str, Any]], sim: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The goal rows as ``{"row", "value", "goal", "ok"}`` (what ``cfw knife report`` tabulates)."""
    out = []

    def pick(**kw):
        return [r for r in rows if all(r.get(k) == v for k, v in kw.items())]

    for r in pick(section="cpu", variant="default", threads=2):
        label = "640×480 frame incl. preprocessing" if r["input"] == "frame_640x480" else "preprocessed input"
        value = f"{r['p95_ms']:.2f} ms (p50 {r['p50_ms']:.2f}, max {r['max_ms']:.1f}, {r['calls']} calls)"
        row = {"row": f"CPU batch 1, {label}, 2 threads (p95)", "value": value}
        if "ok" in r:
            row.update(goal=r["goal"], ok=r["ok"])
        out.append(row)
    for r in pick(section="preprocess", variant="preprocess_image"):
        out.append({"row": "OpenCV preprocessing 640×480 → input (p50)", "value": f"{r['p50_ms']:.2f} ms"})
    for r in pick(section="cuda", batch=1, input="frame_640x480"):
        if "ok" in r:
            out.append({"row": f"CUDA batch 1, 640×480 frame preprocessed on the GPU, {r['variant']} (median)",
                        "value": f"{r['p50_ms']:.3f} ms", "goal": r["goal"], "ok": r["ok"]})  # fmt: skip
    for r in pick(section="cuda", batch=1, input="host_preprocessed"):
        row = {"row": f"CUDA batch 1, {r['variant']} (median, H2D + D2H incl.)", "value": f"{r['p50_ms']:.3f} ms"}
        if "ok" in r:
            row.update(goal=r["goal"], ok=r["ok"])
        out.append(row)
    for r in pick(section="cuda", input="device_preprocessed"):
        if "images_per_s" in r and "ok" in r:
            out.append({"row": f"CUDA batch {r['batch']}, {r['variant']} (input on device)",
                        "value": f"{r['images_per_s']:.0f} images/s", "goal": r["goal"], "ok": r["ok"]})  # fmt: skip
    if sim:
        out.append({"row": f"streamed generator, end to end ({sim['batch_worlds']} worlds, preprocessing incl.)",
                    "value": f"{sim['images_per_s']:.0f} images/s", "goal": "CPU ≥ 300, GPU ≥ 20 000",
                    "ok": sim["images_per_s"] >= (300 if sim["device"] == "cpu" else 20_000)})  # fmt: skip
    return out


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse ``argv`` (see ``--help``), run the benchmark, write ``--out`` and return the result dict."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None, help="knife checkpoint (else a random-init model)")
    ap.add_argument("--input-size", type=int, default=None, help="network input side (default: checkpoint's or 128)")
    ap.add_argument("--lcn-sigma", type=float, default=None, help="override the preprocessing's lcn_sigma_px")
    ap.add_argument("--blur-sigma", type=float, default=None, help="override the preprocessing's blur_sigma_px")
    ap.add_argument("--device", default="auto", help="auto: CPU rows always, CUDA rows when a GPU is present")
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch and OpenCV CPU thread counts")
    ap.add_argument("--cpu-variants", choices=["all", "default"], default="all")
    ap.add_argument("--calls", type=int, default=1000, help="timed calls per latency row")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16", "fp16"])
    ap.add_argument("--min-s", type=float, default=1.0, help="minimum seconds per throughput row")
    ap.add_argument("--skip-cpu", action="store_true", help="only the CUDA rows (and preprocessing)")
    ap.add_argument("--sim", action="store_true", help="also run knife_net.stream_throughput")
    ap.add_argument("--quick", action="store_true", help="smoke run: 30 calls, small batches")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_knife.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.calls, args.warmup, args.min_s, args.batches = 30, 5, 0.1, [16, 64]

    dev = resolve_device(args.device)
    model, pre, ranges, source = _model_and_params(args)
    for field, value in (("lcn_sigma_px", args.lcn_sigma), ("blur_sigma_px", args.blur_sigma)):
        if value is not None:
            pre = dataclasses.replace(pre, **{field: value})
    pre.validate()
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "benchmark": "knife estimator runtime",
        "model": source,
        "preprocess": pre.to_dict(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "device": str(dev),
        "gpu": torch.cuda.get_device_name(dev.torch) if dev.is_cuda else None,
        "device_name": torch.cuda.get_device_name(dev.torch) if dev.is_cuda else f"CPU: {_cpu_name()}",
        "goals": {
            "cpu_p95_ms": GOAL_CPU_P95_MS,
            "gpu_median_ms": GOAL_GPU_MEDIAN_MS,
            "gpu_images_s": GOAL_GPU_IMAGES_S,
        },
        "rows": [],
    }
    import cv2

    threads0 = torch.get_num_threads(), cv2.getNumThreads()
    if not args.skip_cpu:
        result["rows"] += bench_cpu(model, pre, ranges, args, frame)
    torch.set_num_threads(threads0[0])
    cv2.setNumThreads(threads0[1])
    result["rows"] += bench_preprocess(pre, args, frame)
    if dev.is_cuda:
        result["rows"] += bench_cuda(model, pre, ranges, args, frame, dev)
    if args.sim:
        result["sim"] = bench_sim(args)
        print("sim", json.dumps(result["sim"]), file=sys.stderr)
    result["summary"] = summarize(result["rows"], result.get("sim"))
    result["loadavg_start_end"] = [load0, os.getloadavg()]
    result["wall_s"] = time.perf_counter() - t0
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}", file=sys.stderr)
    return result


def main() -> None:
    """Command-line entry point."""
    run()


if __name__ == "__main__":
    main()
