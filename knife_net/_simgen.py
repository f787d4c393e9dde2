"""Dataset generation on the knife simulator: chunked, seeded, optionally in worker processes; and its benchmark.

``generate`` splits the deformation states into chunks of ``batch_worlds`` worlds; chunk ``k`` draws everything from
``np.random.default_rng([seed, k])`` and starts from the undeformed blade, so a chunk's output does not depend on
which process simulates it or what it simulated before: ``workers=N`` gives the same batches as ``workers=1``.
Workers are ``spawn``ed processes (Warp is not fork-safe), each with its own ``KnifeSim``; Warp runs a CPU kernel on
one core and holds the GIL, so processes (not threads) are what uses the cores. Re-exported by ``knife_net._sim``.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import os
import time
import traceback
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from cfw_learn import resolve_device

from ._sim import (
    PHI_MAX_DEG,
    CameraParams,
    KnifeParams,
    KnifeSim,
    randomization_profile,
    recommended_roi,
    sample_loads,
)

log = logging.getLogger(__name__)

__all__ = ["generate", "sim_dataset_meta", "sim_label_ranges", "sim_throughput"]


def sim_label_ranges(knife: KnifeParams, phi_max_deg: float) -> dict[str, list[float]]:
    """Declared label ranges (normalization and loader bounds) of a simulated set whose loads aim at ``phi_max_deg``."""
    L = float(knife.length_mm)
    return {
        "dx_mm": [-1.0, round(0.3 * L, 1)],
        "dz_mm": [-1.0, round(0.65 * L, 1)],
        "dphi_deg": [-1.0, phi_max_deg + 10],
    }


def sim_dataset_meta(
    knife: KnifeParams, camera: CameraParams, phi_max_deg: float, input_size: int, generator: dict[str, Any]
) -> dict[str, Any]:
    """``DatasetWriter`` meta of a simulated set: camera, knife, label ranges, preprocessing ROI, generator config."""
    return {
        "camera": camera,
        "knife": knife,
        "label_ranges": sim_label_ranges(knife, phi_max_deg),
        "source": "sim",
        "preprocess": {"roi": list(recommended_roi(camera, knife, phi_max_deg)), "input_size": input_size},
        "generator": generator,
    }


def generate(
    knife: KnifeParams | None = None,
    camera: CameraParams | None = None,
    n_states: int = 64,
    frames_per_state: int = 4,
    profile: str = "train",
    seed: int = 0,
    device: str | None = None,
    batch_worlds: int = 64,
    phi_max_deg: float = PHI_MAX_DEG,
    moment_frac: float = 0.0,
    augment: bool = True,
    state_offset: int = 0,
    workers: int = 1,
) -> Iterator[dict[str, Any]]:
    """Synthetic RGB-D images with labels, one batch (one frame of up to ``batch_worlds`` states) at a time.

    States are simulated in chunks of ``batch_worlds`` (chunk ``k`` = states ``k·B .. k·B+B−1``); each chunk starts
    from the undeformed blade and draws everything (loads, appearance, camera jitter, augmentation) from its own
    stream ``np.random.default_rng([seed, k])``. Each state is rendered ``frames_per_state`` times with fresh
    appearance/camera jitter (and image-space augmentation when ``augment``); its labels come from the simulator
    state after the settle. The output therefore depends on ``seed``, ``batch_worlds`` and the other arguments but
    **not** on ``workers``.

    Args:
        knife: blade (default ``KnifeParams()``).
        camera: mount camera (default ``CameraParams()``: the cropped 128 × 84 view).
        n_states: deformation states; ``frames_per_state`` images each.
        frames_per_state: renders per state (appearance, camera jitter and augmentation redrawn per frame).
        profile: ``"train"``, ``"ood"`` or ``"none"`` (``randomization_profile`` and ``augment_profile``).
        seed: base seed (int >= 0).
        device: ``"cpu"``, ``"cuda"``, ``"auto"`` or ``None`` (``cfw_learn.resolve_device``).
        batch_worlds: parallel worlds ``B`` per chunk (the last chunk may be partly used).
        phi_max_deg: tip angle that the largest sampled loads reach (``sample_loads``).
        moment_frac: tip-moment share of the loads (``sample_loads``).
        augment: apply the image-space augmentation (``knife_net._augment``) to ``rgb``.
        state_offset: added to the yielded ``state_ids``.
        workers: ``1`` simulates in this process; ``N > 1`` starts ``N`` worker processes (``spawn``; each imports
            ``knife_net`` and builds its own ``KnifeSim``, a few seconds of start-up), chunk ``k`` going to worker
            ``k mod N``; batches are yielded in chunk order. Use ``workers = cores`` on CPU (Warp runs one CPU
            kernel on one core); on CUDA ``1`` with a large ``batch_worlds``. A script that calls this with
            ``workers > 1`` needs the usual ``if __name__ == "__main__":`` guard (``spawn`` re-imports it).

    Yields:
        dicts with ``rgb`` uint8 ``(B, H, W, 3)``, ``depth`` uint16 ``(B, H, W)`` mm (clean: no image noise),
        ``labels`` float ``(B, 3)`` ``[dx_mm, dz_mm, dphi_deg]``, ``state_ids`` int64 ``(B,)`` and ``params``:
        a dict of per-image columns (loads, appearance, augmentation, ``frame``).
    """
    knife = knife or KnifeParams()
    camera = camera or CameraParams()
    if not (
        isinstance(n_states, int) and n_states >= 1 and isinstance(frames_per_state, int) and frames_per_state >= 1
    ):
        raise ValueError(f"n_states and frames_per_state must be ints >= 1, got {n_states!r}, {frames_per_state!r}")
    if not (isinstance(workers, int) and 1 <= workers <= 64):
        raise ValueError(f"workers must be an int in [1, 64], got {workers!r}")
    if not (isinstance(batch_worlds, int) and batch_worlds >= 1):
        raise ValueError(f"batch_worlds must be an int >= 1, got {batch_worlds!r}")
    if not (isinstance(seed, int) and seed >= 0):
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    knife.validate()
    camera.validate()
    randomization_profile(profile)  # fail early on a bad profile name
    job = _Job(
        knife=knife, camera=camera, n_states=n_states, frames_per_state=frames_per_state, profile=profile, seed=seed,
        device=device, nworld=min(batch_worlds, n_states), phi_max_deg=phi_max_deg, moment_frac=moment_frac,
        augment=augment, state_offset=state_offset,
    )  # fmt: skip
    n_chunks = -(-n_states // job.nworld)
    workers = min(workers, n_chunks)
    if workers == 1:
        yield from _run_chunks(job, range(n_chunks))
    else:
        yield from _run_parallel(job, n_chunks, workers)


@dataclasses.dataclass
class _Job:
    """Everything a (worker) process needs to simulate chunks of ``generate``."""

    knife: KnifeParams
    camera: CameraParams
    n_states: int
    frames_per_state: int
    profile: str
    seed: int
    device: str | None
    nworld: int
    phi_max_deg: float
    moment_frac: float
    augment: bool
    state_offset: int


def _run_chunks(
    job: _Job, chunks: Iterable[int], sim: KnifeSim | None = None, timer: dict[str, float] | None = None
) -> Iterator[dict[str, Any]]:
    """Simulate the given chunks in this process, one yielded batch per frame (``timer``: stage seconds).

    Chunk ``k`` draws loads and appearance from ``default_rng([seed, k])`` and the image augmentation from its own
    stream ``default_rng([seed, k, 1])`` (so the augmentation could run elsewhere without changing the output; an
    augmentation thread overlapping the render was tried and gave no measurable gain on the 2-core CPU). The next
    frame's appearance is drawn in a thread while the current one renders (``rng`` is used in the same order).
    """
    from ._augment import augment_images, augment_profile

    rand, aug = randomization_profile(job.profile), augment_profile(job.profile)
    B = job.nworld
    sim = sim or KnifeSim(job.knife, job.camera, nworld=B, device=job.device, seed=job.seed)
    clock = _StageClock(timer, sim.device.is_cuda)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="knife-draw") as pool:
        for k in chunks:
            rng = np.random.default_rng([job.seed, k])
            rng_aug = np.random.default_rng([job.seed, k, 1])
            start = k * B
            n = min(B, job.n_states - start)
            with clock("physics"):
                loads = sample_loads(job.knife, B, rng, phi_max_deg=job.phi_max_deg, moment_frac=job.moment_frac)
                sim.reset_state()
                sim.set_loads(loads["force_n"], loads["moment_nm"])
                sim.settle()
                labels = sim.ground_truth()
            draw = pool.submit(sim.draw_appearance, rand, rng)
            for frame in range(job.frames_per_state):
                with clock("randomize"):
                    fields, cols = draw.result()
                    sim.apply_appearance(fields)
                if frame + 1 < job.frames_per_state:  # the next frame's draws overlap this render (same stream order)
                    draw = pool.submit(sim.draw_appearance, rand, rng)
                with clock("render"):
                    rgb, depth = sim.render()
                if job.augment:
                    with clock("augment"):
                        rgb, acols = augment_images(rgb, aug, rng_aug)
                    cols.update(acols)
                cols.update({c: loads[c] for c in ("alpha", "beta_deg", "mu")})
                cols["force_n"] = np.hypot(loads["force_n"][:, 0], loads["force_n"][:, 1])
                cols["moment_nm"] = loads["moment_nm"]
                cols["frame"] = np.full(B, frame)
                cols["settle_steps"] = np.full(B, sim.last_settle_steps)
                yield {
                    "rgb": rgb[:n],
                    "depth": depth[:n],
                    "labels": labels[:n].copy(),
                    "state_ids": np.arange(start, start + n, dtype=np.int64) + job.state_offset,
                    "params": {c: np.asarray(v)[:n] for c, v in cols.items()},
                }


class _StageClock:
    """Context-manager factory adding wall seconds per stage to a dict (synchronizing CUDA first); no-op if None."""

    def __init__(self, timer: dict[str, float] | None, cuda: bool) -> None:
        self.timer, self.cuda = timer, cuda

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if self.timer is None:
            yield
            return
        if self.cuda:
            __import__("warp").synchronize()
        t0 = time.perf_counter()
        yield
        if self.cuda:
            __import__("warp").synchronize()
        self.timer[stage] = self.timer.get(stage, 0.0) + time.perf_counter() - t0


def _worker_main(job: _Job, worker: int, n_workers: int, n_chunks: int, queue: Any) -> None:
    """Worker process: simulate chunks ``worker, worker + n_workers, ...`` and put each batch on ``queue``."""
    try:
        import cv2

        cv2.setNumThreads(1)  # one core per worker: no oversubscription
        for batch in _run_chunks(job, range(worker, n_chunks, n_workers)):
            queue.put(("batch", batch))
        queue.put(("done", None))
    except BaseException:  # noqa: BLE001 - forwarded to the parent, which raises
        queue.put(("error", traceback.format_exc()))


def _run_parallel(job: _Job, n_chunks: int, n_workers: int) -> Iterator[dict[str, Any]]:
    """Fan chunks out to ``n_workers`` spawned processes and yield their batches in chunk order."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queues = [ctx.Queue(maxsize=2 * job.frames_per_state) for _ in range(n_workers)]
    procs = [
        ctx.Process(target=_worker_main, args=(job, w, n_workers, n_chunks, queues[w]), daemon=True, name=f"knife-{w}")
        for w in range(n_workers)
    ]
    for p in procs:
        p.start()
    log.info("generate: %d worker processes for %d chunks of %d worlds", n_workers, n_chunks, job.nworld)
    try:
        for k in range(n_chunks):
            w = k % n_workers
            for _ in range(job.frames_per_state):
                kind, payload = _get(queues[w], procs[w])
                if kind == "error":
                    raise RuntimeError(f"knife simulator worker {w} failed:\n{payload}")
                if kind != "batch":
                    raise RuntimeError(f"knife simulator worker {w} stopped early ({kind!r}) at chunk {k}")
                yield payload
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        for q in queues:
            q.close()
            q.cancel_join_thread()


def _get(queue: Any, proc: Any) -> tuple[str, Any]:
    """Next message of a worker; raises if the worker died without sending one."""
    import queue as queue_mod

    while True:
        try:
            return queue.get(timeout=1.0)
        except queue_mod.Empty:
            if not proc.is_alive():
                try:
                    return queue.get(timeout=1.0)
                except queue_mod.Empty:
                    raise RuntimeError(f"knife simulator worker {proc.name} died (exit code {proc.exitcode})") from None


def sim_throughput(
    device: str | None = None,
    n_images: int | None = None,
    workers: int = 1,
    batch_worlds: int | None = None,
    frames_per_state: int = 4,
    augment: bool = True,
    width: int | None = None,
    height: int | None = None,
    quick: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Benchmark of the simulator + renderer (+ augmentation): images/s end to end, per-stage times, render-only.

    Three measurements, each after a warm-up (kernel compilation/loading is excluded):

    - ``stages_ms_per_image``: in this process, one ``KnifeSim`` of ``batch_worlds`` worlds running the exact
      ``generate`` loop with a stage clock (CUDA synchronized at the stage boundaries): ``physics`` (load draw,
      reset, settle, ground truth; per image = per state / ``frames_per_state``), ``randomize``, ``render``
      (ray cast + pack + device→host copy) and ``augment``.
    - ``render_only_images_per_s``: BVH refit + ray cast only, device buffers, no host copy, synchronized.
    - ``images_per_s``: ``generate(..., workers=workers)`` end to end, counted from the first yielded batch (worker
      start-up, reported as ``startup_s``, excluded).

    Args:
        device: ``cpu``/``cuda``/``auto``/``None``.
        n_images: images of the end-to-end run (default 2048 on CPU, 64 Ki per worker on CUDA; ``quick``: 256 /
            16 Ki per worker).
        workers: processes of the end-to-end run.
        batch_worlds: worlds per batch (default 64 on CPU, 4096 on CUDA).
        frames_per_state: renders per settled state.
        augment: include the image-space augmentation.
        width: render width (default: ``CameraParams().width``, the cropped 128 × 84 view).
        height: render height (default: ``CameraParams().height``).
        quick: smaller defaults for a smoke run.
        seed: generation seed.

    Returns:
        JSON-ready dict: ``device``, ``images_per_s``, ``render_only_images_per_s``, ``stages_ms_per_image``,
        ``startup_s``, ``n_images``, ``workers``, ``batch_worlds``, ``frames_per_state``, ``augment``, ``width``,
        ``height``, ``cpu_count``, ``load_avg``.
    """
    dev = resolve_device(device)
    cuda = dev.is_cuda
    B = batch_worlds or (4096 if cuda else 64)
    cam = CameraParams()
    cam = dataclasses.replace(cam, width=width or cam.width, height=height or cam.height)
    if n_images is None:
        # on CUDA, four chunks per worker: the steady state, not the drain of queues filled during start-up
        n_images = (16384 if quick else 65536) * workers if cuda else (256 if quick else 2048)
    if not (isinstance(n_images, int) and n_images >= 1):
        raise ValueError(f"n_images must be an int >= 1, got {n_images!r}")
    job = _Job(
        knife=KnifeParams(), camera=cam, n_states=10**9, frames_per_state=frames_per_state, profile="train",
        seed=seed, device=dev.warp, nworld=B, phi_max_deg=PHI_MAX_DEG, moment_frac=0.0, augment=augment, state_offset=0,
    )  # fmt: skip
    wp = __import__("warp")
    sim = KnifeSim(job.knife, cam, nworld=B, device=dev.warp, seed=seed)
    for _ in _run_chunks(job, [0], sim=sim):  # warm-up: compile/load every kernel
        pass
    # Stage times over enough chunks for ~max(n_images / 4, 2 chunks) images.
    timer: dict[str, float] = {}
    n_chunks = max(2, -(-n_images // (4 * B * frames_per_state)))
    n_stage = 0
    for batch in _run_chunks(job, range(1, 1 + n_chunks), sim=sim, timer=timer):
        n_stage += len(batch["labels"])
    stages = {k: 1e3 * v / n_stage for k, v in timer.items()}
    # Render only: device buffers, synchronized, no host copy.
    reps = max(3, -(-n_images // (4 * B)))
    with wp.ScopedDevice(dev.warp):
        sim.render_device()
        wp.synchronize()
        t0 = time.perf_counter()
        for _ in range(reps):
            sim.render_device()
        wp.synchronize()
        render_only = reps * B / (time.perf_counter() - t0)
    del sim
    # End to end through generate (the CLI's path).
    n_states = -(-n_images // frames_per_state)
    t0 = time.perf_counter()
    gen = generate(
        job.knife, cam, n_states=n_states, frames_per_state=frames_per_state, seed=seed, device=dev.warp,
        batch_worlds=B, augment=augment, workers=workers,
    )  # fmt: skip
    first = next(gen)
    t1 = time.perf_counter()
    n = 0
    for batch in gen:
        n += len(batch["labels"])
    t2 = time.perf_counter()
    rate = n / (t2 - t1) if n else len(first["labels"]) / (t1 - t0)
    res = {
        "device": str(dev.warp) if not cuda else f"{dev.warp} ({wp.get_device(dev.warp).name})",
        "images_per_s": float(rate),
        "render_only_images_per_s": float(render_only),
        "stages_ms_per_image": {k: round(v, 4) for k, v in stages.items()},
        "stages_images_per_s": float(1e3 / sum(stages.values())),
        "startup_s": float(t1 - t0),
        "n_images": int(n + len(first["labels"])),
        "workers": workers,
        "batch_worlds": B,
        "frames_per_state": frames_per_state,
        "augment": augment,
        "width": cam.width,
        "height": cam.height,
        "cpu_count": os.cpu_count(),
        "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    log.info("sim_throughput: %s", res)
    return res
