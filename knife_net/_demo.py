"""The knife step of ``cfw demo``: the shipped estimator on freshly rendered frames of the target knife."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from cfw_learn import Device, atomic_write_json, resolve_device, save_figure

from ._model import LABEL_KEYS
from ._runtime import KnifeEstimator
from ._stream import KnifeStream
from ._train import metrics_from_predictions, plot_pred_vs_true

__all__ = ["knife_demo_step"]

log = logging.getLogger(__name__)


def knife_demo_step(
    device: str | Device | None = "cpu", out_dir: str | Path = ".", n_states: int = 48, seed: int = 2024
) -> dict:
    """Render ``2 · n_states`` new frames of the target knife, estimate their shapes with the shipped checkpoint.

    The frames come from :class:`knife_net.KnifeStream` (profile ``target``, a seed no shipped evaluation set uses),
    the estimates from :meth:`knife_net.KnifeEstimator.pretrained`. Writes ``knife_pred_vs_true.png``,
    ``knife_frames.png`` (the first frames with truth and estimate) and ``knife_demo.json`` into ``out_dir``.

    Returns:
        JSON-ready summary: frames, MAE against the simulator's labels, the checkpoint's recipe, wall time.
    """
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        est = KnifeEstimator.pretrained(device=dev)
    except FileNotFoundError as e:  # an installation without the shipped file: say so, and show the pipeline
        log.warning("%s: the demo trains a tiny estimator on streamed frames instead (not an accurate one)", e)
        est = _tiny_estimator(dev, out / "knife_tiny")
    st = KnifeStream("target", batch=n_states, frames_per_state=2, device=dev, seed=seed)
    blk = st.next()
    frames = blk["frames"].cpu().numpy()
    truth = blk["labels"].double().cpu().numpy()
    t_render = time.perf_counter() - t0
    pred = est(frames)
    m = metrics_from_predictions(pred, truth, est.label_ranges)
    png = plot_pred_vs_true(pred, truth, out / "knife_pred_vs_true.png", title="cfw demo: shipped knife estimator")
    _frames_png(frames[:8], truth[:8], pred[:8], out / "knife_frames.png")
    summary = {
        "device": str(dev),
        "frames": int(len(frames)),
        "checkpoint": est.meta.get("path"),
        "test": {k: m[k] for k in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg", "n")},
        "label_max": dict(zip(LABEL_KEYS, truth.max(0).round(2).tolist(), strict=True)),
        "pred_vs_true": str(png),
        "render_seconds": t_render,
        "wall_s": time.perf_counter() - t0,
    }
    atomic_write_json(out / "knife_demo.json", summary)
    log.info("knife step: %s", summary["test"])
    return summary


def _tiny_estimator(dev: Device, out: Path) -> KnifeEstimator:
    """A small network trained for a minute on streamed frames (when no checkpoint ships)."""
    from ._model import ModelConfig
    from ._preprocess import PreprocessParams
    from ._train import TrainConfig, train

    pre = PreprocessParams(input_size=64, blur_sigma_px=1.0)
    st = KnifeStream("train", batch=16, frames_per_state=2, device=dev, seed=7, preprocess=pre)
    cfg = TrainConfig(epochs=2, steps_per_epoch=10, batch_size=16, lr=2e-3, device=str(dev),
                      model=ModelConfig(width_mult=0.35, head=(32,), trainable="all"))  # fmt: skip
    res = train(cfg, None, None, out, progress=False, stream=st)
    return KnifeEstimator.from_checkpoint(res["best_checkpoint"], device=dev)


def _frames_png(frames: np.ndarray, truth: np.ndarray, pred: np.ndarray, path: Path) -> Path:
    from ._train import _plt

    plt = _plt()
    fig, axes = plt.subplots(2, 4, figsize=(12, 4.6))
    for ax, img, t, p in zip(axes.ravel(), frames, truth, pred, strict=False):
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(f"true {t[0]:.1f} {t[1]:.1f} {t[2]:.1f}\nest  {p[0]:.1f} {p[1]:.1f} {p[2]:.1f}", fontsize=8)
    fig.suptitle("Δx mm, Δz mm, Δφ° — simulator truth vs the shipped estimator")
    return save_figure(fig, path)
