"""Knife simulator: hinge chain vs the elastica reference, renderer sanity, randomization, determinism."""

from __future__ import annotations

import numpy as np
import pytest

import knife_net
from knife_net import CameraParams, KnifeParams, KnifeSim, elastica_tip, linear_tip, sim_dataset_meta
from knife_net._augment import augment_images, augment_profile
from knife_net._sim import (
    _envelope_fractions,
    generate,
    randomization_profile,
    recommended_roi,
    sample_loads,
    sample_source_knives,
    sim_throughput,
)

KNIFE = KnifeParams()
EI = KNIFE.ei_nm2  # 0.125 N m^2
L_M = KNIFE.length_mm * 1e-3
SIM_TOL = 0.03  # issue 5: tip deflection and angle within 3 % of the elastica

# kr10_facts.yaml cantilever_knife.large_deflection_check: alpha, dz/L, dx/L, tip angle (deg), tip force vertical
FACTS = [
    (0.25, 0.0827, 0.0041, 7.12),
    (0.50, 0.1621, 0.0159, 14.01),
    (1.00, 0.3017, 0.0564, 26.43),
    (2.00, 0.4935, 0.1606, 44.79),
]


@pytest.mark.parametrize("alpha, dz_l, dx_l, phi", FACTS)
def test_elastica_matches_the_facts_table(alpha, dz_l, dx_l, phi):
    r = elastica_tip(100.0, EI, (0.0, alpha * EI / L_M**2))
    np.testing.assert_allclose([r.dz_mm / 100, r.dx_mm / 100], [dz_l, dx_l], atol=6e-4, err_msg=f"alpha={alpha}")
    np.testing.assert_allclose(r.dphi_deg, phi, atol=0.01, err_msg=f"alpha={alpha}")


def test_elastica_small_load_is_linear_theory():
    F, M = 0.02 * EI / L_M**2, 0.01 * EI / L_M
    for force, moment in ((F, 0.0), (0.0, M)):
        r = elastica_tip(100.0, EI, (0.0, force), moment)
        dz, phi = linear_tip(100.0, EI, force, moment)
        np.testing.assert_allclose([r.dz_mm, r.dphi_deg], [dz, phi], rtol=2e-3, err_msg=f"F={force} M={moment}")
    # pure moment: exact circular arc
    mu = 0.6
    r = elastica_tip(100.0, EI, (0.0, 0.0), mu * EI / L_M)
    np.testing.assert_allclose(
        [r.dz_mm, r.dx_mm], [100 * (1 - np.cos(mu)) / mu, 100 * (1 - np.sin(mu) / mu)], rtol=1e-5
    )


def test_elastica_rejects_bad_input():
    with pytest.raises(ValueError, match="length_mm"):
        elastica_tip(-1.0, EI, (0.0, 1.0))
    with pytest.raises(ValueError, match="finite"):
        elastica_tip(100.0, EI, (0.0, float("nan")))


@pytest.fixture(scope="module", params=["cpu", "cuda:0"])
def sim6(request):
    """Six worlds on the CPU, and on CUDA when a GPU is present (there ``settle`` replays a CUDA graph)."""
    from cfw_learn import cuda_device_count

    if request.param != "cpu" and cuda_device_count() == 0:
        pytest.skip("no CUDA device on this machine")
    return KnifeSim(KNIFE, CameraParams(), nworld=6, device=request.param, seed=1)


def test_default_dataset_loads_cover_the_issue_ranges():
    """`cfw knife make-dataset`'s default loads reach Δx 20 mm, Δz 30 mm, Δφ 45° (issue 5), by the elastica."""
    phi_max = knife_net.stream_profile("train").phi_max_deg
    loads = sample_loads(KNIFE, 4000, np.random.default_rng(0), phi_max_deg=phi_max)
    pushed = np.flatnonzero((loads["beta_deg"] > -5) & (loads["beta_deg"] < 15))
    top = pushed[np.argsort(-loads["alpha"][pushed])[:6]]
    tips = [elastica_tip(KNIFE.length_mm, EI, tuple(loads["force_n"][i]), float(loads["moment_nm"][i])) for i in top]
    assert max(t.dx_mm for t in tips) >= 20.0
    assert max(t.dz_mm for t in tips) >= 30.0
    assert 45.0 <= max(t.dphi_deg for t in tips) <= phi_max + 1.0  # α_max(β) is interpolated between 6 tilts
    assert loads["alpha"].min() < 0.01 * loads["alpha"].max()  # and down to the undeformed blade


def test_chain_matches_elastica(sim6):
    # (alpha, tilt beta toward -x in rad, mu): small, alpha 1 and 2 vertical, tilted push, tilted pull, with moment
    cases = [(0.25, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.5, 0.6, 0.0), (1.6, -0.5, 0.0), (0.8, 0.2, 0.4)]
    a, b, mu = (np.array(c) for c in zip(*cases, strict=True))
    F = a * EI / L_M**2
    force = np.stack([-F * np.sin(b), F * np.cos(b)], axis=1)
    sim6.reset_state()
    sim6.set_loads(force, mu * EI / L_M)
    steps = sim6.settle()
    assert steps < 200
    gt = sim6.ground_truth()
    for i in range(len(cases)):
        r = elastica_tip(100.0, EI, tuple(force[i]), mu[i] * EI / L_M)
        ref = np.array([r.dx_mm, r.dz_mm, r.dphi_deg])
        # relative 3 % on deflection and angle; dx (second order) relative to the deflection scale
        np.testing.assert_allclose(gt[i, 1:], ref[1:], rtol=SIM_TOL, err_msg=f"case {cases[i]}")
        assert abs(gt[i, 0] - ref[0]) <= SIM_TOL * max(ref[0], 0.1 * ref[1]), f"dx case {cases[i]}: {gt[i]} vs {ref}"
        assert np.all(np.abs(gt[i] - ref) <= [0.05, 0.1, 0.05]), f"chain far from elastica {gt[i]} vs {ref}"


def test_render_sanity_flat_blade_depth(sim6):
    sim6.reset_state()
    sim6.set_loads(np.zeros((6, 2)))
    sim6.settle()
    np.testing.assert_allclose(sim6.ground_truth(), 0.0, atol=1e-6)
    sim6.randomize(randomization_profile("none"))
    rgb, depth = sim6.render()
    cam = sim6.camera
    assert rgb.shape == (6, cam.height, cam.width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (6, cam.height, cam.width) and depth.dtype == np.uint16
    # expected depth of the back-face plane z = t/2 for every pixel whose ray hits it inside the blade rectangle
    K, T = cam.intrinsics(), cam.T_mount_cam()
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1) @ T[:3, :3].T
    o = T[:3, 3] * 1e3
    s = (0.5 * KNIFE.thickness_mm - o[2]) / rays[..., 2]  # depth along the optical axis (rays have unit z_cam)
    hit = o + s[..., None] * rays
    inside = (hit[..., 0] > 4) & (hit[..., 0] < KNIFE.length_mm - 2) & (np.abs(hit[..., 1]) < KNIFE.width_mm / 2 - 2)
    assert inside.sum() > 0.2 * inside.size, "blade should fill a good part of the view"
    err = depth[0].astype(float)[inside] - s[inside]
    assert np.abs(err).max() <= 1.0, f"flat-blade depth differs from the plane by {np.abs(err).max():.2f} mm"
    # knife visible: the blade is brighter than the background and dots make dark pixels on it
    blade = rgb[0][inside].mean(1)
    assert blade.std() > 10 and (blade < np.percentile(blade, 50) - 30).mean() > 0.03


def test_threaded_host_copy_gives_the_same_frames():
    """render's host copy split over threads (the CUDA default) hands out the same arrays as one copy."""
    cam = CameraParams(width=32, height=21)
    sims = [KnifeSim(KnifeParams(n_segments=6), cam, nworld=16, device="cpu", copy_threads=n) for n in (1, 4)]
    for sim in sims:
        sim.set_loads(np.tile([[0.0, 15.0]], (16, 1)))
        sim.settle()
        sim.randomize(randomization_profile("train"))
    (rgb1, d1), (rgb4, d4) = (sim.render() for sim in sims)
    np.testing.assert_array_equal(rgb4, rgb1)
    np.testing.assert_array_equal(d4, d1)
    assert rgb1.std() > 0 and d1.max() > 0, "non-trivial frames"
    with pytest.raises(ValueError, match="copy_threads"):
        KnifeSim(nworld=2, device="cpu", copy_threads=0)


def test_randomization_changes_images_not_labels_and_is_seeded():
    def run(seed):
        out = list(
            generate(KNIFE, CameraParams(width=64, height=48), n_states=3, frames_per_state=2, seed=seed, device="cpu")
        )
        return out

    a, b, c = run(3), run(3), run(4)
    assert len(a) == 2 and a[0]["rgb"].shape == (3, 48, 64, 3)
    np.testing.assert_array_equal(a[0]["labels"], a[1]["labels"], err_msg="frames of one state share labels")
    np.testing.assert_array_equal(a[0]["state_ids"], a[1]["state_ids"])
    assert np.abs(a[0]["rgb"].astype(int) - a[1]["rgb"]).mean() > 2, "randomization must change the image"
    for x, y in zip(a, b, strict=True):  # determinism with a seed
        np.testing.assert_array_equal(x["rgb"], y["rgb"])
        np.testing.assert_array_equal(x["depth"], y["depth"])
        np.testing.assert_allclose(x["labels"], y["labels"])
    assert not np.array_equal(a[0]["labels"], c[0]["labels"])
    assert {"alpha", "beta_deg", "dot_scale", "smudge_frac", "aug_blur_px", "cam_rot_deg"} <= set(a[0]["params"])


def test_ood_occludes_20_percent_of_dots(sim6):
    cols = sim6.randomize(randomization_profile("ood"))
    np.testing.assert_allclose(cols["smudge_frac"], 0.2, atol=0.01)


def test_augment_identity_and_changes():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (2, 24, 32, 3), dtype=np.uint8)
    same, _ = augment_images(img, augment_profile("none"), np.random.default_rng(1))
    np.testing.assert_array_equal(same, img)
    out, cols = augment_images(img, augment_profile("ood"), np.random.default_rng(1))
    assert out.shape == img.shape and np.all(cols["aug_blur_px"] >= 1.2) and not np.array_equal(out, img)
    with pytest.raises(ValueError, match="uint8"):
        augment_images(img.astype(np.float32), augment_profile("train"), rng)
    with pytest.raises(ValueError, match="profile"):
        augment_profile("bogus")


def test_roi_and_source_knives():
    full = CameraParams(width=160, height=120, crop=(0, 0, 1, 1))
    roi = recommended_roi(full, KNIFE)
    assert 0 <= roi[0] < 0.15 and roi[2] > 0.75 and roi[1] < 0.25 and roi[3] > 0.75
    assert recommended_roi(CameraParams(), KNIFE) == (0.0, 0.0, 1.0, 1.0), "a cropped camera renders the ROI itself"
    # a simulated set's ROI holds the blade at the tip angle its loads aim at, not at recommended_roi's default
    meta = sim_dataset_meta(KNIFE, full, 45.0, 128, {})
    roi45 = list(recommended_roi(full, KNIFE, 45.0))
    assert meta["preprocess"]["roi"] == roi45 != list(recommended_roi(full, KNIFE))
    # the default crop holds the blade envelope of `cfw knife make-dataset`'s loads with room for the camera jitter
    # (+-1.5 mm, +-0.75 deg: ~14 ref px)
    lo, hi = _envelope_fractions(CameraParams(), KNIFE, knife_net.stream_profile("train").phi_max_deg)
    assert np.all(lo * [544, 357] >= 20) and np.all((1 - hi) * [544, 357] >= 20), (lo, hi)
    knives = sample_source_knives(5, np.random.default_rng(0))
    assert len({k.length_mm for k, _ in knives}) == 5
    for k, c in knives:
        k.validate()
        lo, hi = _envelope_fractions(c, k, 50.0)
        assert np.all(lo > 0) and np.all(hi < 1), f"source knife {k} leaves the crop: {lo} {hi}"


def test_crop_intrinsics_match_the_full_frame_render():
    """A crop at the same scale is the corresponding window of the full-frame render (independent reference)."""
    full = CameraParams(width=160, height=120, crop=(0, 0, 1, 1))
    crop = CameraParams(width=80, height=48, crop=(0.25, 0.3, 0.75, 0.7))
    K = crop.intrinsics()
    np.testing.assert_allclose(K[[0, 1], [0, 1]], full.intrinsics()[[0, 1], [0, 1]])
    # OpenCV convention: full-frame pixel u (centre) is crop pixel u - 40 (x) and v - 36 (y)
    np.testing.assert_allclose(K[:2, 2], full.intrinsics()[:2, 2] - [40, 36], atol=1e-9)
    out = []
    for cam in (full, crop):
        sim = KnifeSim(KNIFE, cam, nworld=1, device="cpu")
        sim.set_loads(np.array([[0.0, 20.0]]))
        sim.settle()
        sim.randomize(randomization_profile("none"))
        out.append(sim.render())
    (rgb_f, d_f), (rgb_c, d_c) = out
    win = (slice(None), slice(36, 84), slice(40, 120))
    assert np.mean(d_f[win] == d_c) > 0.99 and np.abs(d_f[win].astype(int) - d_c).max() <= 1
    assert np.mean(np.all(rgb_f[win] == rgb_c, axis=-1)) > 0.99


def test_parallel_workers_give_the_same_batches_and_throughput_runs():
    kw = dict(n_states=6, frames_per_state=2, batch_worlds=2, seed=5, device="cpu")
    cam = CameraParams(width=32, height=21)
    one = list(generate(KnifeParams(n_segments=6), cam, workers=1, **kw))
    two = list(generate(KnifeParams(n_segments=6), cam, workers=2, **kw))
    assert len(one) == len(two) == 6
    for x, y in zip(one, two, strict=True):
        np.testing.assert_array_equal(x["rgb"], y["rgb"])
        np.testing.assert_array_equal(x["depth"], y["depth"])
        np.testing.assert_array_equal(x["labels"], y["labels"])
        np.testing.assert_array_equal(x["state_ids"], y["state_ids"])
    assert [b["state_ids"][0] for b in one] == [0, 0, 2, 2, 4, 4]
    with pytest.raises(ValueError, match="workers"):
        next(generate(KNIFE, cam, workers=0))
    r = sim_throughput(device="cpu", n_images=8, batch_worlds=2, frames_per_state=2, width=32, height=21)
    assert r["images_per_s"] > 0 and r["render_only_images_per_s"] > 0
    assert set(r["stages_ms_per_image"]) == {"physics", "randomize", "render", "augment"}


def test_bad_params_raise():
    with pytest.raises(ValueError, match="thickness_mm"):
        KnifeParams(thickness_mm=-1).validate()
    with pytest.raises(ValueError, match="dot_diameter_mm"):
        KnifeParams(dot_diameter_mm=7.0).validate()
    with pytest.raises(ValueError, match="width"):
        CameraParams(width=2).validate()
    with pytest.raises(ValueError, match="nworld"):
        KnifeSim(nworld=0, device="cpu")
    sim = KnifeSim(KnifeParams(n_segments=4), CameraParams(width=16, height=12), nworld=2, device="cpu")
    with pytest.raises(ValueError, match="force_n"):
        sim.set_loads(np.zeros((3, 2)))
