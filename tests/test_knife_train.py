"""Training/eval loops: a 2-epoch run lowers the loss and writes loadable checkpoints; transfer keeps the frozen
backbone bit-identical; metrics against a NumPy reference; plots."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_knife_dataset import write_toy

import knife_net._train as knife_train
from knife_net import (
    ModelConfig,
    TrainConfig,
    build_model,
    evaluate,
    load_checkpoint,
    load_dataset,
    metrics_from_predictions,
    plot_mae_vs_samples,
    plot_pred_vs_true,
    pretrain,
    train,
    transfer,
)

RANGES = {"dx_mm": [0.0, 20.0], "dz_mm": [0.0, 30.0], "dphi_deg": [0.0, 45.0]}
SMALL = ModelConfig(width_mult=0.35, head=(64, 32, 16))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def toy_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("knife") / "ds"
    write_toy(root, n_states=100, frames=2, fractions={"train": 0.8, "val": 0.1, "test": 0.1})
    return load_dataset(root, "train"), load_dataset(root, "val"), load_dataset(root, "test")


def _cfg(**kw) -> TrainConfig:
    base = dict(
        epochs=2, batch_size=16, lr=3e-3, warmup_epochs=0.2, device="cpu", num_workers=2, recalibrate_bn=4, model=SMALL
    )
    return TrainConfig(**{**base, **kw})


def _mse(model, ds) -> float:
    x = torch.stack([ds[i][0] for i in range(len(ds))])
    y = torch.stack([ds[i][1] for i in range(len(ds))])
    with torch.no_grad():
        return float(torch.nn.functional.mse_loss(model.eval()(x), y))


def test_two_epochs_lower_loss_and_write_loadable_checkpoint(toy_sets, tmp_path, monkeypatch, capfd, caplog):
    tr, va, _ = toy_sets
    cfg = _cfg(model=ModelConfig(width_mult=0.35, head=(64, 32, 16), trainable="all"), seed=5)
    torch.manual_seed(5)
    untrained = _mse(build_model(cfg.model), tr)  # train() seeds the same way, so this is its initial model
    saved_epochs = []
    real_save = knife_train.save_checkpoint

    def spy(path, model, epoch, **kw):
        saved_epochs.append((Path(path).name, epoch))
        return real_save(path, model, epoch=epoch, **kw)

    monkeypatch.setattr(knife_train, "save_checkpoint", spy)
    monkeypatch.setattr(knife_train, "_LOG_EVERY_S", 0.0)  # a progress log line after every step
    with caplog.at_level(logging.INFO, logger=knife_train.log.name):
        res = train(cfg, tr, va, tmp_path / "run", progress=True)
    steps = 2 * (len(tr) // cfg.batch_size)
    assert f"{steps}/{steps}" in capfd.readouterr().err  # one progress bar over every step
    per_epoch = steps // 2
    assert f"epoch 2: step {per_epoch}/{per_epoch}, loss" in caplog.text
    assert ("last.pt", 1) in saved_epochs and ("last.pt", 2) in saved_epochs, saved_epochs  # every epoch kept
    for name in ("config.yaml", "metrics.json", "best.pt", "last.pt", "loss.png"):
        assert (tmp_path / "run" / name).is_file(), name
    assert TrainConfig.load(tmp_path / "run" / "config.yaml") == cfg
    hist = res["history"]
    assert len(hist) == 2 and all(np.isfinite(h["train_loss"]) for h in hist)
    model, ck = load_checkpoint(res["last_checkpoint"])
    trained = _mse(model, tr)
    # 20 steps from scratch: a clear (not a large) drop of the eval-mode MSE on the training frames
    assert trained < 0.92 * untrained, f"training did not lower the loss: {untrained:.4f} → {trained:.4f}"
    assert hist[1]["train_loss"] < hist[0]["train_loss"], hist
    # the loaded checkpoint reproduces the run's validation metrics
    m = evaluate(model, va, device="cpu")
    for k in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg"):
        np.testing.assert_allclose(m[k], res["last_val"][k], rtol=1e-5, err_msg=k)
    assert ck["label_ranges"] == RANGES and ck["preprocess"]["input_size"] == 32 and ck["epoch"] == 2
    assert ck["train_config"]["model"]["trainable"] == "all" and len(ck["dataset_hash"]) == 64
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["best_epoch"] in (1, 2) and saved["train_samples"] == len(tr)
    best, _ = load_checkpoint(res["best_checkpoint"])
    assert best.cfg == model.cfg


def test_pretrain_then_transfer_keeps_frozen_backbone(toy_sets, tmp_path):
    tr, va, _ = toy_sets
    src = pretrain(_cfg(epochs=1, model=SMALL), tr, va, tmp_path / "pre", progress=False)
    _, pre = load_checkpoint(src["last_checkpoint"])
    assert pre["model"]["trainable"] == "all"
    res = transfer(
        _cfg(epochs=1, max_train_samples=20, lr=1e-2), src["last_checkpoint"], tr, None, tmp_path / "ft", progress=False
    )
    assert res["train_samples"] == 20 and res["val"] is None
    _, ft = load_checkpoint(res["last_checkpoint"])
    assert ft["model"]["trainable"] == "last5"
    for k, v in pre["model_state"].items():
        frozen = k.startswith("features.") and int(k.split(".")[1]) < 18
        same = torch.equal(ft["model_state"][k], v)
        if frozen:
            assert same, f"frozen {k} changed during transfer (params and BatchNorm running stats)"
    for k in ("features.18.0.weight", "features.18.1.running_var", "head.6.weight"):
        assert not torch.equal(ft["model_state"][k], pre["model_state"][k]), f"trainable {k} did not move"


def test_frozen_feature_cache_equals_running_the_frozen_blocks(toy_sets, tmp_path):
    """Reference: the same run with the frozen prefix executed every step (``cache_frozen_gb=0``)."""
    tr, va, _ = toy_sets
    src = pretrain(_cfg(epochs=1, model=SMALL), tr, va, tmp_path / "pre", progress=False)["last_checkpoint"]
    cfg = _cfg(epochs=2, model=ModelConfig(width_mult=0.35, head=(64, 32, 16), trainable=3), seed=3)
    cached = transfer(cfg, src, tr, va, tmp_path / "cached", progress=False)
    plain = transfer(dataclasses.replace(cfg, cache_frozen_gb=0.0), src, tr, va, tmp_path / "plain", progress=False)
    assert cached["cached_frozen_blocks"] == 16 and plain["cached_frozen_blocks"] == 0
    for a, b in zip(cached["history"], plain["history"], strict=True):  # float32 rounding of other batch shapes
        np.testing.assert_allclose(a["train_loss"], b["train_loss"], rtol=1e-4)
        np.testing.assert_allclose(a["val_loss"], b["val_loss"], rtol=1e-4)
    sa = load_checkpoint(cached["last_checkpoint"])[1]["model_state"]
    sb = load_checkpoint(plain["last_checkpoint"])[1]["model_state"]
    for k, v in sa.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, sb[k], rtol=1e-4, atol=1e-5, msg=k)
    # on-device augmentation or a cache bigger than the limit: the frozen blocks run every step
    for name, kw in (
        ("aug", {"aug_noise": 0.01}),
        ("blur", {"aug_blur_px": 1.0}),
        ("blobs", {"aug_blobs": 4}),
        ("big", {"cache_frozen_gb": 1e-9}),
    ):
        run = transfer(dataclasses.replace(cfg, epochs=1, **kw), src, tr, None, tmp_path / name, progress=False)
        assert run["cached_frozen_blocks"] == 0, name


def test_gaussian_blur_batch_matches_scipy():
    """One sigma per image (0 = unchanged) against scipy.ndimage.gaussian_filter (mirror border, truncate 4)."""
    import scipy.ndimage

    from knife_net._train import gaussian_blur_batch

    u = torch.rand(3, 3, 40, 50, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    sigma = torch.tensor([0.0, 1.3, 2.5], dtype=torch.float64)
    y = gaussian_blur_batch(u, sigma).numpy()
    for i, s in enumerate(sigma.tolist()):
        ref = [scipy.ndimage.gaussian_filter(c, s, mode="mirror", truncate=4.0) if s else c for c in u[i].numpy()]
        np.testing.assert_allclose(y[i], np.stack(ref), rtol=0, atol=1e-12, err_msg=f"sigma {s}")


def test_bright_blobs_are_gaussians_of_the_stated_peaks_and_widths():
    """Closed form: an interior blob is ``a exp(-r^2 / 2 s^2)`` with ``a`` in [0.05, 0.3] and ``s`` in [3, 4.5] px."""
    from knife_net._train import bright_blobs

    b, h, w = 400, 96, 96
    img = bright_blobs(b, h, w, 1, torch.Generator().manual_seed(0), torch.float64).numpy()[:, 0]
    yy, xx = np.mgrid[0:h, 0:w]
    empty = checked = 0
    for im in img:
        if im.max() == 0:
            empty += 1
            continue
        cy, cx = np.unravel_index(im.argmax(), im.shape)
        if min(cy, cx, h - 1 - cy, w - 1 - cx) < 19:  # 4 sigma + 1 from every border: no reflected tail
            continue
        a = im[cy, cx]
        s = np.sqrt(im.sum() / (2 * np.pi * a))  # mass of the sampled Gaussian: 2 pi s^2 a
        ref = a * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s**2))
        np.testing.assert_allclose(im, ref, rtol=0, atol=1e-3 * a)  # kernel truncated at 4 sigma
        assert 0.05 - 1e-9 <= a <= 0.3 + 1e-9 and 3.0 - 1e-3 <= s <= 4.5 + 1e-3, (a, s)
        checked += 1
    assert checked >= 20 and abs(empty / b - 0.5) < 0.1  # counts uniform in {0, 1}
    many = bright_blobs(64, h, w, 12, torch.Generator().manual_seed(1))
    assert many.shape == (64, 1, h, w) and many.min() >= 0 and (many.amax((1, 2, 3)) > 0).float().mean() > 0.8


@pytest.mark.parametrize(
    "field, bad",
    [
        ("aug_blobs", -1),
        ("aug_blobs", 257),
        ("aug_blobs", 1.5),
        ("aug_blur_px", -0.1),
        ("aug_blur_px", float("nan")),
        ("aug_blur_px", 9.0),
    ],
)
def test_bad_augmentation_knob_named(field, bad):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: bad}).validate()


def _reference_metrics(pred, true, span):
    out = {}
    for j, k in enumerate(("dx_mm", "dz_mm", "dphi_deg")):
        e = sorted(abs(p - t) for p, t in zip(pred[:, j], true[:, j], strict=True))
        out[f"mae_{k}"] = sum(e) / len(e)
        pos = 0.95 * (len(e) - 1)  # linear interpolation between order statistics
        lo = int(np.floor(pos))
        out[f"p95_{k}"] = e[lo] + (pos - lo) * (e[min(lo + 1, len(e) - 1)] - e[lo])
        mean = sum(true[:, j]) / len(e)
        ss_res = sum((p - t) ** 2 for p, t in zip(pred[:, j], true[:, j], strict=True))
        ss_tot = sum((t - mean) ** 2 for t in true[:, j])
        out[f"r2_{k}"] = 1 - ss_res / ss_tot
        out[f"pct_{k}"] = 100 * out[f"mae_{k}"] / span[j]
    return out


def test_metrics_match_numpy_reference():
    rng = np.random.default_rng(0)
    true = rng.uniform([0, 0, 0], [20, 30, 45], (257, 3))
    pred = true + rng.normal(0, [0.3, 0.5, 1.0], (257, 3))
    m = metrics_from_predictions(pred, true, RANGES)
    ref = _reference_metrics(pred, true, [20, 30, 45])
    assert m["n"] == 257
    for k in ("dx_mm", "dz_mm", "dphi_deg"):
        np.testing.assert_allclose(m[f"mae_{k}"], ref[f"mae_{k}"], rtol=1e-12, err_msg=k)
        np.testing.assert_allclose(m[f"p95_{k}"], ref[f"p95_{k}"], rtol=1e-12, err_msg=k)
        np.testing.assert_allclose(m["r2"][k], ref[f"r2_{k}"], rtol=1e-12, err_msg=k)
        np.testing.assert_allclose(m["pct_range"][k], ref[f"pct_{k}"], rtol=1e-12, err_msg=k)
    np.testing.assert_allclose(m["r2"]["mean"], np.mean([ref[f"r2_{k}"] for k in ("dx_mm", "dz_mm", "dphi_deg")]))
    exact = metrics_from_predictions(true, true, RANGES)
    assert exact["mae_dx_mm"] == 0 and exact["r2"]["dz_mm"] == 1.0
    with pytest.raises(ValueError, match="equal shapes"):
        metrics_from_predictions(pred[:, :2], true, RANGES)


def test_evaluate_equals_per_item_loop(toy_sets):
    _, _, te = toy_sets
    torch.manual_seed(0)
    model = build_model(SMALL).eval()
    model.label_ranges = RANGES
    m = evaluate(model, te, device="cpu", batch_size=5)
    with torch.no_grad():
        y = torch.cat([model(te[i][0][None]) for i in range(len(te))]).double().numpy()
    pred = y * [20, 30, 45]
    ref = metrics_from_predictions(pred, te.labels, RANGES)
    for k in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg", "p95_dx_mm", "p95_dz_mm", "p95_dphi_deg"):
        np.testing.assert_allclose(m[k], ref[k], rtol=1e-4, err_msg=k)


def test_plots(tmp_path):
    rng = np.random.default_rng(1)
    true = rng.uniform(0, 20, (50, 3))
    p = plot_pred_vs_true(true + rng.normal(0, 0.5, true.shape), true, tmp_path / "pvt.png", title="toy")
    rows = [
        {
            "n_samples": n,
            "method": meth,
            "mae_dx_mm": 1 / n**0.5 * f,
            "mae_dz_mm": 2 / n**0.5 * f,
            "mae_dphi_deg": 3 / n**0.5,
        }
        for n in (100, 300, 1000)
        for meth, f in (("transfer", 1.0), ("scratch", 2.0))
    ]
    q = plot_mae_vs_samples(rows, tmp_path / "mae.png")
    for path in (p, q):
        img = cv2.imread(str(path))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 300


def test_config_validation_names_field():
    with pytest.raises(ValueError, match="batch_size = 0"):
        _cfg(batch_size=0).validate()
    with pytest.raises(ValueError, match="optimizer = 'sgd'"):
        _cfg(optimizer="sgd").validate()
    with pytest.raises(ValueError, match="model.trainable = 'x'"):
        TrainConfig().override(["model.trainable=x"]).validate()
    assert TrainConfig().override(["model.trainable=3"]).model.trainable == 3
