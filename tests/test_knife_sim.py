"""Knife simulator: the hinge chain vs the elastica, renderer sanity against the analytic plane, the crop window,
loads covering the label ranges, seeding, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import knife_net
from knife_net import CameraParams, KnifeParams, KnifeStream, elastica_tip, linear_tip, recommended_roi
from knife_net._sim import _envelope_fractions

KNIFE = KnifeParams()
EI = KNIFE.ei_nm2  # 0.125 N m^2
L_M = KNIFE.length_mm * 1e-3
SIM_TOL = 0.03  # tip deflection and angle within 3 % of the elastica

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
    mu = 0.6  # pure moment: exact circular arc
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
    """Six worlds of the target knife on the CPU, and on CUDA when a GPU is present (the settle is a graph there)."""
    from cfw_learn import cuda_device_count

    if request.param != "cpu" and cuda_device_count() == 0:
        pytest.skip("no CUDA device on this machine")
    return KnifeStream("none", batch=6, device=request.param, seed=1)


def test_chain_matches_elastica(sim6):
    # (alpha, tilt beta toward -x in rad, mu): small, alpha 1 and 2 vertical, tilted push, tilted pull, with moment
    cases = [(0.25, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.5, 0.6, 0.0), (1.6, -0.5, 0.0), (0.8, 0.2, 0.4)]
    a, b, mu = (np.array(c) for c in zip(*cases, strict=True))
    F = a * EI / L_M**2
    force = np.stack([-F * np.sin(b), F * np.cos(b)], axis=1)
    gt = sim6.settle(force, mu * EI / L_M).cpu().numpy()
    for i in range(len(cases)):
        r = elastica_tip(100.0, EI, tuple(force[i]), mu[i] * EI / L_M)
        ref = np.array([r.dx_mm, r.dz_mm, r.dphi_deg])
        # relative 3 % on deflection and angle; dx (second order) relative to the deflection scale
        np.testing.assert_allclose(gt[i, 1:], ref[1:], rtol=SIM_TOL, err_msg=f"case {cases[i]}")
        assert abs(gt[i, 0] - ref[0]) <= SIM_TOL * max(ref[0], 0.1 * ref[1]), f"dx case {cases[i]}: {gt[i]} vs {ref}"


def test_render_sanity_flat_blade_depth(sim6):
    # unloaded: the straight blade (float32 body positions of a 0.1 m chain: ulp 7.5e-6 mm)
    np.testing.assert_allclose(sim6.settle(np.zeros((6, 2))).cpu().numpy(), 0.0, atol=1e-5)
    rgb, depth = (t.cpu().numpy() for t in sim6.render())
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
    blade = rgb[0][inside].mean(1)  # knife visible: brighter than the background, dots make dark pixels on it
    assert blade.std() > 10 and (blade < np.percentile(blade, 50) - 30).mean() > 0.03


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
        st = KnifeStream("none", cam, batch=1, device="cpu", seed=3)
        st.settle(np.array([[0.0, 20.0]]))
        out.append([t.numpy() for t in st.render()])
    (rgb_f, d_f), (rgb_c, d_c) = out
    win = (slice(None), slice(36, 84), slice(40, 120))
    assert np.mean(d_f[win] == d_c) > 0.99 and np.abs(d_f[win].astype(int) - d_c).max() <= 1
    assert np.mean(np.all(rgb_f[win] == rgb_c, axis=-1)) > 0.99


def test_default_loads_cover_the_label_ranges():
    """The streams' loads reach Δx 20 mm, Δz 30 mm, Δφ 45° (the label ranges), by the elastica, and ~0."""
    st = KnifeStream("target", batch=512, device="cpu", seed=0, n_clutter=0)
    loads = [st._draw_loads(st.geometry) for _ in range(8)]
    alpha = torch.cat([d["alpha"] for d in loads]).numpy()
    beta = torch.cat([d["beta_deg"] for d in loads]).numpy()
    fx, fz = (torch.cat([d[k] for d in loads]).numpy() for k in ("fx_n", "fz_n"))
    pushed = np.flatnonzero((beta > -5) & (beta < 15))
    top = pushed[np.argsort(-alpha[pushed])[:6]]
    tips = [elastica_tip(KNIFE.length_mm, EI, (float(fx[i]), float(fz[i]))) for i in top]
    phi_max = knife_net.stream_profile("train").phi_max_deg
    assert max(t.dx_mm for t in tips) >= 20.0 and max(t.dz_mm for t in tips) >= 30.0
    assert 45.0 <= max(t.dphi_deg for t in tips) <= phi_max + 1.0  # α_max(β) is interpolated between 6 tilts
    assert alpha.min() < 0.01 * alpha.max()


def test_frames_of_a_state_share_labels_differ_in_image_and_are_seeded():
    a = KnifeStream("train", batch=4, frames_per_state=2, device="cpu", seed=9, n_clutter=2).next()
    b = KnifeStream("train", batch=4, frames_per_state=2, device="cpu", seed=9, n_clutter=2).next()
    c = KnifeStream("train", batch=4, frames_per_state=2, device="cpu", seed=10, n_clutter=2).next()
    np.testing.assert_array_equal(a["labels"][:4].numpy(), a["labels"][4:].numpy())
    assert (a["frames"][:4].float() - a["frames"][4:].float()).abs().mean() > 2, "each frame redraws the scene"
    np.testing.assert_array_equal(a["frames"].numpy(), b["frames"].numpy())
    assert not np.array_equal(a["labels"].numpy(), c["labels"].numpy())
    assert {"alpha", "beta_deg", "smudge_frac", "cam_rot_deg"} <= set(a["params"])


def test_roi_of_full_and_cropped_cameras():
    full = CameraParams(width=160, height=120, crop=(0, 0, 1, 1))
    roi = recommended_roi(full, KNIFE)
    assert 0 <= roi[0] < 0.15 and roi[2] > 0.75 and roi[1] < 0.25 and roi[3] > 0.75
    assert recommended_roi(CameraParams(), KNIFE) == (0.0, 0.0, 1.0, 1.0), "a cropped camera renders the ROI itself"
    # the default crop holds the blade envelope of the loads with room for the camera mount error (~14 ref px)
    lo, hi = _envelope_fractions(CameraParams(), KNIFE, knife_net.stream_profile("train").phi_max_deg)
    assert np.all(lo * [544, 357] >= 20) and np.all((1 - hi) * [544, 357] >= 20), (lo, hi)


def test_bad_params_raise():
    with pytest.raises(ValueError, match="thickness_mm"):
        KnifeParams(thickness_mm=-1).validate()
    with pytest.raises(ValueError, match="dot_diameter_mm"):
        KnifeParams(dot_diameter_mm=7.0).validate()
    with pytest.raises(ValueError, match="width"):
        CameraParams(width=2).validate()
    with pytest.raises(ValueError, match="batch"):
        KnifeStream("none", batch=0, device="cpu")
    with pytest.raises(ValueError, match="profile"):
        KnifeStream("bogus", batch=1, device="cpu")
    st = KnifeStream("none", batch=2, device="cpu")
    with pytest.raises(ValueError, match="force_m"):
        st.settle(np.zeros((3, 2)))
