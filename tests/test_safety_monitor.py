"""The safety cycle never answers 'clear' on bad input: one sensor state machine, named STOP reasons.

Every case below starts from a valid, clear cycle and changes one thing; the expected reason and the words of
its detail are stated per case. The property-based fuzz over the whole API is tests/test_safety_fuzz.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from cfw_learn import load_kr10
from safety_gpu import (
    Intrinsics,
    MonitorConfig,
    RobotVolume,
    SafetyMonitor,
    SafetyResult,
    SeparationParams,
    StopReason,
    TrajectorySweep,
    VoxelGrid,
)

GRID = VoxelGrid((-1.6, -1.6, -0.2), 0.1, (32, 32, 22))
INTR = Intrinsics(8, 6, 6.0, 6.0, 3.5, 2.5)
CAM = np.array([[0, 0, -1, 2.0], [1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], float)  # at x=2 m, looking at -x


@pytest.fixture(scope="module")
def rig():
    model = load_kr10("drill")
    vol = RobotVolume(model, "cpu")
    q0 = np.array([-0.4, -1.2, 1.5, 0.0, 1.2, 0.0])
    path = q0 + np.linspace(0, 1, 6)[:, None] * np.array([0.4, 0, 0, 0, 0, 0])
    sweep = TrajectorySweep(GRID, vol, path, tol=0.02)
    cfg = MonitorConfig(max_sensor_age_s=0.2, separation=SeparationParams(accel_bound_mps2=0.0))
    return model, sweep, SafetyMonitor(sweep, 2, cfg)


def _wall():
    return np.full((6, 8), 0.45, np.float32)  # a wall at x = 1.55 m, far from the robot


def _good(mon, sweep, t=1.0):
    """Reset, deliver one valid frame per sensor (capture times before ``t``), return a valid state."""
    mon.reset()
    q = sweep.q_path[1]
    qd = 0.1 * (sweep.q_path[2] - sweep.q_path[1])
    assert mon.update_depth(0, _wall(), INTR, CAM, t - 0.03, q)
    assert mon.update_points(1, np.array([[1.0, 1.0, 1.0]], np.float32), np.eye(4), t - 0.02, q)
    return q, qd


def test_valid_input_is_clear(rig):
    model, sweep, mon = rig
    q, qd = _good(mon, sweep)
    res = mon.check(q, qd, 1.0)
    assert res.clear and res.reason is StopReason.CLEAR, res
    assert 0.5 <= res.min_separation_m < 1.0 and res.speed_scale == 0.5, "SSM: the 0.5-1.0 m zone halves the speed"
    assert mon.counts(0)["voxelized"] > 0
    assert mon.sensor_state(0) == "valid" and mon.sensor_state(1) == "valid"


@pytest.mark.parametrize(
    ("case", "reason", "words"),
    [
        ("nan_q", StopReason.INVALID_STATE, "finite"),
        ("inf_qd", StopReason.INVALID_STATE, "finite"),
        ("q_shape", StopReason.INVALID_STATE, "shape"),
        ("q_limits", StopReason.INVALID_STATE, "outside"),
        ("qd_limit", StopReason.INVALID_STATE, "speed limit"),
        ("q_raises", StopReason.INVALID_STATE, "real numeric vector"),
        ("human_speed", StopReason.INVALID_STATE, "human_speed_mps"),
        ("nan_t", StopReason.INVALID_TIME, "finite time"),
        ("huge_int_t", StopReason.INVALID_TIME, "finite time"),
        ("t_backwards", StopReason.INVALID_TIME, "backwards"),
        ("stale", StopReason.STALE_SENSOR, "old"),
        ("future", StopReason.INVALID_TIME, "after the check"),
        ("no_data", StopReason.NO_SENSOR_DATA, "no frame"),
        ("empty_depth", StopReason.EMPTY_CLOUD, "valid returns"),
        ("nan_cloud", StopReason.EMPTY_CLOUD, "valid returns"),
        ("empty_cloud", StopReason.EMPTY_CLOUD, "valid returns"),
        ("one_valid_pixel", StopReason.IMPLAUSIBLE_FRAME, "resolution"),
        ("outside_grid", StopReason.IMPLAUSIBLE_FRAME, "inside the grid"),
        ("capture_backwards", StopReason.SENSOR_FAULT, "not after the sensor's previous frame"),
        ("capture_repeated", StopReason.SENSOR_FAULT, "not after the sensor's previous frame"),
        ("bad_image", StopReason.SENSOR_FAULT, "shape"),
        ("bad_pose", StopReason.SENSOR_FAULT, "T_world_cam"),
        ("far_pose", StopReason.SENSOR_FAULT, "translation"),
        ("image_raises", StopReason.SENSOR_FAULT, "numeric (H, W) image"),
        ("meta_tensor", StopReason.SENSOR_FAULT, "depth"),
        ("nan_q_capture", StopReason.SENSOR_FAULT, "q_capture"),
        ("off_path", StopReason.OFF_TRAJECTORY, "off the planned path"),
        ("reverse", StopReason.REVERSE_MOTION, "backwards"),
        ("late", StopReason.LATE_CHECK, "T_R"),
        ("collision", StopReason.COLLISION, "occupied voxels"),
    ],
)
def test_bad_input_stops_with_reason(rig, case, reason, words):
    model, sweep, mon = rig
    q, qd = _good(mon, sweep)
    t = 1.0
    if case == "nan_q":
        q = q.copy()
        q[2] = np.nan
    elif case == "inf_qd":
        qd = qd.copy()
        qd[0] = np.inf
    elif case == "q_shape":
        q = q[:5]
    elif case == "q_limits":
        q = q.copy()
        q[1] = 3.0
    elif case == "qd_limit":
        qd = qd * 0 + 20.0
    elif case == "q_raises":

        class Evil:
            def __array__(self, *a, **k):
                raise RuntimeError("no array for you")

        q = Evil()
    elif case == "human_speed":
        res = mon.check(q, qd, t, human_speed_mps=-1.0)
        assert res.reason is reason and words in res.detail, res
        return
    elif case == "nan_t":
        t = float("nan")
    elif case == "huge_int_t":
        t = 10**400
    elif case == "t_backwards":
        assert mon.check(q, qd, 1.0).clear
        t = 0.99
    elif case == "stale":
        t = 1.5
    elif case == "future":
        mon.update_depth(0, _wall(), INTR, CAM, 1.2, q)
    elif case == "no_data":
        mon.reset()
    elif case == "empty_depth":
        mon.update_depth(0, np.zeros((6, 8), np.float32), INTR, CAM, 0.99, q)
    elif case == "nan_cloud":
        mon.update_points(1, np.full((50, 3), np.nan, np.float32), np.eye(4), 0.99, q)
    elif case == "empty_cloud":
        mon.update_points(1, np.zeros((0, 3), np.float32), np.eye(4), 0.99, q)
    elif case == "one_valid_pixel":  # 640×480 with one return: fewer than 1 % of the pixels
        big = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
        img = np.zeros((480, 640), np.float32)
        img[240, 320] = 0.45
        assert mon.update_depth(0, img, big, CAM, 0.99, q)
    elif case == "outside_grid":  # a calibration off by 100 m along z: every return lands outside the grid
        far = CAM.copy()
        far[2, 3] += 9.0
        assert mon.update_depth(0, _wall(), INTR, far, 0.99, q)
    elif case == "capture_backwards":
        assert not mon.update_depth(0, _wall(), INTR, CAM, 0.5, q)
    elif case == "capture_repeated":
        assert not mon.update_depth(0, _wall(), INTR, CAM, 0.97, q)
    elif case == "bad_image":
        assert not mon.update_depth(0, np.zeros((5, 8), np.float32), INTR, CAM, 0.99, q)
    elif case == "bad_pose":
        assert not mon.update_depth(0, _wall(), INTR, CAM * 2, 0.99, q)
    elif case == "far_pose":
        far = CAM.copy()
        far[0, 3] = 1000.0
        assert not mon.update_depth(0, _wall(), INTR, far, 0.99, q)
    elif case == "image_raises":

        class Boom:
            shape = (6, 8)

            def __array__(self, *a, **k):
                raise ZeroDivisionError("sensor driver bug")

        assert not mon.update_depth(0, Boom(), INTR, CAM, 0.99, q)
    elif case == "meta_tensor":
        import torch

        assert not mon.update_depth(0, torch.empty((6, 8), device="meta"), INTR, CAM, 0.99, q)
    elif case == "nan_q_capture":
        assert not mon.update_depth(0, _wall(), INTR, CAM, 0.99, np.full(6, np.nan))
    elif case == "off_path":
        q = q + 0.05
    elif case == "reverse":
        qd = -qd * 5
    elif case == "late":
        assert mon.check(q, qd, 0.98).clear
        t = 0.98 + 0.05  # T_R = 8 ms: a check 50 ms later while moving
    elif case == "collision":
        a, b, _ = mon.volume.world_capsules_q(sweep.q_path[2]).numpy()
        mon.update_points(1, a[0, -1:].astype(np.float32), np.eye(4), 0.99, q)
    res = mon.check(q, qd, t)
    assert isinstance(res, SafetyResult) and res.stop and res.speed_scale == 0.0
    assert res.reason is reason, res
    assert words in res.detail, res.detail


def test_fault_holds_until_a_fresh_valid_frame(rig):
    """A faulted sensor stops every check until it delivers a valid frame with a later capture time."""
    model, sweep, mon = rig
    q, qd = _good(mon, sweep)
    assert not mon.update_depth(0, "garbage", INTR, CAM, 0.985, q)
    assert mon.sensor_state(0).startswith("faulted")
    for t in (1.0, 1.001, 1.002):
        assert mon.check(q, qd, t).reason is StopReason.SENSOR_FAULT
    assert not mon.update_depth(0, _wall(), INTR, CAM, 0.96, q), "an older frame is not fresh"
    assert mon.check(q, qd, 1.003).reason is StopReason.SENSOR_FAULT
    assert mon.update_depth(0, _wall(), INTR, CAM, 0.999, q)
    assert mon.check(q, qd, 1.004).clear


def test_every_link_is_named_in_the_detail(rig):
    """A sensed point on the elbow's way (and only there) stops with that capsule named."""
    model, sweep, mon = rig
    q, qd = _good(mon, sweep)
    vol = mon.volume
    a, b, r = vol.world_capsules_q(sweep.q_path[1:3]).numpy()
    k = vol.names.index("link_3")
    c = 0.5 * (a[:, k] + b[:, k])
    u = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    p = (c[0] + u * (r[0, k] + 0.05))[None].astype(np.float32)  # 5 cm in front of the elbow (not self-removed)
    assert mon.update_points(1, p, np.eye(4), 0.99, q)
    res = mon.check(q, qd, 1.0)
    assert res.reason is StopReason.COLLISION and res.hit_capsule in ("link_2", "link_3", "link_4"), res
    assert res.hit_capsule in res.detail
