"""Workspace sketching (Eq 4.10–4.15): boxes from marked points, scene JSON, MoveIt export, safety_gpu obstacles."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cfw_learn as cl
from cfw_learn import pbd


def _known_box(seed=0):
    rng = np.random.default_rng(seed)
    R = cl.rpy_to_matrix(rng.uniform(-np.pi, np.pi, 3))
    c, size = rng.uniform(-1, 1, 3), rng.uniform(0.1, 1.0, 3)

    def corner(s):
        return c + R @ (np.asarray(s, float) * size / 2)

    # P2 at (-,-,+), P1 along +x, P3 along +y, P4 below P2: clockwise seen from outside (+z), so z = x × y' = +z
    # points out of the box and P4 (or a negative height) extends it along -z
    return R, c, size, [corner((1, -1, 1)), corner((-1, -1, 1)), corner((-1, 1, 1)), corner((-1, -1, -1))]


@pytest.mark.parametrize("seed", range(5))
def test_box_exact_for_right_angle_marks(seed):
    R, c, size, (p1, p2, p3, p4) = _known_box(seed)
    b = pbd.box_from_points(p1, p2, p3, p4=p4, safety_scale=1.0)
    np.testing.assert_allclose(b.center, c, atol=1e-12, err_msg="Eq 4.15 centre")
    np.testing.assert_allclose(b.size, size, atol=1e-12, err_msg="Eq 4.10-4.12 D, W, H")
    np.testing.assert_allclose(b.rotation, R, atol=1e-12, err_msg="Eq 4.13/4.14 x, y and z = x × y'")
    np.testing.assert_allclose(np.sort(b.corners(scaled=False), 0), np.sort(np.array(_corners(R, c, size)), 0),
                               atol=1e-12, err_msg="corners")  # fmt: skip
    h = pbd.box_from_points(p1, p2, p3, height=-size[2], safety_scale=1.0)  # given height instead of P4
    np.testing.assert_allclose(h.T_frame_box, b.T_frame_box, atol=1e-12, err_msg="height given == P4")


def _corners(R, c, size):
    return [c + R @ (np.array([sx, sy, sz]) * size / 2) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]


def test_box_noisy_marks_orthonormal_and_close():
    rng = np.random.default_rng(1)
    R, c, size, pts = _known_box(1)
    for _ in range(50):
        b = pbd.box_from_points(*(p + rng.normal(0, 2e-3, 3) for p in pts), safety_scale=1.0)
        Rb = b.rotation
        np.testing.assert_allclose(Rb.T @ Rb, np.eye(3), atol=1e-12, err_msg="orthonormal frame")
        np.testing.assert_allclose(np.linalg.det(Rb), 1.0, atol=1e-12, err_msg="right-handed")
        assert np.linalg.norm(b.center - c) < 0.01
        assert np.abs(np.asarray(b.size) - size).max() < 0.01


def test_box_non_right_angle_uses_eq414_orthogonalization():
    b = pbd.box_from_points([1, 0, 0], [0, 0, 0], [0.2, 1, 0], height=0.5, safety_scale=1.0)
    np.testing.assert_allclose(b.rotation, np.eye(3), atol=1e-12, err_msg="y = z × x, not P3 − P2")
    np.testing.assert_allclose(b.size, [1.0, np.hypot(0.2, 1), 0.5], err_msg="W = |P3 − P2| (Eq 4.10)")


def test_safety_scale_applied():
    R, c, size, (p1, p2, p3, p4) = _known_box(2)
    b = pbd.box_from_points(p1, p2, p3, p4=p4, safety_scale=1.25)
    np.testing.assert_allclose(b.scaled_size, 1.25 * size, atol=1e-12, err_msg="s · (D, W, H)")
    np.testing.assert_allclose(b.center, c, atol=1e-12, err_msg="scaled about the centre")
    assert b.contains(_corners(R, c, size)).all() and b.contains(np.array([p1, p2, p3, p4])).all()
    assert not b.contains(c + R @ (0.63 * size * np.array([1, 0, 0])), scaled=True).any()
    np.testing.assert_allclose(b.to_dict()["size"], 1.25 * size, err_msg="JSON carries the scaled size")


def test_box_bad_input():
    with pytest.raises(ValueError, match="p1, p2, p3 are collinear"):
        pbd.box_from_points([0, 0, 0], [1, 1, 1], [2, 2, 2.0000001], height=1.0)
    with pytest.raises(ValueError, match="distinct corners"):
        pbd.box_from_points([0, 0, 0], [0, 0, 0], [1, 0, 0], height=1.0)
    with pytest.raises(ValueError, match="p4 lies in the plane"):
        pbd.box_from_points([1, 0, 0], [0, 0, 0], [0, 1, 0], p4=[0.5, 0.5, 0])
    with pytest.raises(ValueError, match="exactly one of p4"):
        pbd.box_from_points([1, 0, 0], [0, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="safety_scale"):
        pbd.box_from_points([1, 0, 0], [0, 0, 0], [0, 1, 0], height=1.0, safety_scale=0.9)
    with pytest.raises(ValueError, match="p3 must be"):
        pbd.box_from_points([1, 0, 0], [0, 0, 0], [0, np.nan, 0], height=1.0)


def test_pose7_points_accepted():
    q = [0.0, 0.0, 0.0, 1.0]
    a = pbd.box_from_points([1, 0, 0, *q], [0, 0, 0, *q], [0, 1, 0, *q], p4=[0, 0, 1, *q])
    b = pbd.box_from_points([1, 0, 0], [0, 0, 0], [0, 1, 0], p4=[0, 0, 1])
    np.testing.assert_allclose(a.T_frame_box, b.T_frame_box, err_msg="Eq 4.9 poses: the position is used")


def test_scene_json_roundtrip_moveit_and_safety_gpu(tmp_path):
    scene = pbd.Scene()
    for seed in range(3):
        _, _, _, (p1, p2, p3, p4) = _known_box(seed)
        scene.add(pbd.box_from_points(p1, p2, p3, p4=p4, safety_scale=1.1, name=f"b{seed}"))
    scene.add(pbd.box_from_points(p1, p2, p3, p4=p4, safety_scale=1.3, name="b2"))  # replaces by name
    assert [b.name for b in scene.boxes] == ["b0", "b1", "b2"]
    path = pbd.save_scene(tmp_path / "scene.json", scene)
    back = pbd.load_scene(path)
    for a, b in zip(scene.boxes, back.boxes, strict=True):
        np.testing.assert_allclose(b.T_frame_box, a.T_frame_box, atol=1e-12, err_msg="pose roundtrip")
        np.testing.assert_allclose(b.scaled_size, a.scaled_size, atol=1e-12, err_msg="size roundtrip")
    mv = scene.to_moveit()
    assert mv[0]["header"]["frame_id"] == "base_link" and mv[0]["primitives"][0]["type"] == 1
    o = mv[2]["primitive_poses"][0]["orientation"]
    np.testing.assert_allclose(cl.quat_to_matrix([o["x"], o["y"], o["z"], o["w"]]), scene.boxes[2].rotation,
                               atol=1e-12, err_msg="MoveIt orientation")  # fmt: skip
    json.dumps(mv)
    import safety_gpu as sg

    boxes = [sg.Box(**d) for d in scene.as_box_dicts()]
    np.testing.assert_allclose(2 * np.asarray(boxes[1].half_size), scene.boxes[1].scaled_size, err_msg="sg.Box")
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="format"):
        pbd.load_scene(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="does not exist"):
        pbd.load_scene(tmp_path / "missing.json")
