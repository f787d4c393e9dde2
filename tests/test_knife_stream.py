"""KnifeStream: per-world knife geometry against the elastica and the single-knife simulator, dot layout, seeding,
OOD ranges outside the training ranges, datasets on disk, streamed training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import knife_net as kn


@pytest.fixture(scope="module")
def family_batch():
    st = kn.KnifeStream("train", batch=12, frames_per_state=2, device="cpu", seed=11)
    return st, st.next(depth=True)


def test_family_labels_match_the_elastica(family_batch):
    """Every world is its own knife: labels equal the exact elastica of that knife and load (N = 20 chain)."""
    _, out = family_batch
    P = {k: v.numpy() for k, v in out["params"].items()}
    lab = out["labels"].double().numpy()
    assert np.ptp(P["length_mm"]) > 5 and np.ptp(P["thickness_mm"]) > 0.05  # different knives in one batch
    for i in range(12):  # frame 0 of each state
        L, b, t, E = (P[k][i] for k in ("length_mm", "width_mm", "thickness_mm", "youngs_gpa"))
        EI = E * 1e9 * (b * 1e-3) * (t * 1e-3) ** 3 / 12
        F = P["alpha"][i] * EI / (L * 1e-3) ** 2
        br = math.radians(P["beta_deg"][i])
        ref = kn.elastica_tip(L, EI, (-F * math.sin(br), F * math.cos(br)))
        want = np.array([ref.dx_mm, ref.dz_mm, ref.dphi_deg])
        np.testing.assert_allclose(lab[i], want, atol=0.002 * np.abs(want).max() + 2e-3, err_msg=f"world {i}")


def test_dot_slots_hold_the_whole_grid(family_batch):
    """Slots used per world = the analytic dot count of its grid (pitch p, diameter d on an L × b blade)."""
    st, out = family_batch
    P = {k: v.numpy() for k, v in out["params"].items()}
    used = st._dot_used.numpy()
    for i in range(12):
        L, b, p, d = P["length_mm"][i], P["width_mm"][i], P["dot_pitch_mm"][i], P["dot_mm"][i]
        r = d / 2
        nx = int(np.sum((np.arange(100) + 0.5) * p < L - r))
        ny = int(math.floor((b - 2 * r) / p + 1e-9)) + 1
        assert used[i].sum() == nx * ny, f"world {i}: {used[i].sum()} slots for a {nx} x {ny} grid"


def test_single_knife_labels_are_the_settled_loads():
    """``next`` on the fixed-knife profile gives the labels that settling its own drawn loads gives again."""
    st = kn.KnifeStream("none", batch=3, device="cpu", seed=2)
    out = st.next(depth=True)
    P = {k: v.numpy() for k, v in out["params"].items()}
    EI, L = kn.KnifeParams().ei_nm2, 0.1
    F, br = P["alpha"] * EI / L**2, np.radians(P["beta_deg"])
    again = kn.KnifeStream("none", batch=3, device="cpu", seed=7)
    M = P["mu"] * EI / L
    gt = again.settle(np.stack([-F * np.sin(br), F * np.cos(br)], 1), M).numpy()
    np.testing.assert_allclose(out["labels"].numpy(), gt, atol=2e-4)
    ref = [kn.elastica_tip(100.0, EI, (-f * np.sin(b), f * np.cos(b)), m) for f, b, m in zip(F, br, M, strict=True)]
    np.testing.assert_allclose(gt[:, 2], [r.dphi_deg for r in ref], rtol=0.03)


def test_seeded_and_ood_ranges_lie_outside_training():
    a = kn.KnifeStream("ood_geometry", batch=64, device="cpu", seed=3, n_clutter=0)
    g1 = {k: v.clone() for k, v in a._draw_geometry().items()}
    a.gen.manual_seed(0)
    g2 = a._draw_geometry()
    a.gen.manual_seed(0)
    g3 = a._draw_geometry()
    for k in g2:
        torch.testing.assert_close(g2[k], g3[k])  # same seed, same draws
    train = kn.stream_profile("train").family
    for k in ("length_mm", "width_mm", "thickness_mm", "dot_pitch_mm"):
        lo, hi = getattr(train, k)
        v = g1[k].numpy()
        assert np.all((v <= lo) | (v >= hi)), f"{k}: OOD draws inside the training range {lo}..{hi}"
    cam = kn.stream_profile("ood_camera").scene
    assert cam.cam_pos_mm[0] >= kn.stream_profile("train").scene.cam_pos_mm[1]


def test_dataset_round_trip_and_streamed_training(tmp_path):
    r = kn.write_stream_dataset(tmp_path / "ds", "target", n_states=6, frames_per_state=2, seed=5,
                                split={"train": 0.5, "val": 0.5, "test": 0.0}, device="cpu", batch=6)  # fmt: skip
    ds = kn.load_dataset(tmp_path / "ds")
    assert len(ds) == r["images"] == 12
    assert ds.meta["generator"]["seed"] == 5 and ds.meta["generator"]["kind"] == "stream"
    va = ds.subset(np.flatnonzero(np.asarray(ds.splits) == "val"))
    pp = kn.PreprocessParams(input_size=64, blur_sigma_px=1.0)
    st = kn.KnifeStream("train", batch=8, frames_per_state=2, device="cpu", seed=1, preprocess=pp)
    cfg = kn.TrainConfig(epochs=2, batch_size=8, steps_per_epoch=2, device="cpu", lr=1e-3,
                         model=kn.ModelConfig(trainable="all"))  # fmt: skip
    res = kn.train(cfg, None, va, tmp_path / "run", progress=False, stream=st)
    model, ck = kn.load_checkpoint(tmp_path / "run" / "best.pt")
    assert ck["dataset_hash"].startswith("stream:") and ck["preprocess"]["input_size"] == 64
    assert res["train_samples"] == 2 * 2 * 8 and st.k == 2  # two blocks of 16 frames for 4 steps of 8
    with pytest.raises(ValueError, match="exactly one"):
        kn.train(cfg, ds, va, tmp_path / "bad", progress=False, stream=st)
