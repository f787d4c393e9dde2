"""Training and evaluation of :class:`KnifeNet` (MSE on ``[0, 1]``-normalized labels, AdamW, warmup + cosine).

The whole preprocessed dataset is loaded once as uint8 ``(N, S, S, 3)`` onto the training device (≈ 49 kB an
image at S = 128: 50 000 images ≈ 2.5 GB) and batched there by random permutation — no DataLoader workers,
no host↔device copies per step. Tensors are channels_last (on the 2-core CPU 1.5× faster training and 1.6× faster
inference than NCHW, measured on MobileNetV2 at 128 px); on CUDA the step runs in bf16 autocast.

``evaluate`` returns the JSON metrics of ``cfw knife eval``::

    mae_dx_mm, mae_dz_mm, mae_dphi_deg      mean absolute error (mm, mm, deg)
    p95_dx_mm, p95_dz_mm, p95_dphi_deg      95th percentile of the absolute error
    r2                                       {"dx_mm", "dz_mm", "dphi_deg", "mean"}: coefficient of determination
    pct_range                                {"dx_mm", "dz_mm", "dphi_deg"}: MAE as % of the label range
    n                                        number of frames
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cfw_learn import Config, atomic_write_json, check, check_positive, resolve_device, save_figure

from . import _ddp
from ._dataset import KnifeDataset, dataset_hash
from ._model import (
    LABEL_KEYS,
    KnifeNet,
    LabelScaler,
    ModelConfig,
    build_model,
    checkpoint_model_config,
    save_checkpoint,
)
from ._preprocess_device import normalize_uint8

log = logging.getLogger(__name__)

__all__ = [
    "TrainConfig",
    "evaluate",
    "metrics_from_predictions",
    "plot_loss_curve",
    "plot_mae_vs_samples",
    "plot_pred_vs_true",
    "predict",
    "recalibrate_bn",
    "seed_everything",
    "pretrain",
    "train",
    "transfer",
]


@dataclasses.dataclass
class TrainConfig(Config):
    """One training run.

    Attributes:
        epochs: passes over the training set.
        batch_size: images per step.
        lr: peak AdamW learning rate (after warmup).
        weight_decay: AdamW weight decay (not applied to biases and BatchNorm).
        optimizer: ``"adamw"`` (the only one).
        warmup_epochs: linear warmup length in epochs (fractions allowed), then cosine decay.
        min_lr_ratio: final learning rate as a fraction of ``lr``.
        seed: seeds torch, NumPy and Python (initialization, subsampling, batch order).
        device: ``auto | cpu | cuda | cuda:N`` (see ``cfw_learn.resolve_device``).
        amp: bf16 autocast on CUDA (ignored on the CPU).
        channels_last: channels_last memory format (CPU and CUDA).
        num_workers: threads that decode and preprocess the PNGs when the set is loaded.
        model: architecture and trainable set (``model.trainable``: last5 | head | all | N).
        weights: ``none`` | ``imagenet`` | path to a state dict or a knife checkpoint (transfer).
        transfer_head: with a knife checkpoint in ``weights``, also start the head from it.
        eval_every: evaluate on the validation set every this many epochs (and after the last).
        max_train_samples: use a seeded random subset of this many training frames (0 = all).
        aug_brightness: max ± brightness shift on device, in units of the [0, 1] pixel range (0 = off).
        aug_contrast: max ± relative contrast change on device (0 = off).
        aug_noise: std of additive Gaussian pixel noise on device, [0, 1] units (0 = off).
        aug_blur_px: max sigma of a Gaussian blur on device, in input pixels; each image gets a sigma drawn
            uniformly in ``[0, aug_blur_px]`` (0 = off). It stands in for a camera more out of focus than the
            rendered set (the images are already preprocessed, so it acts after the fixed low-pass and any LCN).
        aug_blobs: max count of bright Gaussian blobs added to each training image on the device (0 = off); each
            image gets a count drawn uniformly in ``[0, aug_blobs]``, centres uniform over the image, peak
            amplitudes in [0.05, 0.3] and one sigma in [3, 4.5] input px (about a dot under plaster after the
            low-pass). It stands in for plaster on more dots than the rendered set shows (an occlusion augmentation,
            after the preprocessing like the others).
        grad_clip: max gradient norm (0 = off).
        eval_batch_size: images per evaluation batch (0 = auto: 1024 on CUDA, 128 on the CPU, where 1024-image
            batches ran 1.4× slower).
        recalibrate_bn: before each evaluation, re-estimate the running statistics of the *trainable* BatchNorm
            layers as the exact average over this many training batches (0 = off; frozen BatchNorm is never
            touched). Helps short runs, where momentum-averaged statistics lag the weights.
        time_budget_s: wall-clock budget of the training loop in seconds (0 = off). After the first epoch the
            number of epochs is set from its duration so that the run ends within the budget (at most ``epochs``,
            at least 2), and the learning-rate schedule is stretched to the new length: the same recipe then fits
            its time on a slower or a faster card.
        torch_threads: ``torch.set_num_threads`` for a run on the CPU (process-wide, logged; 0 = leave torch's
            setting). One thread by default: on a shared 2-core machine torch's default of 2 made a training step
            up to 20× slower.
        steps_per_epoch: optimizer steps per epoch (0 = one pass over the training set; with a streamed source,
            which never repeats, the epoch length must be given).
        cache_frozen_gb: with a frozen prefix (``model.trainable`` other than ``all``) and no on-device
            augmentation, run the frozen blocks once over the training and validation images and train on their
            output, if it fits in this many GB (0 = never). Same result as running them every step — frozen
            blocks are in eval mode and never change — but each step runs only the trainable tail (at ``last5``,
            128 px, 2-core CPU: 3 200 instead of 102 training images/s, after a one-off pass at ≈ 100 images/s).
        sync_bn: with several ranks (``torchrun``, see :mod:`knife_net._ddp`), normalize the trainable BatchNorm
            layers over the global batch, so a step equals one process's step on the same batch.
    """

    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    optimizer: str = "adamw"
    warmup_epochs: float = 1.0
    min_lr_ratio: float = 0.01
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    channels_last: bool = True
    num_workers: int = 8
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    weights: str = "none"
    transfer_head: bool = True
    eval_every: int = 1
    max_train_samples: int = 0
    aug_brightness: float = 0.0
    aug_contrast: float = 0.0
    aug_noise: float = 0.0
    aug_blur_px: float = 0.0
    aug_blobs: int = 0
    grad_clip: float = 0.0
    eval_batch_size: int = 0
    recalibrate_bn: int = 0
    steps_per_epoch: int = 0
    time_budget_s: float = 0.0
    torch_threads: int = 1
    cache_frozen_gb: float = 4.0
    sync_bn: bool = True

    @property
    def augments_on_device(self) -> bool:
        """Whether any of the on-device photometric augmentations is on."""
        on = (self.aug_brightness, self.aug_contrast, self.aug_noise, self.aug_blur_px, self.aug_blobs)
        return any(v > 0 for v in on)

    def validate(self) -> None:
        super().validate()
        check(
            isinstance(self.recalibrate_bn, int) and self.recalibrate_bn >= 0,
            "recalibrate_bn",
            self.recalibrate_bn,
            "an int >= 0 (batches; 0 = off)",
        )
        check(
            isinstance(self.aug_blobs, int) and 0 <= self.aug_blobs <= 256,
            "aug_blobs",
            self.aug_blobs,
            "an int in [0, 256] (blobs per image; 0 = off)",
        )
        check(
            isinstance(self.steps_per_epoch, int) and self.steps_per_epoch >= 0,
            "steps_per_epoch",
            self.steps_per_epoch,
            "an int >= 0 (0 = one pass over the training set)",
        )
        check(isinstance(self.torch_threads, int) and self.torch_threads >= 0, "torch_threads", self.torch_threads,
              "an int >= 0 (0 = leave torch's setting)")  # fmt: skip
        for name in ("epochs", "batch_size", "eval_every", "num_workers"):
            v = getattr(self, name)
            check(isinstance(v, int) and v >= 1, name, v, "an int >= 1")
        v = self.eval_batch_size
        check(isinstance(v, int) and v >= 0, "eval_batch_size", v, "an int >= 0 (0 = auto)")
        check_positive("lr", self.lr)
        nonneg = ("weight_decay", "warmup_epochs", "aug_brightness", "aug_contrast", "aug_noise", "grad_clip")
        check(
            math.isfinite(self.aug_blur_px) and 0 <= self.aug_blur_px <= 8,
            "aug_blur_px",
            self.aug_blur_px,
            "a finite sigma in [0, 8] input px (0 = off)",
        )
        for name in (*nonneg, "cache_frozen_gb", "time_budget_s"):
            v = getattr(self, name)
            check(math.isfinite(v) and v >= 0, name, v, "a finite number >= 0")
        check(0.0 <= self.min_lr_ratio <= 1.0, "min_lr_ratio", self.min_lr_ratio, "a number in [0, 1]")
        check(self.optimizer == "adamw", "optimizer", self.optimizer, "'adamw'")
        check(
            isinstance(self.max_train_samples, int) and self.max_train_samples >= 0,
            "max_train_samples",
            self.max_train_samples,
            "an int >= 0 (0 = all)",
        )
        check(bool(self.weights), "weights", self.weights, "'none', 'imagenet' or a path")


# ----------------------------------------------------------------------------------------------- metrics


def metrics_from_predictions(
    pred: np.ndarray, true: np.ndarray, label_ranges: Mapping[str, Sequence[float]]
) -> dict[str, Any]:
    """The ``cfw knife eval`` metrics (module docstring) of physical predictions vs truth, both ``(N, 3)``."""
    pred = np.asarray(pred, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if pred.shape != true.shape or pred.ndim != 2 or pred.shape[1] != 3 or len(pred) == 0:
        raise ValueError(f"pred/true: expected equal shapes (N >= 1, 3), got {pred.shape} and {true.shape}")
    err = np.abs(pred - true)
    mae = err.mean(axis=0)
    p95 = np.percentile(err, 95, axis=0)
    ss_res = ((pred - true) ** 2).sum(axis=0)
    ss_tot = ((true - true.mean(axis=0)) ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)
    span = LabelScaler(label_ranges).span
    short = ("dx_mm", "dz_mm", "dphi_deg")
    out: dict[str, Any] = {}
    for j, k in enumerate(short):
        out[f"mae_{k}"] = float(mae[j])
    for j, k in enumerate(short):
        out[f"p95_{k}"] = float(p95[j])
    out["r2"] = {k: float(r2[j]) for j, k in enumerate(LABEL_KEYS)}
    out["r2"]["mean"] = float(np.nanmean(r2)) if np.isfinite(r2).any() else float("nan")
    out["pct_range"] = {k: float(100.0 * mae[j] / span[j]) for j, k in enumerate(LABEL_KEYS)}
    out["n"] = int(len(pred))
    return out


_LOG_EVERY_S = 60.0  # seconds between the training loop's progress log lines


def _model_input(x: torch.Tensor, start: int, fmt: torch.memory_format) -> torch.Tensor:
    """A batch for ``model(·, start)``: uint8 ``(B, S, S, 3)`` images normalized, or cached features as they are."""
    return (normalize_uint8(x) if start == 0 else x).contiguous(memory_format=fmt)


def auto_batch_size(batch_size: int | None, device: torch.device) -> int:
    """``batch_size``, or for ``None``/0 the evaluation batch that ran fastest: 1024 on CUDA, 128 on the CPU."""
    if batch_size:
        return int(batch_size)
    return 1024 if device.type == "cuda" else 128


@torch.no_grad()
def _predict_tensor(
    model: nn.Module, x: torch.Tensor, batch_size: int, amp: bool, channels_last: bool, start: int = 0
) -> torch.Tensor:
    """Normalized predictions ``(N, 3)`` float32 on the model's device.

    ``x``: uint8 ``(N, S, S, 3)`` images, or with ``start > 0`` their cached ``features[start - 1]`` output.
    """
    was_training = model.training
    model.eval()
    dev = x.device
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    batch_size = auto_batch_size(batch_size, dev)
    outs = []
    for i in range(0, len(x), batch_size):
        xb = _model_input(x[i : i + batch_size], start, fmt)
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp and dev.type == "cuda"):
            outs.append(model(xb, start).float())
    model.train(was_training)
    return torch.cat(outs) if outs else torch.empty((0, 3), device=dev)


@torch.no_grad()
def _frozen_features(
    model: KnifeNet, x_u8: torch.Tensor, start: int, batch_size: int, amp: bool, fmt: torch.memory_format
) -> torch.Tensor:
    """Output of the frozen blocks ``features[:start]`` for every image (bf16 under CUDA autocast, else float32)."""
    prefix = model.features[:start]
    was_training = model.training
    model.eval()
    outs = []
    for i in range(0, len(x_u8), batch_size):
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
            outs.append(prefix(_model_input(x_u8[i : i + batch_size], 0, fmt)))
    model.train(was_training)
    return torch.cat(outs)


def predict(
    model: KnifeNet,
    ds: KnifeDataset,
    device: str | None = "auto",
    batch_size: int | None = None,
    amp: bool = False,
    num_workers: int | None = None,
) -> np.ndarray:
    """Physical predictions ``(N, 3)`` (mm, mm, deg) of ``model`` on every frame of ``ds``.

    ``batch_size`` None/0: see :func:`auto_batch_size`. Runs channels_last.

    Uses the model's own preprocessing and label ranges when it carries them (a loaded checkpoint).
    """
    dev = resolve_device(device).torch
    if model.preprocess:
        ds = ds.with_preprocess(model.preprocess)
    scaler = LabelScaler(model.label_ranges or ds.label_ranges)
    x = torch.from_numpy(ds.load_uint8(num_workers)).to(dev)
    model = model.to(dev, memory_format=torch.channels_last)
    y = _predict_tensor(model, x, batch_size, amp, True)
    return scaler.denormalize(y.double().cpu().numpy())


def evaluate(
    model: KnifeNet,
    ds: KnifeDataset,
    device: str | None = "auto",
    batch_size: int | None = None,
    amp: bool = False,
    num_workers: int | None = None,
) -> dict[str, Any]:
    """Metrics of ``model`` on ``ds`` (keys in the module docstring); ``pct_range`` uses the model's ranges."""
    pred = predict(model, ds, device, batch_size, amp, num_workers)
    return metrics_from_predictions(pred, ds.labels, model.label_ranges or ds.label_ranges)


# ----------------------------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_pred_vs_true(pred: np.ndarray, true: np.ndarray, path: str | os.PathLike, title: str = "") -> Path:
    """Scatter of predicted vs true Δx, Δz, Δφ with the identity line and the MAE in each panel (PNG)."""
    plt = _plt()
    pred, true = np.asarray(pred, dtype=float), np.asarray(true, dtype=float)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    names = ("Δx [mm]", "Δz [mm]", "Δφ [deg]")
    for j, ax in enumerate(axes):
        t, p = true[:, j], pred[:, j]
        lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
        ax.scatter(t, p, s=3, alpha=0.4, linewidths=0)
        ax.plot([lo, hi], [lo, hi], "k--", lw=1)
        ax.set_xlabel(f"true {names[j]}")
        ax.set_ylabel(f"predicted {names[j]}")
        ax.set_title(f"MAE {np.abs(p - t).mean():.3g}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_mae_vs_samples(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """MAE vs number of target training samples, one line per ``method`` (e.g. transfer / scratch) (PNG).

    Args:
        rows: dicts with ``n_samples``, ``method`` and the ``mae_dx_mm``/``mae_dz_mm``/``mae_dphi_deg`` keys.
        path: output PNG.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    keys = ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg")
    labels = ("MAE Δx [mm]", "MAE Δz [mm]", "MAE Δφ [deg]")
    methods = sorted({str(r["method"]) for r in rows})
    for ax, k, lab in zip(axes, keys, labels, strict=True):
        for m in methods:
            pts = sorted((int(r["n_samples"]), float(r[k])) for r in rows if str(r["method"]) == m)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=m)
        ax.set_xscale("log")
        ax.set_xlabel("target training samples")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    return save_figure(fig, path)


def plot_loss_curve(history: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Train (and validation) MSE per epoch, log scale (PNG)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="train MSE")
    val = [(h["epoch"], h["val_loss"]) for h in history if h.get("val_loss") is not None]
    if val:
        ax.plot([v[0] for v in val], [v[1] for v in val], "s-", label="val MSE")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalized labels)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


# ----------------------------------------------------------------------------------------------- training


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - legacy global state some libraries still read
    torch.manual_seed(seed)


def _lr_lambda(total_steps: int, warmup_steps: int, min_ratio: float):
    def f(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        t = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))

    return f


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim > 1 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _augment(x: torch.Tensor, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    """Photometric jitter on a normalized batch (in [0, 1] pixel units via the ImageNet std)."""
    if not cfg.augments_on_device:
        return x
    from ._preprocess import IMAGENET_MEAN, IMAGENET_STD

    b = x.shape[0]
    mean = torch.as_tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.as_tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    u = x * std + mean  # back to [0, 1]
    rnd = lambda *s: torch.rand(*s, device=x.device, generator=gen) * 2 - 1  # noqa: E731
    if cfg.aug_contrast > 0:
        u = (u - 0.5) * (1 + cfg.aug_contrast * rnd(b, 1, 1, 1)) + 0.5
    if cfg.aug_brightness > 0:
        u = u + cfg.aug_brightness * rnd(b, 1, 1, 1)
    if cfg.aug_blobs > 0:
        u = u + bright_blobs(b, u.shape[-2], u.shape[-1], cfg.aug_blobs, gen, u.dtype)
    if cfg.aug_noise > 0:
        u = u + cfg.aug_noise * torch.randn(u.shape, device=x.device, generator=gen)
    if cfg.aug_blur_px > 0:
        u = gaussian_blur_batch(u, cfg.aug_blur_px * torch.rand(b, device=x.device, generator=gen))
    return (u.clamp(0, 1) - mean) / std


def bright_blobs(
    b: int, h: int, w: int, max_count: int, gen: torch.Generator, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``(B, 1, H, W)`` images of bright Gaussian blobs on 0, drawn from ``gen`` (on its device).

    Image ``i`` gets ``n_i`` blobs, ``n_i`` uniform in ``[0, max_count]``, at integer centres uniform over the image,
    with peaks in [0.05, 0.3] and one sigma ``s_i`` in [3, 4.5] px: unit impulses blurred by
    :func:`gaussian_blur_batch` and scaled by ``2 pi s_i^2`` (the inverse peak of a unit 2-D Gaussian).
    """
    dev = gen.device
    rand = lambda *s: torch.rand(*s, device=dev, generator=gen)  # noqa: E731
    n = torch.randint(0, max_count + 1, (b, 1), device=dev, generator=gen)
    centre = torch.randint(0, h * w, (b, max_count), device=dev, generator=gen)
    amp = (0.05 + 0.25 * rand(b, max_count)) * (torch.arange(max_count, device=dev) < n)
    imp = torch.zeros(b, h * w, device=dev, dtype=dtype).scatter_add_(1, centre, amp.to(dtype))
    sigma = (3.0 + 1.5 * rand(b)).to(dtype)
    return gaussian_blur_batch(imp.view(b, 1, h, w), sigma) * (2 * math.pi * sigma**2).view(b, 1, 1, 1)


def gaussian_blur_batch(u: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of ``(B, C, H, W)`` with one sigma per image (``(B,)``, input px; 0 = unchanged).

    Reflect-101 borders and a kernel of radius ``round(4 sigma)``, as ``scipy.ndimage.gaussian_filter`` with
    ``mode="mirror"``, ``truncate=4``; the taps of each image are renormalized to sum to 1.
    """
    b, c, h, w = u.shape
    r = max(1, int(4.0 * float(sigma.max()) + 0.5))
    if r >= min(h, w):
        raise ValueError(f"sigma max {float(sigma.max()):g}: kernel radius {r} must be < the image side {min(h, w)}")
    t = torch.arange(-r, r + 1, device=u.device, dtype=u.dtype)
    s = sigma.to(u.dtype).clamp_min(1e-6).view(b, 1)
    k = torch.exp(-0.5 * (t / s) ** 2) * (t.abs() <= torch.floor(4.0 * s + 0.5))
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (B*C, 2r+1)
    y = torch.nn.functional.pad(u.reshape(1, b * c, h, w), (r, r, r, r), mode="reflect")
    y = torch.nn.functional.conv2d(y, k.view(b * c, 1, 1, -1), groups=b * c)
    y = torch.nn.functional.conv2d(y, k.view(b * c, 1, -1, 1), groups=b * c)
    return y.view(b, c, h, w)


@torch.no_grad()
def recalibrate_bn(
    model: KnifeNet, x: torch.Tensor, batches: int, batch_size: int, gen: torch.Generator, start: int = 0
) -> None:
    """Reset the trainable BatchNorm layers' running stats and re-estimate them over random training batches.

    ``x``: uint8 ``(N, S, S, 3)`` training images, or with ``start > 0`` their cached ``features[start - 1]`` output.
    """
    frozen = {id(m) for m in model._frozen_bn}
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and id(m) not in frozen]
    if not bns or batches <= 0:
        return
    was_training = model.training
    model.eval()
    momenta = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average = exact mean over the batches
        m.train()
    cl = next(model.parameters()).is_contiguous(memory_format=torch.channels_last)
    fmt = torch.channels_last if cl else torch.contiguous_format
    for _ in range(batches):
        idx = torch.randint(0, len(x), (min(batch_size, len(x)),), device=x.device, generator=gen)
        model(_model_input(x[idx], start, fmt), start)
    for m, mom in zip(bns, momenta, strict=True):
        m.momentum = mom
    model.train(was_training)


def _cache_start(
    model: KnifeNet, cfg: TrainConfig, x_tr: torch.Tensor, n_val: int, amp: bool, fmt: torch.memory_format
) -> int:
    """Blocks to cache: the model's frozen prefix if caching is on, possible and fits, else 0."""
    start = model.frozen_blocks
    if start == 0 or cfg.cache_frozen_gb <= 0:
        return 0
    if cfg.augments_on_device:
        log.info("on-device augmentation is on: the frozen blocks run every step (no feature cache)")
        return 0
    one = _frozen_features(model, x_tr[:1], start, 1, amp, fmt)
    gb = one.numel() * one.element_size() * (len(x_tr) + n_val) / 1e9
    if gb > cfg.cache_frozen_gb:
        log.info("feature cache would take %.2f GB > cache_frozen_gb=%g: no cache", gb, cfg.cache_frozen_gb)
        return 0
    return start


def _subsample(ds: KnifeDataset, n: int, seed: int) -> KnifeDataset:
    if n <= 0 or n >= len(ds):
        return ds
    idx = np.sort(np.random.default_rng(seed).choice(len(ds), size=n, replace=False))
    return ds.subset(idx)


class _StreamBatches:
    """Minibatches ``(x, y)`` of a :class:`knife_net.KnifeStream`.

    Each block of ``B · frames`` fresh frames is shuffled on the device and cut into ``batch_size`` pieces (the
    remainder is dropped).
    """

    def __init__(self, stream: Any, scaler: LabelScaler, batch_size: int, gen: torch.Generator) -> None:
        if stream.preprocess is None:
            raise ValueError("the training stream must preprocess its frames (KnifeStream(preprocess=...))")
        self.stream, self.scaler, self.bs, self.gen = stream, scaler, batch_size, gen
        self.images = 0
        self.block_s = 0.0

    def __iter__(self):
        while True:
            t0 = time.perf_counter()
            blk = self.stream.next()
            x, y = blk["x"], self.scaler.normalize(blk["labels"])
            n = len(x)
            if n < self.bs:
                raise ValueError(f"stream block of {n} frames < batch_size {self.bs}: raise the stream's batch")
            perm = torch.randperm(n, device=x.device, generator=self.gen)
            self.block_s += time.perf_counter() - t0
            for i in range(n // self.bs):
                idx = perm[i * self.bs : (i + 1) * self.bs]
                self.images += self.bs
                yield x[idx], y[idx]


def _stream_hash(stream: Any) -> str:
    import hashlib
    import json

    d = {"profile": stream.profile.to_dict(), "camera": stream.camera.to_dict(), "seed": stream.seed,
         "batch": stream.B, "frames_per_state": stream.F, "settle_steps": stream.settle_steps}  # fmt: skip
    return "stream:" + hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def train(
    cfg: TrainConfig,
    train_ds: KnifeDataset | None,
    val_ds: KnifeDataset | None,
    out_dir: str | os.PathLike,
    progress: bool = True,
    stream: Any = None,
) -> dict[str, Any]:
    """Train a :class:`KnifeNet`; write ``config.yaml``, ``metrics.json``, ``best.pt``, ``last.pt``, ``loss.png``.

    Args:
        cfg: the run's config (validated here).
        train_ds: training frames (its ``preprocess`` and ``label_ranges`` go into the checkpoint); ``None`` with a
            ``stream``.
        val_ds: validation frames (re-preprocessed like the training input if they differ), or None (best = last).
        out_dir: output folder (created).
        progress: tqdm bars.
        stream: a :class:`knife_net.KnifeStream` with ``preprocess`` to train on instead of ``train_ds``: every step
            sees fresh frames rendered, randomized and preprocessed on the device (no PNG, no host copy);
            ``cfg.steps_per_epoch`` sets the epoch length.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) the run is data-parallel (:mod:`knife_net._ddp`): ``batch_size`` is the
    global batch, each rank steps on its stride of it, rank 0 evaluates and writes.

    Returns:
        ``{"best_epoch", "val" (best metrics), "last_val", "history", "best_checkpoint", "last_checkpoint",
        "train_samples", "seconds", "train_images_per_s", "out_dir", "parameters", "world_size"}``.
    """
    from tqdm.auto import tqdm

    cfg.validate()
    if (stream is None) == (train_ds is None):
        raise ValueError("train: give exactly one of train_ds and stream")
    if stream is not None and cfg.steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch = {cfg.steps_per_epoch}: a streamed run needs an epoch length >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dist, dev = _ddp.setup(resolve_device(cfg.device).torch)  # one rank: the device as resolved
    if dist.main:
        cfg.save(out / "config.yaml")
    seed_everything(cfg.seed)
    cuda = dev.type == "cuda"
    if not cuda and cfg.torch_threads and torch.get_num_threads() != cfg.torch_threads:
        log.info("train: torch.set_num_threads(%d) (was %d)", cfg.torch_threads, torch.get_num_threads())
        torch.set_num_threads(cfg.torch_threads)
    amp, cl = cfg.amp and cuda, cfg.channels_last
    fmt = torch.channels_last if cl else torch.contiguous_format
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)  # the batch order: the same on every rank
    aug_gen = gen if not dist.active else torch.Generator(device=dev).manual_seed(_ddp.rank_seed(cfg.seed, dist) + 1)
    x_tr = y_tr = None
    if stream is None:
        train_ds = _subsample(train_ds, cfg.max_train_samples, cfg.seed)
        if len(train_ds) < 2:
            raise ValueError(f"train_ds has {len(train_ds)} frame(s); training needs at least 2")
        pp = train_ds.preprocess
        scaler = LabelScaler(train_ds.label_ranges)
        x_tr = torch.from_numpy(train_ds.load_uint8(cfg.num_workers, progress)).to(dev)
        y_tr = torch.from_numpy(scaler.normalize(train_ds.labels).astype(np.float32)).to(dev)
        source_meta = {
            "dataset_hash": dataset_hash(train_ds.root),
            "knife": train_ds.meta.get("knife"),
            "camera": train_ds.meta.get("camera"),
            "train_source": train_ds.meta.get("generator"),
        }
    else:
        if str(stream.device.torch) != str(dev):
            raise ValueError(f"the stream runs on {stream.device.torch}, training on {dev}: use one device")
        stream.seed = _ddp.rank_seed(stream.seed, dist)  # disjoint frames on every rank
        pp = stream.preprocess
        scaler = LabelScaler(stream.label_ranges())
        source_meta = {
            "dataset_hash": _stream_hash(stream),
            "knife": stream.profile.family.to_dict(),
            "camera": stream.camera.to_dict(),
            "train_source": {"kind": "stream", "seed": stream.seed, "batch": stream.B},
        }
    x_va = y_va = None
    has_val = val_ds is not None and len(val_ds) > 0
    if has_val and dist.main:
        if val_ds.preprocess != pp:
            val_ds = val_ds.with_preprocess(pp)
        x_va = torch.from_numpy(val_ds.load_uint8(cfg.num_workers, progress)).to(dev)
        y_va = torch.from_numpy(scaler.normalize(val_ds.labels).astype(np.float32)).to(dev)

    model = build_model(cfg.model, cfg.weights, include_head=cfg.transfer_head).to(dev)
    if str(cfg.weights) == "none" and cfg.model.trainable != "all":
        log.warning(
            "weights='none' with trainable=%r: the frozen backbone keeps its random init (its BatchNorm statistics "
            "are the init's, features nearly vanish); from scratch, train with model.trainable=all",
            cfg.model.trainable,
        )
    model = model.to(memory_format=fmt)
    model.label_ranges, model.preprocess = scaler.to_dict(), pp.to_dict()
    counts = model.parameter_counts()
    log.info(
        "model: %d parameters, %d trainable (trainable=%r)", counts["total"], counts["trainable"], cfg.model.trainable
    )
    start = 0 if stream is not None else _cache_start(model, cfg, x_tr, len(val_ds) if has_val else 0, amp, fmt)
    cache_s = 0.0
    if start:
        tc = time.perf_counter()
        # training-batch chunks: the step at this size fits, and on the CPU 1024-image chunks ran at half the rate
        x_tr = _frozen_features(model, x_tr, start, cfg.batch_size, amp, fmt)
        if x_va is not None:
            x_va = _frozen_features(model, x_va, start, cfg.batch_size, amp, fmt)
        cache_s = time.perf_counter() - tc
        log.info("cached the output of the %d frozen blocks %s in %.1f s", start, tuple(x_tr.shape[1:]), cache_s)
    net = _ddp.wrap(model, dist, dev, cfg.sync_bn)  # the model itself on one rank
    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, fused=cuda or None)
    if stream is None:
        n = len(x_tr)
        bs = min(cfg.batch_size, n)
        steps_per_epoch = cfg.steps_per_epoch or n // bs  # drop the last partial batch (BatchNorm dislikes tiny ones)
        source = None
    else:
        bs = cfg.batch_size
        steps_per_epoch = cfg.steps_per_epoch
        source = _StreamBatches(stream, scaler, bs // dist.world, gen)
        stream_it = iter(source)
        n = steps_per_epoch * bs * cfg.epochs
    check(bs % dist.world == 0, "batch_size", bs, f"a multiple of the {dist.world} ranks (the global batch)")
    epochs = cfg.epochs
    total = steps_per_epoch * epochs
    lr_total = [total]  # the schedule reads its length here, so a time budget can stretch it after epoch 1
    warm = round(cfg.warmup_epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _lr_lambda(lr_total[0], warm, cfg.min_lr_ratio)(step))

    wdtype = next(model.parameters()).dtype  # float32; torch's default dtype when a reference check sets float64

    def file_batches():
        while True:
            perm = torch.randperm(len(x_tr), device=dev, generator=gen)
            for s in range(len(x_tr) // bs):
                idx = perm[s * bs : (s + 1) * bs][dist.rank :: dist.world]  # this rank's stride of the batch
                xb = x_tr[idx] if start else normalize_uint8(x_tr[idx]).to(wdtype)
                yield xb, y_tr[idx]

    batches = stream_it if source is not None else file_batches()
    ckpt_meta = {"preprocess": pp, "label_ranges": scaler.to_dict(), "train_config": cfg, **source_meta}
    history: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    best_score, best_epoch = math.inf, 0
    last_val: dict[str, Any] | None = None
    t0 = time.perf_counter()
    t_train = 0.0
    # one bar over all steps (a CPU epoch can take most of an hour); the loss shown syncs every 50 steps
    bar = tqdm(total=total, desc="train", unit="step", disable=not progress or not dist.main)
    t_log = time.perf_counter()
    epoch = 0
    while epoch < epochs:
        epoch += 1
        model.train()
        te = time.perf_counter()
        loss_sum = torch.zeros((), device=dev)
        for s in range(steps_per_epoch):
            xb, yb = next(batches)
            if not start:
                xb = _augment(xb, cfg, aug_gen)
            with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
                pred = net(xb.contiguous(memory_format=fmt), start)
            loss = nn.functional.mse_loss(pred.float(), yb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            loss_sum += loss.detach()
            bar.update(1)
            if progress and (s + 1) % 50 == 0:
                bar.set_postfix(epoch=epoch, loss=f"{float(loss_sum) / (s + 1):.2e}")
            if time.perf_counter() - t_log >= _LOG_EVERY_S:  # for runs without bars (--json, log files)
                t_log = time.perf_counter()
                rate = (s + 1) * bs / (t_log - te)
                log.info(
                    "epoch %d: step %d/%d, loss %.3e, %.0f images/s, epoch ends in %.0f s",
                    epoch, s + 1, steps_per_epoch, float(loss_sum) / (s + 1), rate,
                    (steps_per_epoch - s - 1) * bs / rate,
                )  # fmt: skip
        train_loss = float(_ddp.mean_scalar(loss_sum, dist)) / max(1, steps_per_epoch)
        if cuda:
            torch.cuda.synchronize(dev)
        t_train += time.perf_counter() - te
        if epoch == 1 and cfg.time_budget_s > 0:
            per_epoch = time.perf_counter() - t0  # includes the first validation's share below only roughly
            fit = int((cfg.time_budget_s - per_epoch) // (1.05 * per_epoch)) + 1
            epochs = _ddp.broadcast_int(max(2, min(cfg.epochs, fit)), dist, dev)
            lr_total[0] = steps_per_epoch * epochs
            bar.total = lr_total[0]
            log.info("time budget %.0f s: epoch 1 took %.1f s -> %d epochs", cfg.time_budget_s, per_epoch, epochs)
        row: dict[str, Any] = {"epoch": epoch, "train_loss": train_loss, "lr": sched.get_last_lr()[0]}
        if has_val and x_tr is not None and (epoch % cfg.eval_every == 0 or epoch == epochs):
            recalibrate_bn(model, x_tr, cfg.recalibrate_bn, bs, gen, start)  # every rank: the same draws
        if x_va is not None and (epoch % cfg.eval_every == 0 or epoch == epochs):  # rank 0 holds the set
            yp = _predict_tensor(model, x_va, cfg.eval_batch_size, amp, cl, start)
            row["val_loss"] = float(nn.functional.mse_loss(yp, y_va))
            last_val = metrics_from_predictions(
                scaler.denormalize(yp.double().cpu().numpy()), val_ds.labels, scaler.to_dict()
            )
            row["val"] = last_val
            score = float(np.mean(list(last_val["pct_range"].values())))
            if score < best_score:
                best_score, best_epoch, best = score, epoch, last_val
                save_checkpoint(out / "best.pt", model, epoch=epoch, metrics=last_val, **ckpt_meta)
            bar.set_postfix(epoch=epoch, loss=f"{train_loss:.2e}", val_pct=f"{score:.2f}")
        else:
            bar.set_postfix(epoch=epoch, loss=f"{train_loss:.2e}")
        row["seconds"] = time.perf_counter() - t0
        history.append(row)
        log.info("epoch %d: %s", epoch, {k: v for k, v in row.items() if k != "val"})
        if epoch < epochs and dist.main:  # an interrupted run keeps its latest epoch (the final last.pt follows)
            save_checkpoint(out / "last.pt", model, epoch=epoch, metrics=last_val or {}, **ckpt_meta)
    bar.close()
    if not has_val and x_tr is not None:
        recalibrate_bn(model, x_tr, cfg.recalibrate_bn, bs, gen, start)
    if dist.main:
        save_checkpoint(out / "last.pt", model, epoch=epochs, metrics=last_val or {}, **ckpt_meta)
    if best is None:  # no validation set: the last epoch is the best
        best_epoch = epochs
        if dist.main:
            save_checkpoint(out / "best.pt", model, epoch=epochs, metrics={}, **ckpt_meta)
    seconds = time.perf_counter() - t0
    result = {
        "best_epoch": best_epoch,
        "val": best,
        "last_val": last_val,
        "history": history,
        "best_checkpoint": str(out / "best.pt"),
        "last_checkpoint": str(out / "last.pt"),
        "train_samples": n if stream is None else steps_per_epoch * bs * epochs,
        "epochs": epochs,
        "val_samples": 0 if x_va is None else len(x_va),
        "seconds": seconds,
        "train_images_per_s": steps_per_epoch * bs * epochs / max(t_train, 1e-9),
        "stream_generation_s": source.block_s if source is not None else 0.0,
        "cached_frozen_blocks": start,
        "cache_seconds": cache_s,
        "parameters": counts,
        "device": str(dev),
        "dataset_hash": ckpt_meta["dataset_hash"],
        "out_dir": str(out),
        "world_size": dist.world,
    }
    if dist.main:
        atomic_write_json(out / "metrics.json", result)
        plot_loss_curve(history, out / "loss.png")
    return result


def pretrain(
    cfg: TrainConfig,
    train_ds: KnifeDataset,
    val_ds: KnifeDataset | None,
    out_dir: str | os.PathLike,
    progress: bool = True,
) -> dict[str, Any]:
    """Train every layer on a broad source set (``cfg.model.trainable`` forced to ``"all"``)."""
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, trainable="all"))
    return train(cfg, train_ds, val_ds, out_dir, progress)


def transfer(
    cfg: TrainConfig,
    pretrained: str | os.PathLike,
    train_ds: KnifeDataset,
    val_ds: KnifeDataset | None,
    out_dir: str | os.PathLike,
    progress: bool = True,
) -> dict[str, Any]:
    """Fine-tune a pretrained knife checkpoint on a target set with the frozen recipe (``cfg.model.trainable``).

    The architecture (width, head) comes from the checkpoint; ``cfg.model.trainable`` and ``cfg.model.dropout``
    from ``cfg``.
    """
    arch = checkpoint_model_config(pretrained)
    model_cfg = dataclasses.replace(arch, trainable=cfg.model.trainable, dropout=cfg.model.dropout)
    cfg = dataclasses.replace(cfg, model=model_cfg, weights=str(pretrained))
    return train(cfg, train_ds, val_ds, out_dir, progress)
