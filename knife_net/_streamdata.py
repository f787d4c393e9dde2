"""Datasets and throughput of :class:`knife_net.KnifeStream`: fixed, seeded sets on disk in the documented format.

:func:`write_stream_dataset` renders a stream profile and writes the frames, clean depth and labels with
:class:`knife_net.DatasetWriter` (docs/DATASET.md), one row per frame with the frame's generation parameters
(geometry, loads, scene, camera mount error, sensor) as extra columns; ``meta.json``'s ``generator`` records the
profile, seed and stream settings, so a set is reproducible and an evaluation can tell whether it shares states with
a training run (:func:`shared_states`). :func:`frame_camera_pose` rebuilds a frame's true ``T_mount_cam`` from its
columns (what the depth label pipeline needs).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from cfw_learn import axis_angle_to_matrix, check, resolve_device

from ._dataset import DatasetWriter, assign_splits
from ._preprocess import PreprocessParams
from ._sim import CameraParams, KnifeParams, recommended_roi
from ._stream import KnifeStream
from ._stream_profiles import StreamProfile, stream_profile

log = logging.getLogger(__name__)

__all__ = [
    "frame_camera_pose",
    "shared_states",
    "sim_dataset_meta",
    "sim_label_ranges",
    "stream_throughput",
    "write_stream_dataset",
]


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


def write_stream_dataset(
    root: str | os.PathLike,
    profile: str | StreamProfile = "target",
    n_states: int = 1000,
    frames_per_state: int = 2,
    seed: int = 0,
    split: str | Mapping[str, float] = "test",
    device: str | None = None,
    batch: int = 0,
    camera: CameraParams | None = None,
    knife: KnifeParams | None = None,
    input_size: int = 128,
    progress: bool = False,
) -> dict[str, Any]:
    """Render ``n_states × frames_per_state`` frames of a stream profile into a dataset folder.

    Args:
        root: new dataset folder.
        profile: a profile name (:data:`knife_net.STREAM_PROFILES`) or a :class:`StreamProfile`.
        n_states: deformation states (the last batch is cut to fit).
        frames_per_state: renders per state (scene, camera mount error and sensor redrawn).
        seed: the stream's seed; sets for training, validation and testing must use different seeds.
        split: one split name for every frame, or fractions ``{"train": …, "val": …, "test": …}`` by state.
        device: simulation device.
        batch: worlds per batch (0: 4096 on CUDA, 32 on the CPU).
        camera: the mount camera (default ``CameraParams()``: the cropped 128 × 84 view).
        knife: the target knife of single-knife profiles.
        input_size: ``preprocess.input_size`` recorded in the meta.
        progress: tqdm bar.

    Returns:
        ``{"images", "images_per_s_incl_writing", "label_min", "label_max", "dataset"}``.
    """
    from tqdm.auto import tqdm

    from ._dataset import dataset_hash

    check(isinstance(n_states, int) and n_states >= 1, "n_states", n_states, "an int >= 1")
    name = profile if isinstance(profile, str) else "custom"
    prof = stream_profile(profile, knife) if isinstance(profile, str) else profile
    dev = resolve_device(device)
    B = min(batch or (4096 if dev.is_cuda else 32), n_states)
    cam = camera or CameraParams()
    st = KnifeStream(prof, cam, batch=B, frames_per_state=frames_per_state, device=dev, seed=seed)
    ranges = st.label_ranges()
    nominal = prof.family.nominal()
    generator = {
        "kind": "stream", "profile": name, "profile_config": prof.to_dict(), "seed": seed, "batch": B,
        "frames_per_state": frames_per_state, "settle_steps": st.settle_steps, "n_states": n_states,
        "device": dev.torch.type,
    }  # fmt: skip
    meta = sim_dataset_meta(nominal, cam, prof.phi_max_deg, input_size, generator)
    meta["label_ranges"] = ranges
    meta["preprocess"] = {"roi": list(recommended_roi(cam, nominal, prof.phi_max_deg)), "input_size": input_size}
    states = np.arange(n_states)
    splits = {int(s): split for s in states} if isinstance(split, str) else assign_splits(states, dict(split), seed)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    t0 = time.perf_counter()
    total = n_states * frames_per_state
    bar = tqdm(total=total, desc=f"{name} frames", disable=not progress)
    with DatasetWriter(root, meta, workers=8) as w, bar:
        done = 0
        while done < n_states:
            blk = st.next(depth=True)
            take = min(B, n_states - done)
            rows = np.concatenate([np.arange(take) + f * B for f in range(frames_per_state)])
            rgb = blk["frames"].cpu().numpy()[rows]
            depth = blk["depth"].cpu().numpy()[rows]
            labels = blk["labels"].double().cpu().numpy()[rows]
            sid = blk["state"].cpu().numpy()[rows]
            cols = {k: v.cpu().numpy()[rows] for k, v in blk["params"].items()}
            lo, hi = np.minimum(lo, labels.min(0)), np.maximum(hi, labels.max(0))
            for i in range(len(rows)):
                s = int(sid[i])
                w.add(rgb[i], depth[i], labels[i], state_id=s, split=splits[s],
                      params={k: float(v[i]) for k, v in cols.items()})  # fmt: skip
            done += take
            bar.update(len(rows))
    dt = time.perf_counter() - t0
    keys = ("dx_mm", "dz_mm", "dphi_deg")
    return {
        "images": total, "images_per_s_incl_writing": total / dt, "profile": name, "seed": seed,
        "label_min": dict(zip(keys, lo.tolist(), strict=True)), "label_max": dict(zip(keys, hi.tolist(), strict=True)),
        "dataset_hash": dataset_hash(root), "dataset": str(root),
    }  # fmt: skip


def frame_camera_pose(camera: CameraParams, params: Mapping[str, float]) -> np.ndarray:
    """A frame's true ``T_mount_cam`` ``(4, 4)`` from its ``cam_d{x,y,z}_mm`` and ``cam_r{x,y,z}_deg`` columns."""
    T = camera.T_mount_cam()
    rv = np.radians([float(params[f"cam_r{a}_deg"]) for a in "xyz"])
    T[:3, :3] = axis_angle_to_matrix(rv) @ T[:3, :3]
    T[:3, 3] += 1e-3 * np.array([float(params[f"cam_d{a}_mm"]) for a in "xyz"])
    return T


def shared_states(meta_a: Mapping[str, Any], meta_b: Mapping[str, Any]) -> bool:
    """Whether two stream datasets (or a stream training run and a set) repeat each other's deformation states.

    Streams draw a batch's states from ``(seed, batch index)``: equal seeds and batch sizes give equal states.
    """
    ga, gb = meta_a.get("generator") or {}, meta_b.get("generator") or {}
    if ga.get("kind") != "stream" or gb.get("kind") != "stream":
        return False
    return ga.get("seed") == gb.get("seed") and ga.get("batch") == gb.get("batch")


def stream_throughput(
    device: str | None = None,
    batch: int | None = None,
    frames_per_state: int = 2,
    batches: int = 4,
    preprocess: bool = True,
    profile: str = "train",
    seed: int = 0,
) -> dict[str, Any]:
    """Images/s of :class:`KnifeStream` (physics + randomization + render + sensor [+ preprocessing]) after a warm-up.

    Returns the end-to-end rate (synchronized), per-stage ms per image from a second, stage-clocked pass, and the
    configuration.
    """
    dev = resolve_device(device)
    B = batch or (4096 if dev.is_cuda else 16)
    pp = PreprocessParams(input_size=128, blur_sigma_px=3.5) if preprocess else None
    st = KnifeStream(profile, batch=B, frames_per_state=frames_per_state, device=dev, seed=seed, preprocess=pp)
    st.next()  # compile and load every kernel, capture the physics graph
    sync = (lambda: torch.cuda.synchronize(dev.torch)) if dev.is_cuda else (lambda: None)  # noqa: E731
    sync()
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        n += st.next()["n"]
    sync()
    rate = n / (time.perf_counter() - t0)
    st.timer = {}
    m = 0
    for _ in range(max(1, batches // 2)):
        m += st.next()["n"]
    st.timer.pop("_t", None)
    st.timer.pop("_start", None)
    stages = {k: round(1e3 * v / m, 5) for k, v in st.timer.items()}
    name = dev.torch.type if not dev.is_cuda else torch.cuda.get_device_name(dev.torch)
    res = {
        "device": name,
        "images_per_s": rate,
        "stages_ms_per_image": stages,
        "batch_worlds": B,
        "frames_per_state": frames_per_state,
        "images": n,
        "preprocess": preprocess,
        "profile": profile,
        "settle_steps": st.settle_steps,
    }
    log.info("stream_throughput: %s", res)
    return res
