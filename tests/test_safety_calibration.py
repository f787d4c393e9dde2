"""Sensor calibration (safety_gpu, §5.1.1): the robot's synthetic cloud, back-projection, and the calibration bars."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import cfw_learn as cl
import safety_gpu as sg
from cfw_learn import pbd

Q0 = np.array([0.4, -1.1, 1.3, 0.3, 0.9, 0.2])


def test_bad_clouds_raise():
    with pytest.raises(ValueError, match=r"cloud must have shape \(N, 3\)"):
        sg.calibrate_sensor(np.zeros((10, 2)), cl.load_kr10(), np.zeros(6))
    with pytest.raises(ValueError, match="cloud is empty"):
        sg.calibrate_sensor(np.full((5, 3), np.nan), cl.load_kr10(), np.zeros(6))
    with pytest.raises(ValueError, match="cloud after the range cutoff"):
        sg.calibrate_sensor(np.full((50, 3), 9.0), cl.load_kr10(), np.zeros(6), max_range=4.0)


def test_depth_to_points_matches_pinhole():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 3.0, (4, 5))
    d[1, 2] = 0.0
    p = sg.depth_to_points(d, (100.0, 120.0, 2.0, 1.5))
    ref = [((u - 2.0) * d[v, u] / 100.0, (v - 1.5) * d[v, u] / 120.0, d[v, u]) for v in range(4) for u in range(5)
           if d[v, u] > 0]  # fmt: skip
    np.testing.assert_allclose(p, ref, atol=1e-15, err_msg="back-projection")


def _seg_dist(p, a, b, r):
    """Distance of points to a capsule's surface, written out independently of the module under test."""
    ab = b - a
    u = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1) - r


def test_robot_cloud_on_union_surface(kr10):
    p, n = sg.robot_cloud(kr10, Q0, spacing=0.01)
    frames = cl.Kinematics(kr10, "cpu", dtype=torch.float64).fk(Q0[None])[0].numpy()
    caps = [(cl.FRAMES.index(k), kr10.capsules[k].p0, kr10.capsules[k].p1, kr10.capsules[k].radius) for k in cl.LINKS]
    caps.append((cl.FRAMES.index("tool0"), (0.0, 0.0, 0.0), (0.0, 0.0, kr10.ft.thickness), kr10.ft.radius))
    dist = np.stack([_seg_dist(p, F[:3, :3] @ np.asarray(a) + F[:3, 3], F[:3, :3] @ np.asarray(b) + F[:3, 3], r)
                     for F, a, b, r in ((frames[f], a, b, r) for f, a, b, r in caps)])  # fmt: skip
    np.testing.assert_allclose(dist.min(0), 0.0, atol=1e-9, err_msg="every point on some capsule surface")
    assert (dist > -1e-9).all(), "no point inside another capsule"
    assert (p[:, 2] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12, err_msg="unit normals")


def _depth_scene(seed=0, width=640, height=480):
    model = cl.load_kr10()
    caps = sg.RobotVolume(model, "cpu").world_capsules_q(Q0[None])
    boxes = sg.BoxSet([sg.Box((0, 0, -0.05), (3, 3, 0.05)), sg.Box((0.9, -0.6, 0.35), (0.2, 0.3, 0.35))], "cpu")
    intr = sg.Intrinsics.from_fov(width, height, 70.0)
    cam = sg.DepthCamera(intr, tuple(map(tuple, sg.look_at((-1.5, -2.0, 1.8), (0.3, 0, 0.5)))), noise_std_m=0.002)
    pts = sg.depth_to_points(sg.render_depth(cam, boxes, caps, seed=seed).numpy(), intr)
    return model, cam, pts


def test_calibrate_sensor_simulated_depth_camera():
    """Acceptance: sensor calibration from a simulated depth camera (safety_gpu ray caster): <= 1 cm, <= 0.5°."""
    model, cam, pts = _depth_scene()
    cal = sg.calibrate_sensor(pts, model, Q0, global_method="multistart", refine="torch")
    t, a = pbd.transform_error(cal.T_base_sensor, cam.pose)
    assert t <= 0.01 and a <= 0.5, (t, a)
    assert set(cal.timings) >= {"cutoff", "filtration", "normals", "global", "fine", "total"}


def test_calibrate_sensor_open3d_path():
    if not pbd.open3d_available():
        pytest.skip("open3d (optional extra 'pbd') is not usable here")
    model, cam, pts = _depth_scene(seed=1)
    cal = sg.calibrate_sensor(pts, model, Q0, global_method="open3d", refine="open3d")
    t, a = pbd.transform_error(cal.T_base_sensor, cam.pose)
    assert cal.registration.path == "open3d-fpfh-ransac+open3d-icp"
    assert t <= 0.01 and a <= 0.5, (t, a)
