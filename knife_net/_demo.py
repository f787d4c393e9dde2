"""The quick knife step of ``cfw demo``: tiny simulated dataset → short training → evaluation → PNG."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from cfw_learn import Device, atomic_write_json, resolve_device

from ._dataset import DatasetWriter, assign_splits, load_dataset
from ._model import LABEL_KEYS, ModelConfig, load_checkpoint
from ._sim import PHI_MAX_DEG, CameraParams, KnifeParams
from ._simgen import generate, sim_dataset_meta
from ._train import TrainConfig, metrics_from_predictions, plot_pred_vs_true, predict, train

__all__ = ["demo_step"]

log = logging.getLogger(__name__)


def demo_step(
    device: str | Device | None = "cpu",
    out_dir: str | Path = ".",
    n_states: int = 128,
    frames_per_state: int = 2,
    epochs: int = 15,
    seed: int = 0,
) -> dict:
    """Simulate a small target-knife dataset, train briefly from scratch, evaluate on its held-out states.

    A smoke-sized run (about a minute on a 2-core CPU): the point is the whole pipeline on real renders, not
    accuracy — the issue's accuracy needs the GPU-sized run (``cfw knife pretrain`` / ``train``). Writes
    ``knife_dataset/`` (docs/DATASET.md format), ``knife_train/`` (checkpoint, loss curve),
    ``knife_pred_vs_true.png`` and ``knife_demo.json`` into ``out_dir``.

    Returns:
        JSON-ready summary: dataset size and label ranges, train/test MAE, loss before/after, paths, wall time.
    """
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    knife, camera = KnifeParams(), CameraParams()
    root = out / "knife_dataset"
    ids = np.arange(n_states)
    splits = assign_splits(ids, {"train": 0.75, "val": 0.0, "test": 0.25}, seed)
    generator = {"n_states": n_states, "frames_per_state": frames_per_state, "seed": seed, "demo": True}
    meta = sim_dataset_meta(knife, camera, PHI_MAX_DEG, 64, generator)
    gen = generate(knife, camera, n_states, frames_per_state, seed=seed, device=str(dev), batch_worlds=48,
                   phi_max_deg=PHI_MAX_DEG)  # fmt: skip
    with DatasetWriter(root, meta, workers=2) as w:
        for b in gen:
            for i in range(len(b["labels"])):
                sid = int(b["state_ids"][i])
                w.add(b["rgb"][i], b["depth"][i], b["labels"][i], state_id=sid, split=splits[sid])
    t_data = time.perf_counter() - t0
    ds = load_dataset(root)  # meta.json's preprocessing (64 px input)
    split = np.asarray(ds.splits)
    tr, te = ds.subset(np.flatnonzero(split == "train")), ds.subset(np.flatnonzero(split == "test"))
    tc = TrainConfig(
        epochs=epochs,
        batch_size=32,
        lr=2e-3,
        device=str(dev),
        num_workers=2,
        eval_every=epochs,
        model=ModelConfig(width_mult=0.5, head=(128, 64, 32), trainable="all"),
        seed=seed,
    )
    threads = torch.get_num_threads()
    if not dev.is_cuda:
        torch.set_num_threads(min(threads, 2))
    try:
        res = train(tc, tr, None, out / "knife_train", progress=False)
        model, _ = load_checkpoint(res["last_checkpoint"])
        pred = predict(model, te, str(dev), batch_size=64)
    finally:
        torch.set_num_threads(threads)
    m = metrics_from_predictions(pred, te.labels, model.label_ranges)
    png = plot_pred_vs_true(pred, te.labels, out / "knife_pred_vs_true.png", title="cfw demo: knife (tiny run)")
    hist = res.get("history", [])
    summary = {
        "device": str(dev),
        "images": int(len(tr) + len(te)),
        "label_max": dict(zip(LABEL_KEYS, np.max(tr.labels, 0).round(2).tolist(), strict=True)),
        "train_loss_first_last": [hist[0].get("train_loss"), hist[-1].get("train_loss")] if hist else None,
        "test": {k: m[k] for k in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg", "n")},
        "pred_vs_true": str(png),
        "dataset_seconds": t_data,
        "wall_s": time.perf_counter() - t0,
    }
    atomic_write_json(out / "knife_demo.json", summary)
    log.info("knife step: %s", summary["test"])
    return summary
