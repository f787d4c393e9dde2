"""``cfw safety bench``: per-cycle latency of the safety cycle, Warp vs NumPy vs torch, in one process.

Cases (each a full cycle: sensor data → voxels with self-removal → window → collision → result):

* ``a`` — one 640×480 uint16 depth image on the **CPU** (Warp CPU kernels);
* ``b`` — two 640×480 depth images on the **GPU**, the whole device part replayed as one CUDA graph
  (``wp.ScopedCapture``); the images cross host→device from pinned memory inside the graph;
* ``c`` — a 1 M-point organized cloud (NaN for no return) on the selected device.

Latency is wall time per cycle (host work, transfers and synchronization included); on CUDA each kernel's
device time is also reported (``wp.timing_begin``, un-captured replay). The baselines run the same cycle
(:mod:`._baselines`) and their decisions are compared with Warp's.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import time
import traceback
from collections.abc import Callable

import numpy as np
import torch
import warp as wp

from cfw_learn import Config, check, resolve_device, warp_module

from ._baselines import BaselineCycle
from ._camera import Intrinsics, look_at
from ._monitor import N_RESULT, MonitorConfig, SafetyMonitor
from ._sensors import Box, BoxSet, DepthCamera, render_depth
from ._table52 import Experiment, Table52Config

log = logging.getLogger(__name__)


@dataclasses.dataclass
class BenchConfig(Config):
    """``cfw safety bench`` options.

    Attributes:
        cycles: Timed cycles of the Warp pipeline per case (≥ 10 000 for the report).
        baseline_cycles: Timed cycles of each baseline per case.
        warmup: Untimed cycles first (kernel load, caches).
        cases: Which of ``a``, ``b``, ``c`` to run (``b`` needs CUDA).
        width: Depth image width (px).
        height: Depth image height (px).
        n_points: Points of case ``c``.
        voxel_size: Voxel edge (m).
        kernel_timing_cycles: Un-captured cycles timed per kernel on CUDA.
        seed: Noise seed.
    """

    cycles: int = 10000
    baseline_cycles: int = 100
    warmup: int = 20
    cases: tuple[str, ...] = ("a", "b", "c")
    width: int = 640
    height: int = 480
    n_points: int = 1_000_000
    voxel_size: float = 0.02
    kernel_timing_cycles: int = 200
    seed: int = 0

    def validate(self) -> None:
        """Check ranges."""
        check(self.cycles >= 1, "cycles", self.cycles, "an integer >= 1")
        check(self.baseline_cycles >= 0, "baseline_cycles", self.baseline_cycles, "an integer >= 0")
        check(self.warmup >= 0, "warmup", self.warmup, "an integer >= 0")
        check(len(self.cases) >= 1 and set(self.cases) <= {"a", "b", "c"}, "cases", self.cases, "a subset of a, b, c")
        check(8 <= self.width <= 4096 and 8 <= self.height <= 4096, "width/height", (self.width, self.height),
              "8..4096 px")  # fmt: skip
        check(1 <= self.n_points <= 50_000_000, "n_points", self.n_points, "1..5e7")
        check(0.005 <= self.voxel_size <= 0.2, "voxel_size", self.voxel_size, "[0.005, 0.2] m")
        check(self.kernel_timing_cycles >= 0, "kernel_timing_cycles", self.kernel_timing_cycles, "an integer >= 0")


def _stats(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e3
    if a.size == 0:
        return {"cycles": 0}
    return {"cycles": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}  # fmt: skip


def _timed(
    fn: Callable[[], object], n: int, warmup: int, sync: Callable[[], None] | None = None
) -> tuple[dict, object]:
    out = None
    for _ in range(warmup):
        out = fn()
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        if sync is not None:
            sync()
        samples.append(time.perf_counter() - t0)
    return _stats(samples), out


class Scene:
    """The Table 5.2 cell (robot mid-path, obstacle) plus a floor and back walls so most pixels return."""

    def __init__(self, cfg: BenchConfig, device):
        tcfg = Table52Config(voxel_size=cfg.voxel_size, n_cameras=2, camera_noise_m=0.002)
        self.exp = Experiment(tcfg, device)
        self.q = self.exp.q_path[len(self.exp.q_path) // 4]
        self.qd = 0.5 * (self.exp.q_path[1] - self.exp.q_path[0]) / max(float(self.exp.sweep.s[1]), 1e-9)  # 0.5 m/s
        room = [*self.exp.obstacle, Box((0.0, 0.0, -0.3), (3.0, 3.0, 0.05)), Box((2.2, 0.0, 1.0), (0.05, 3.0, 1.5)),
                Box((0.0, -2.2, 1.0), (3.0, 0.05, 1.5))]  # fmt: skip
        self.boxes = BoxSet(room, device)
        intr = Intrinsics.from_fov(cfg.width, cfg.height, 70.0)
        eyes = [(1.9, 0.6, 1.5), (-0.4, 1.3, 1.7)]
        self.cams = [DepthCamera(intr, tuple(map(tuple, look_at(e, (0.8, -0.15, 0.3)))), noise_std_m=0.002)
                     for e in eyes]  # fmt: skip
        caps = self.exp.volume.world_capsules_q(self.q)
        self.depth_m = [render_depth(c, self.boxes, caps, seed=cfg.seed + i).numpy() for i, c in enumerate(self.cams)]
        self.depth_mm = [np.round(d * 1000.0).astype(np.uint16) for d in self.depth_m]

    def cloud(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """An organized cloud of ``n`` points (camera 0 rendered at ≥ n pixels; NaN where there is no return)."""
        w = int(np.ceil(np.sqrt(n * 4 / 3)))
        h = int(np.ceil(n / w))
        cam = DepthCamera(Intrinsics.from_fov(w, h, 70.0), self.cams[0].T_world_cam, noise_std_m=0.002)
        d = render_depth(cam, self.boxes, self.exp.volume.world_capsules_q(self.q), seed=99).numpy().ravel()[:n]
        intr = cam.intrinsics
        idx = np.arange(n)
        u, v = (idx % w).astype(np.float32), (idx // w).astype(np.float32)
        p = np.stack([(u - intr.cx) * d / intr.fx, (v - intr.cy) * d / intr.fy, d], axis=1).astype(np.float32)
        p[d == 0] = np.nan
        return p, cam.pose


def _monitor(scene: Scene, n_sensors: int) -> SafetyMonitor:
    cfg = MonitorConfig(separation=scene.exp.cfg.separation(), max_sensor_age_s=1.0)
    return SafetyMonitor(scene.exp.sweep, n_sensors, cfg)


def _agree(res, base) -> dict:
    same_hit = res.first_hit_sample == base.first_hit_sample
    return {"stop": bool(res.stop) == bool(base.stop), "first_hit_sample": same_hit,
            "window": tuple(res.window or ()) == tuple(base.window)}  # fmt: skip


def _cpu_depth_case(cfg: BenchConfig, scene: Scene, n_img: int) -> dict:
    mon = _monitor(scene, n_img)
    imgs, cams = scene.depth_mm[:n_img], scene.cams[:n_img]
    t = [0.0]

    def cycle():
        t[0] += 1e-3
        for i, (img, c) in enumerate(zip(imgs, cams, strict=True)):
            mon.update_depth(i, img, c.intrinsics, c.pose, t[0], scene.q, depth_scale=0.001)
        return mon.check(scene.q, scene.qd, t[0])

    stats, res = _timed(cycle, cfg.cycles, cfg.warmup)
    out = {"warp": stats, "result": {"stop": res.stop, "reason": res.reason.value, "first_hit": res.first_hit_sample,
                                     "occupied": int(mon.occ.occupied().size)}}  # fmt: skip
    out.update(
        _baselines(
            cfg,
            scene,
            mon,
            res,
            lambda b: b.cycle(imgs, [c.intrinsics for c in cams], [c.pose for c in cams], scene.q, scene.qd, 0.001),
        )
    )
    return out


def _baselines(cfg, scene, mon, res, call, torch_device="cpu") -> dict:
    out = {}
    for name, dev in (("numpy", "cpu"), ("torch", torch_device)):
        if cfg.baseline_cycles == 0:
            break
        base = BaselineCycle(scene.exp.sweep, name, dev, mon.config)
        sync = torch.cuda.synchronize if (name == "torch" and str(dev).startswith("cuda")) else None
        stats, b = _timed(lambda base=base: call(base), cfg.baseline_cycles, min(cfg.warmup, 3), sync)
        out[name] = {**stats, "device": str(dev), "agree_with_warp": _agree(res, b), "occupied": b.n_occupied}
    return out


class GraphCycle:
    """The device part of a cycle captured once as a CUDA graph and replayed (inputs via pinned buffers)."""

    def __init__(self, mon: SafetyMonitor, scene: Scene, n_img: int = 0, cloud: tuple | None = None):
        d = mon.device.warp
        self.mon, self.scene, self.d = mon, scene, d
        self.stream = wp.get_stream(d)
        torch.cuda.set_stream(wp.stream_to_torch(self.stream))  # torch FK and Warp kernels on one stream
        self.frames = wp.zeros((1, 11), dtype=wp.mat44, device=d)
        self.jac = wp.zeros((6, 6), dtype=float, device=d)
        self.q_host = wp.zeros(6, dtype=float, device="cpu", pinned=True)
        self.aux_host = wp.array(mon.aux_inputs(1e-3, None), dtype=float, device="cpu", pinned=True)
        self.aux_host.numpy()[0] = 1e-3  # a check every millisecond: the previous one is 1 ms old
        self.qd_host = wp.zeros(6, dtype=float, device="cpu", pinned=True)
        self.res_host = wp.zeros(N_RESULT, dtype=float, device="cpu", pinned=True)
        vol = mon.volume
        self.caps = [vol.world_capsules(vol.kin32.fk(scene.q[None]), out=vol.empty_world_capsules(1))
                     for _ in range(max(n_img, 1))]  # fmt: skip
        self.host, self.dev = [], []
        for img in scene.depth_mm[:n_img]:
            self.host.append(wp.array(img, dtype=wp.uint16, device="cpu", pinned=True))
            self.dev.append(wp.zeros(img.shape, dtype=wp.uint16, device=d))
        if cloud is not None:
            self.host.append(wp.array(cloud[0], dtype=wp.vec3, device="cpu", pinned=True))
            self.dev.append(wp.zeros(cloud[0].shape[0], dtype=wp.vec3, device=d))
        self.n_img, self.cloud = n_img, cloud
        self._inputs()
        self._device_part()  # loads the modules outside the capture
        wp.synchronize_stream(self.stream)
        with wp.ScopedCapture(device=d) as cap:
            self._device_part()
        self.graph = cap.graph

    def _device_part(self) -> None:
        from ._grid import voxelize_depth, voxelize_points

        mon, sc, caps = self.mon, self.scene, self.caps
        wp.copy(mon.q_dev, self.q_host)
        wp.copy(mon.aux, self.aux_host)
        wp.copy(mon.qd_dev, self.qd_host)
        for h, dv in zip(self.host, self.dev, strict=True):
            wp.copy(dv, h)
        for i in range(mon.n_sensors):
            mon.occ.clear(i)
        for i in range(self.n_img):
            c = sc.cams[i]
            voxelize_depth(mon.occ, self.dev[i], c.intrinsics, c.pose, sensor=i, depth_scale=0.001,
                           self_capsules=caps[i], margin=mon.config.self_margin_m)  # fmt: skip
        if self.cloud is not None:
            voxelize_points(mon.occ, self.dev[-1], self.cloud[1], sensor=0, self_capsules=caps[0],
                            margin=mon.config.self_margin_m)  # fmt: skip
        mon.launch_check(self.frames, self.jac)
        wp.copy(self.res_host, mon.result)

    def _inputs(self) -> None:
        sc = self.scene
        self.q_host.numpy()[:] = sc.q
        self.qd_host.numpy()[:] = sc.qd
        F, J = self.mon.volume.kin32.fk_jacobian(sc.q[None])
        wp.copy(self.frames, wp.from_torch(F.contiguous(), dtype=wp.mat44))
        wp.copy(self.jac, wp.from_torch(J[0].contiguous()))

    def run(self) -> np.ndarray:
        """One cycle: inputs and FK, graph replay, result read-back (synchronized)."""
        self._inputs()
        wp.capture_launch(self.graph)
        wp.synchronize_stream(self.stream)
        return self.res_host.numpy().copy()

    def kernel_times(self, n: int) -> dict:
        """Per-kernel device time (µs) over ``n`` un-captured cycles."""
        if n <= 0:
            return {}
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
        for _ in range(n):
            self._inputs()
            self._device_part()
        results = wp.timing_end()
        per: dict[str, list[float]] = {}
        for r in results:
            per.setdefault(str(getattr(r, "name", "?")), []).append(1e3 * float(getattr(r, "elapsed", 0.0)))
        return {k: {"median_us": float(np.median(v)), "max_us": float(np.max(v)), "calls": len(v)}
                for k, v in sorted(per.items())}  # fmt: skip


def _gpu_case(cfg: BenchConfig, scene: Scene, n_img: int, cloud=None) -> dict:
    mon = _monitor(scene, max(n_img, 1))
    g = GraphCycle(mon, scene, n_img, cloud)
    stats, r = _timed(g.run, cfg.cycles, cfg.warmup)
    res = mon.decode(r, 0.0)
    out = {"warp_cuda_graph": stats, "kernels": g.kernel_times(cfg.kernel_timing_cycles),
           "result": {"stop": res.stop, "reason": res.reason.value, "first_hit": res.first_hit_sample}}  # fmt: skip
    if cloud is None:
        imgs, cams = scene.depth_mm[:n_img], scene.cams[:n_img]
        call = lambda b: b.cycle(imgs, [c.intrinsics for c in cams], [c.pose for c in cams], scene.q, scene.qd, 0.001)  # noqa: E731
    else:
        call = lambda b: b.cycle_points(cloud[0], cloud[1], scene.q, scene.qd)  # noqa: E731
    out.update(_baselines(cfg, scene, mon, res, call, torch_device=str(mon.device.torch)))
    return out


def _cpu_points_case(cfg: BenchConfig, scene: Scene, cloud) -> dict:
    mon = _monitor(scene, 1)
    t = [0.0]

    def cycle():
        t[0] += 1e-3
        mon.update_points(0, cloud[0], cloud[1], t[0], scene.q)
        return mon.check(scene.q, scene.qd, t[0])

    stats, res = _timed(cycle, cfg.cycles, cfg.warmup)
    out = {"warp": stats, "result": {"stop": res.stop, "reason": res.reason.value, "first_hit": res.first_hit_sample}}
    out.update(_baselines(cfg, scene, mon, res, lambda b: b.cycle_points(cloud[0], cloud[1], scene.q, scene.qd)))
    return out


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo").read().splitlines():  # noqa: SIM115
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_bench(cfg: BenchConfig, device="cpu") -> dict:
    """Run the benchmark cases; returns a JSON-able dict with p50/p99/max per implementation and case."""
    cfg.validate()
    dev = resolve_device(device)
    warp_module()
    import os

    out: dict = {"cpu": _cpu_name(), "cpu_threads": os.cpu_count(), "device": str(dev), "config": cfg.to_dict()}
    if dev.is_cuda:
        out["gpu"] = torch.cuda.get_device_name(dev.torch)
    cases = {}
    cpu_scene = gpu_scene = None
    for case in cfg.cases:
        try:
            if case == "a":
                cpu_scene = cpu_scene or Scene(cfg, "cpu")
                cases[f"a_1x{cfg.width}x{cfg.height}_depth_cpu"] = _cpu_depth_case(cfg, cpu_scene, 1)
            elif case == "b":
                if not dev.is_cuda:
                    cases[f"b_2x{cfg.width}x{cfg.height}_depth_gpu"] = {"skipped": "needs --device cuda"}
                    continue
                gpu_scene = gpu_scene or Scene(cfg, dev)
                cases[f"b_2x{cfg.width}x{cfg.height}_depth_gpu"] = _gpu_case(cfg, gpu_scene, 2)
            elif case == "c":
                if dev.is_cuda:
                    gpu_scene = gpu_scene or Scene(cfg, dev)
                    cases[f"c_{cfg.n_points}_points_gpu"] = _gpu_case(cfg, gpu_scene, 0, gpu_scene.cloud(cfg.n_points))
                else:
                    cpu_scene = cpu_scene or Scene(cfg, "cpu")
                    cases[f"c_{cfg.n_points}_points_cpu"] = _cpu_points_case(
                        cfg, cpu_scene, cpu_scene.cloud(cfg.n_points)
                    )
        except Exception as e:  # noqa: BLE001 - one failing case must not hide the others' numbers
            log.error("bench case %s failed: %s", case, e)
            cases[case] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
    out["cases"] = cases
    return out


def format_bench(res: dict) -> str:
    """A plain-text table of the benchmark."""
    lines = [f"cpu: {res.get('cpu')}  gpu: {res.get('gpu', '-')}",
             f"{'case':34} {'impl':16} {'cycles':>7} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}"]  # fmt: skip
    for case, r in res["cases"].items():
        for impl in ("warp", "warp_cuda_graph", "numpy", "torch"):
            if impl in r and "p50_ms" in r[impl]:
                s = r[impl]
                lines.append(
                    f"{case:34} {impl:16} {s['cycles']:7d} {s['p50_ms']:8.3f} {s['p99_ms']:8.3f} {s['max_ms']:8.3f}"
                )
        if "error" in r or "skipped" in r:
            lines.append(f"{case:34} {r.get('error') or r.get('skipped')}")
    return "\n".join(lines)
