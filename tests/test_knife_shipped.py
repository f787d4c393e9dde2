"""The shipped estimator: loads, meets 1.5× the in-distribution bars on fresh renders, and reads any frame size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import knife_net as kn

BARS = np.array([0.25, 0.40, 0.60])  # in-distribution MAE bars (mm, mm, deg)

try:
    SHIPPED = kn.pretrained_checkpoint()
except FileNotFoundError:
    SHIPPED = None
needs_ckpt = pytest.mark.skipif(SHIPPED is None, reason="this checkout ships no knife_net/data/knife_estimator.pt")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@needs_ckpt
def test_shipped_checkpoint_meets_one_and_a_half_times_the_bars_on_fresh_frames():
    est = kn.KnifeEstimator.pretrained(device="cpu")
    st = kn.KnifeStream("target", batch=100, frames_per_state=2, device="cpu", seed=424242)  # no recipe set's seed
    blk = st.next()
    pred = est(blk["frames"].numpy())
    mae = np.abs(pred - blk["labels"].double().numpy()).mean(0)
    assert len(pred) == 200
    assert np.all(mae <= 1.5 * BARS), f"MAE {mae} vs 1.5 x {BARS}"


@needs_ckpt
def test_the_same_state_at_128x84_and_640x480_gives_the_same_labels():
    est = kn.KnifeEstimator.pretrained(device="cpu")
    prof = kn.stream_profile("target")
    quiet = dataclasses.replace(prof.sensor, defocus_px=(0.0, 0.0), motion_px=(0.0, 0.0), noise=(0.0, 0.0))
    prof = dataclasses.replace(prof, sensor=quiet)  # pixel-scale effects would differ between the resolutions
    full = kn.CameraParams(width=640, height=480, crop=(0.0, 0.0, 1.0, 1.0))
    small = kn.KnifeStream(prof, batch=24, device="cpu", seed=99).next()
    big = kn.KnifeStream(prof, full, batch=24, device="cpu", seed=99).next()
    np.testing.assert_allclose(small["labels"].numpy(), big["labels"].numpy(), atol=1e-4)  # the same states
    a, b = est(small["frames"].numpy()), est(big["frames"].numpy())
    assert np.all(np.abs(a - b).mean(0) <= BARS), np.abs(a - b).mean(0)
    with pytest.raises(ValueError, match="aspect ratio"):
        est(np.zeros((100, 100, 3), np.uint8))


@needs_ckpt
def test_shipped_file_is_compact_and_carries_its_recipe():
    import torch

    ck = torch.load(SHIPPED, weights_only=True)
    assert SHIPPED.stat().st_size <= 15 * 2**20
    assert ck["recipe"]["command"].startswith("cfw knife train --stream")
    assert ck["dataset_hash"].startswith("stream:") and set(ck["eval_sets"]) >= {"val", "test"}
    seeds = [v["seed"] for v in ck["eval_sets"].values()] + [ck["train_source"]["seed"]]
    assert len(set(seeds)) == len(seeds), "every evaluation set has its own seed, distinct from the training stream"
