"""Point-cloud label pipeline: agreement with simulator ground truth on noise-free depth, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from knife_net import CameraParams, KnifeParams, KnifeSim, LabelParams, depth_to_points, labels_from_depth

KNIFE = KnifeParams()
CAM = CameraParams(width=640, height=480, crop=(0, 0, 1, 1))  # full RealSense frame, what the pipeline is meant for
POS_TOL_MM, ANG_TOL_DEG = 0.2, 0.3  # issue 5 acceptance


@pytest.fixture(scope="module")
def rendered():
    """Six states spanning the label range (up to ~20 mm / 54 mm / 51 deg), rendered once (uint16 mm depth)."""
    sim = KnifeSim(KNIFE, CAM, nworld=6, device="cpu")
    a = np.array([0.0, 0.5, 1.0, 2.0, 1.5, 1.8])
    b = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.7])
    F = a * KNIFE.ei_nm2 / (KNIFE.length_mm * 1e-3) ** 2
    sim.set_loads(np.stack([-F * np.sin(b), F * np.cos(b)], axis=1))
    sim.settle()
    _rgb, depth = sim.render()
    return depth, sim.ground_truth()


def test_labels_match_ground_truth_over_the_range(rendered):
    depth, gt = rendered
    assert gt[:, 0].max() > 19 and gt[:, 1].max() > 30 and gt[:, 2].max() > 45, "cases must span the label range"
    K, T = CAM.intrinsics(), CAM.T_mount_cam()
    for i in range(len(gt)):
        fit = labels_from_depth(depth[i], K, T, KNIFE.length_mm, KNIFE.thickness_mm)  # default: 5th order
        err = fit.labels - gt[i]
        assert np.all(np.abs(err[:2]) <= POS_TOL_MM), f"state {gt[i]}: position error {err[:2]} mm"
        assert abs(err[2]) <= ANG_TOL_DEG, f"state {gt[i]}: angle error {err[2]:.3f} deg"
        assert abs(fit.x0_mm) < 0.3, f"clamp edge found at {fit.x0_mm:.2f} mm"


def test_cubic_is_not_enough_at_large_deflection(rendered):
    """Documents why the default order is 5: the thesis's cubic is biased by > 1 deg at ~45 deg."""
    depth, gt = rendered
    fit = labels_from_depth(depth[3], CAM.intrinsics(), CAM.T_mount_cam(), KNIFE.length_mm, 0.5, LabelParams(order=3))
    assert abs(fit.dphi_deg - gt[3, 2]) > 1.0
    fit = labels_from_depth(depth[1], CAM.intrinsics(), CAM.T_mount_cam(), KNIFE.length_mm, 0.5, LabelParams(order=3))
    assert np.all(np.abs(fit.labels - gt[1]) <= [POS_TOL_MM, POS_TOL_MM, ANG_TOL_DEG])


def test_depth_to_points_plane():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 500.0)
    pts = depth_to_points(depth, K, np.eye(4))
    np.testing.assert_allclose(pts[:, 2], 500.0)
    np.testing.assert_allclose(pts[0, :2], [(0 - 32) * 5.0, (0 - 24) * 5.0])


def test_bad_input_errors(rendered):
    depth, _ = rendered
    K, T = CAM.intrinsics(), CAM.T_mount_cam()
    with pytest.raises(ValueError, match="2-D"):
        labels_from_depth(depth[:2], K, T, 100.0, 0.5)
    with pytest.raises(ValueError, match="points in the slice"):
        labels_from_depth(np.zeros_like(depth[0]), K, T, 100.0, 0.5)
    no_clamp = depth[0].copy()
    pts = depth_to_points(no_clamp, K, T, dequantize=False)
    v, u = np.nonzero(no_clamp > 0)
    no_clamp[v[pts[:, 0] < 1.0], u[pts[:, 0] < 1.0]] = 0  # cut the clamp out of the view
    with pytest.raises(ValueError, match="discontinuity|clamp"):
        labels_from_depth(no_clamp, K, T, 100.0, 0.5)
    with pytest.raises(ValueError, match="order"):
        labels_from_depth(depth[0], K, T, 100.0, 0.5, LabelParams(order=1))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        labels_from_depth(depth[0], np.eye(2), T, 100.0, 0.5)
