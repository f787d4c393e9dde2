"""Point-cloud label pipeline (§6.3.2): exact curves, simulator truth on dataset depth, full frames, bad input.

References, none of which is the code under test: the exact elastica (``knife_net.elastica_tip``, a BVP solve) and
a circular arc for synthetic clouds; the MuJoCo simulator's tip pose (``labels.csv``) for rendered dataset frames.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from knife_net import (
    CameraParams,
    KnifeParams,
    KnifeStream,
    LabelParams,
    depth_to_mount_points,
    elastica_tip,
    frame_camera_pose,
    labels_from_depth,
    labels_from_points,
    load_dataset,
    write_stream_dataset,
)

KNIFE = KnifeParams()
EXACT_TOL = (0.05, 0.05, 0.2)  # mm, mm, deg: clean dense clouds of an exact elastica (model error of the cubic θ(s))
FRAME_TOL = (0.4, 0.7, 1.0)  # mm, mm, deg: any one 128 × 84 dataset frame (1 mm depth, ~1.1 mm pixels)
FRAME_MAE = (0.1, 0.2, 0.3)  # mm, mm, deg: mean absolute error over a set of dataset frames
BIAS_BAR_DEG = 1.0  # issue 34: Δφ bias over the label range


# ------------------------------------------------------------------------------------------------ exact clouds
def _cloud(x_mm, z_mm, th, thickness_mm, step=0.25, half_width=8.0, clamp_top=6.0):
    """Back face of a centreline ``(x, z, θ)`` sampled every ``step`` of arc, and the clamp top up to the edge."""
    h = 0.5 * thickness_mm
    bx, bz = x_mm - h * np.sin(th), z_mm + h * np.cos(th)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(bx), np.diff(bz)))])
    sq = np.arange(0.5 * step, s[-1], step)
    xs, zs = np.interp(sq, s, bx), np.interp(sq, s, bz)
    ys = np.arange(-half_width, half_width + 1e-9, 2.0)
    blade = np.stack([np.repeat(xs, len(ys)), np.tile(ys, len(xs)), np.repeat(zs, len(ys))], 1)
    cx = np.arange(-12.0, 0.0, step) + 0.5 * step  # the last sample half a step before the edge
    clamp = np.stack([np.repeat(cx, len(ys)), np.tile(ys, len(cx)), np.full(len(cx) * len(ys), clamp_top)], 1)
    return np.concatenate([clamp, blade])


def _elastica(alpha, beta_deg, n=801):
    F = alpha * KNIFE.ei_nm2 / (KNIFE.length_mm * 1e-3) ** 2
    b = math.radians(beta_deg)
    return elastica_tip(KNIFE.length_mm, KNIFE.ei_nm2, (-F * math.sin(b), F * math.cos(b)), n_points=n)


LOADS = [(0.3, 0.0), (1.0, -30.0), (1.5, 45.0), (2.0, 0.0), (2.5, -30.0), (2.2, 20.0)]


@pytest.fixture(scope="module")
def elasticas():
    return [_elastica(a, b) for a, b in LOADS]


def test_exact_elastica_clouds_over_the_range(elasticas):
    """Clean clouds of the exact elastica (tip angles 8–56°): the labels are the elastica's tip to the model error."""
    phis = [e.dphi_deg for e in elasticas]
    assert min(phis) < 10 and max(phis) > 50, f"loads must span the label range, got tip angles {phis}"
    for e in elasticas:
        pts = _cloud(e.x_mm, e.z_mm, e.theta_rad, KNIFE.thickness_mm)
        fit = labels_from_points(pts, KNIFE.length_mm, KNIFE.thickness_mm)
        ref = np.array([e.dx_mm, e.dz_mm, e.dphi_deg])
        err = fit.labels - ref
        assert np.all(np.abs(err) <= EXACT_TOL), f"elastica tip {ref.round(3)}: error {err.round(4)} (tol {EXACT_TOL})"
        assert abs(fit.x0_mm) <= 0.13, f"clamp edge found at {fit.x0_mm:.3f} mm (truth 0, samples 0.25 mm apart)"
        np.testing.assert_allclose(fit.centreline(3)[-1], [e.x_mm[-1], e.z_mm[-1]], atol=0.06, err_msg="tip point")


def test_thesis_cubic_zx_is_biased_at_large_deflection(elasticas):
    """Why the default model is the cubic θ(s): the thesis's literal cubic z(x) misses the tip angle by > 1° at 45°+."""
    e = elasticas[3]  # α = 2: tip angle ≈ 45°
    assert 40 < e.dphi_deg < 50
    pts = _cloud(e.x_mm, e.z_mm, e.theta_rad, KNIFE.thickness_mm)
    zx = labels_from_points(pts, KNIFE.length_mm, KNIFE.thickness_mm, LabelParams(model="zx", order=3))
    arc = labels_from_points(pts, KNIFE.length_mm, KNIFE.thickness_mm)
    assert abs(zx.dphi_deg - e.dphi_deg) > 1.0, f"z(x) cubic error {zx.dphi_deg - e.dphi_deg:.2f} deg"
    assert abs(arc.dphi_deg - e.dphi_deg) <= EXACT_TOL[2]
    small = elasticas[0]  # at small deflection both agree with the elastica
    pts = _cloud(small.x_mm, small.z_mm, small.theta_rad, KNIFE.thickness_mm)
    zx = labels_from_points(pts, KNIFE.length_mm, KNIFE.thickness_mm, LabelParams(model="zx", order=3))
    assert abs(zx.dphi_deg - small.dphi_deg) <= 0.2


def test_circular_arc_needs_the_free_tip():
    """A pure tip moment bends the blade into a circle (θ = s/R): exact with ``moment_free_tip=False``; the default
    moment-free prior is biased there — the documented limit."""
    L, R = KNIFE.length_mm, 150.0
    s = np.linspace(0.0, L, 801)
    th = s / R
    pts = _cloud(R * np.sin(th), R * (1 - np.cos(th)), th, KNIFE.thickness_mm)
    ref = np.array([L - R * math.sin(L / R), R * (1 - math.cos(L / R)), math.degrees(L / R)])
    free = labels_from_points(pts, L, KNIFE.thickness_mm, LabelParams(moment_free_tip=False))
    np.testing.assert_allclose(free.labels, ref, atol=0.02, err_msg="free-tip cubic on a circle")
    prior = labels_from_points(pts, L, KNIFE.thickness_mm)
    assert abs(prior.dphi_deg - ref[2]) > 1.0, "the moment-free prior should not fit a pure-moment circle"


def test_outliers_and_hidden_tip(elasticas):
    """5 % stray points in the slice move the labels little; a tip out of view is refused, not extrapolated."""
    e = elasticas[4]
    pts = _cloud(e.x_mm, e.z_mm, e.theta_rad, KNIFE.thickness_mm)
    rng = np.random.default_rng(7)
    n = len(pts) // 20
    stray = np.stack([rng.uniform(0, 100, n), rng.uniform(-8, 8, n), rng.uniform(-8, 60, n)], 1)
    fit = labels_from_points(np.concatenate([pts, stray]), KNIFE.length_mm, KNIFE.thickness_mm)
    err = fit.labels - [e.dx_mm, e.dz_mm, e.dphi_deg]
    assert np.all(np.abs(err) <= [0.1, 0.1, 0.3]), f"with stray points: error {err.round(3)}"
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e.x_mm), np.diff(e.z_mm)))])
    seen = s <= KNIFE.length_mm - 15.0
    cut = _cloud(e.x_mm[seen], e.z_mm[seen], e.theta_rad[seen], KNIFE.thickness_mm)
    with pytest.raises(ValueError, match="tip is out of view"):
        labels_from_points(cut, KNIFE.length_mm, KNIFE.thickness_mm)


# ------------------------------------------------------------------------------------------------ dataset depth
@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """24 states of the target knife and 24 of the training family, rendered on the CPU into the dataset format."""
    out = {}
    for profile, seed in (("target", 3401), ("train", 3402)):
        root = tmp_path_factory.mktemp(f"labels_{profile}")
        write_stream_dataset(root, profile, n_states=24, frames_per_state=1, seed=seed, device="cpu", batch=24)
        out[profile] = load_dataset(root)
    return out


def _label_set(ds, params=None, noise_mm=0.0, seed=0):
    cam = CameraParams.from_dict(ds.meta["camera"]["params"])
    K = np.asarray(ds.meta["camera"]["intrinsics"])
    rng = np.random.default_rng(seed)
    est, x0 = [], []
    for i in range(len(ds)):
        row = {k: v[i] for k, v in ds.params.items()}
        depth = ds.read_depth(i)
        if noise_mm:
            d = depth + rng.uniform(-0.5, 0.5, depth.shape) + noise_mm * rng.standard_normal(depth.shape)
            depth = np.where(depth > 0, np.round(d), 0).astype(np.uint16)
        fit = labels_from_depth(depth, K, frame_camera_pose(cam, row), row["length_mm"], row["thickness_mm"], params)
        est.append(fit.labels)
        x0.append(fit.x0_mm)
    return np.array(est) - ds.labels, np.array(x0)


@pytest.mark.parametrize("profile", ["target", "train"])
def test_dataset_depth_against_simulator_truth(frames, profile):
    """Every frame labelled within FRAME_TOL of the simulator's tip; the MAE and the Δφ bias per third of the label
    range within their bars; the clamp edge within a pixel of the mount frame's origin."""
    ds = frames[profile]
    truth = ds.labels
    assert truth[:, 2].min() < 10 and truth[:, 2].max() > 40, f"states must span the range, got {truth[:, 2].round(1)}"
    if profile == "train":
        assert np.ptp(ds.params["length_mm"]) > 8 and np.ptp(ds.params["thickness_mm"]) > 0.1, "a family of knives"
    err, x0 = _label_set(ds)
    worst = np.abs(err).max(0)
    assert np.all(worst <= FRAME_TOL), f"{profile}: worst error {worst.round(3)} (tol {FRAME_TOL})"
    mae = np.abs(err).mean(0)
    assert np.all(mae <= FRAME_MAE), f"{profile}: MAE {mae.round(3)} (bar {FRAME_MAE})"
    for lo, hi in ((0, 18), (18, 36), (36, 90)):
        m = (truth[:, 2] >= lo) & (truth[:, 2] < hi)
        assert m.sum() >= 3, f"{profile}: only {m.sum()} frames with Δφ in [{lo}, {hi})"
        bias = err[m, 2].mean()
        assert abs(bias) <= BIAS_BAR_DEG, f"{profile}: Δφ bias {bias:.3f} deg on [{lo}, {hi}) deg"
    assert abs(err[:, 2].mean()) <= 0.25, f"{profile}: overall Δφ bias {err[:, 2].mean():.3f} deg"
    assert np.all(np.abs(x0) <= 0.75), f"{profile}: clamp edge at {x0.round(2)} mm (truth 0)"


def test_dataset_depth_with_sensor_noise_and_the_thesis_cubic(frames):
    """Depth noise of 0.5 mm (re-quantized) keeps every frame labelled near the truth; the thesis's literal cubic
    z(x) on the same clean frames carries more than the 1° Δφ bias bar at large deflection."""
    ds = frames["target"]
    err, _ = _label_set(ds, noise_mm=0.5, seed=1)
    mae = np.abs(err).mean(0)
    assert np.all(mae <= [0.15, 0.3, 0.5]), f"noisy depth: MAE {mae.round(3)}"
    assert np.all(np.abs(err).max(0) <= [0.6, 1.0, 1.6]), f"noisy depth: worst {np.abs(err).max(0).round(3)}"
    err_zx, _ = _label_set(ds, LabelParams(model="zx", order=3))
    big = ds.labels[:, 2] >= 36
    assert big.sum() >= 3
    assert err_zx[big, 2].mean() > BIAS_BAR_DEG, f"thesis cubic bias {err_zx[big, 2].mean():.2f} deg at Δφ ≥ 36°"


# ------------------------------------------------------------------------------------------------ full frames
CAM_FULL = CameraParams(width=640, height=480, crop=(0, 0, 1, 1))  # the RealSense frame a recording has


@pytest.fixture(scope="module")
def full_frames():
    """Six states spanning the label range rendered at 640 × 480 (uint16 mm depth)."""
    sim = KnifeStream("none", CAM_FULL, batch=6, device="cpu")
    sim.set_knife(KNIFE)
    a = np.array([0.0, 0.5, 1.0, 2.0, 1.5, 1.8])
    b = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.7])
    F = a * KNIFE.ei_nm2 / (KNIFE.length_mm * 1e-3) ** 2
    gt = sim.settle(np.stack([-F * np.sin(b), F * np.cos(b)], axis=1)).cpu().numpy()
    _rgb, depth = sim.render()
    return depth.cpu().numpy(), gt


def test_full_frame_matches_ground_truth(full_frames):
    depth, gt = full_frames
    assert gt[:, 0].max() > 19 and gt[:, 1].max() > 30 and gt[:, 2].max() > 45, "cases must span the label range"
    K, T = CAM_FULL.intrinsics(), CAM_FULL.T_mount_cam()
    for i in range(len(gt)):
        fit = labels_from_depth(depth[i], K, T, KNIFE.length_mm, KNIFE.thickness_mm)
        err = fit.labels - gt[i]
        assert np.all(np.abs(err) <= [0.15, 0.15, 0.3]), f"state {gt[i].round(2)}: error {err.round(3)}"
        assert abs(fit.x0_mm) < 0.3, f"clamp edge found at {fit.x0_mm:.2f} mm"


# ------------------------------------------------------------------------------------------------ bad input
def test_depth_to_points_plane():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 500.0)
    pts = depth_to_mount_points(depth, K, np.eye(4))
    np.testing.assert_allclose(pts[:, 2], 500.0)
    np.testing.assert_allclose(pts[0, :2], [(0 - 32) * 5.0, (0 - 24) * 5.0])


def test_bad_input_is_rejected_by_name(full_frames):
    depth, _ = full_frames
    d0 = depth[0]
    K, T = CAM_FULL.intrinsics(), CAM_FULL.T_mount_cam()
    bad = [
        (dict(depth=depth[:2]), "2-D"),
        (dict(depth=np.full(d0.shape, np.nan)), "finite"),
        (dict(depth=d0.astype(bool)), "integer or float"),
        (dict(K=np.eye(2)), "K must be"),
        (dict(T_mount_cam=np.eye(3)), "T_mount_cam must be"),
        (dict(T_mount_cam=np.diag([1.0, 1.0, -1.0, 1.0])), "proper rotation"),
        (dict(length_mm=0.0), "length_mm"),
        (dict(length_mm=float("nan")), "length_mm"),
        (dict(thickness_mm=-0.5), "thickness_mm"),
        (dict(depth_scale_mm=0.0), "depth_scale_mm"),
        (dict(params=LabelParams(model="spline")), "LabelParams.model"),
        (dict(params=LabelParams(order=1)), "LabelParams.order"),
        (dict(params=LabelParams(patch_half_width_mm=0.0)), "LabelParams.patch_half_width_mm"),
        (dict(params=LabelParams(start_search_mm=(5.0, -5.0))), "LabelParams.start_search_mm"),
        (dict(params=LabelParams(max_tip_gap_mm=-1.0)), "LabelParams.max_tip_gap_mm"),
        (dict(params=LabelParams(outlier_mad=-1.0)), "LabelParams.outlier_mad"),
        (dict(depth=np.zeros_like(d0)), "points in the slice"),
    ]
    base = dict(depth=d0, K=K, T_mount_cam=T, length_mm=100.0, thickness_mm=0.5)
    for change, match in bad:
        with pytest.raises(ValueError, match=match):
            labels_from_depth(**{**base, **change})
    no_clamp = d0.copy()
    pts = depth_to_mount_points(no_clamp, K, T)
    v, u = np.nonzero(no_clamp > 0)
    no_clamp[v[pts[:, 0] < 1.0], u[pts[:, 0] < 1.0]] = 0  # cut the clamp out of the view
    with pytest.raises(ValueError, match="discontinuity|clamp"):
        labels_from_depth(no_clamp, K, T, 100.0, 0.5)
    with pytest.raises(ValueError, match="points_mm must be"):
        labels_from_points(np.zeros((10, 2)), 100.0, 0.5)
    with pytest.raises(ValueError, match="needs T_mount_cam"):
        labels_from_points(pts, 100.0, 0.5, depth_quantum_mm=1.0)


# ------------------------------------------------------------------------------------------------ cfw reproduce labels
def test_cfw_reproduce_labels_quick(tmp_path, capsys):
    """The registered experiment runs in its CI size; its numbers are those of its per-frame CSV."""
    from train.cli import main

    out = tmp_path / "labels"
    assert main(["reproduce", "labels", "--quick", "--out", str(out), "--device", "cpu"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"] == "pass" and set(m["profiles"]) == {"target", "train"}
    for profile, pm in m["profiles"].items():
        with open(out / f"errors_{profile}.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == m["frames_per_profile"] == 16 and not any(r["refused"] for r in rows)
        col = {k: np.array([float(r[k]) for r in rows]) for k in ("est_dphi_deg", "true_dphi_deg", "err_dphi_deg")}
        err = np.stack([col["est_dphi_deg"] - col["true_dphi_deg"], col["err_dphi_deg"]], 1)
        np.testing.assert_allclose(err[:, 0], err[:, 1], atol=1e-9, err_msg="CSV error column")
        np.testing.assert_allclose(pm["stats"]["dphi_deg"]["mean"], err[:, 1].mean(), atol=1e-9)
        np.testing.assert_allclose(pm["stats"]["dphi_deg"]["mae"], np.abs(err[:, 1]).mean(), atol=1e-9)
        assert abs(pm["worst_bin_dphi_bias_deg"]) <= BIAS_BAR_DEG
        assert pm["stats_thesis_cubic"]["dphi_deg"]["mae"] > pm["stats"]["dphi_deg"]["mae"]
    assert (out / "label_error_vs_dphi.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| target: Δφ bias, worst 10° bin" in (out / "report.md").read_text()
    assert "verdict: pass" in capsys.readouterr().out
