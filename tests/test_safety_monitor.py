"""The safety cycle never answers 'clear' on bad input: named STOP reasons, and a 10 000-case fuzz."""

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
    cfg = MonitorConfig(max_sensor_age_s=0.2)
    return model, sweep, SafetyMonitor(sweep, 2, cfg)


def _wall():
    return np.full((6, 8), 0.45, np.float32)  # a wall at x = 1.55 m, far from the robot


def _good(mon, sweep, t=1.0):
    mon.reset()
    q = sweep.q_path[1]
    qd = sweep.q_path[2] - sweep.q_path[1]
    assert mon.update_depth(0, _wall(), INTR, CAM, t - 0.01, q)
    assert mon.update_points(1, np.array([[1.0, 1.0, 1.0]], np.float32), np.eye(4), t - 0.02, q)
    return q, qd


def test_valid_input_is_clear(rig):
    model, sweep, mon = rig
    q, qd = _good(mon, sweep)
    res = mon.check(q, qd, 1.0)
    assert res.clear and res.reason is StopReason.CLEAR, res
    assert 0.5 <= res.min_separation_m < 1.0 and res.speed_scale == 0.5, "SSM: the 0.5-1.0 m zone halves the speed"
    assert mon.counts(0)["voxelized"] > 0


@pytest.mark.parametrize(
    ("case", "reason", "words"),
    [
        ("nan_q", StopReason.INVALID_STATE, "finite"),
        ("inf_qd", StopReason.INVALID_STATE, "finite"),
        ("q_shape", StopReason.INVALID_STATE, "shape"),
        ("q_limits", StopReason.INVALID_STATE, "outside"),
        ("qd_limit", StopReason.INVALID_STATE, "speed limit"),
        ("nan_t", StopReason.INVALID_TIME, "finite time"),
        ("stale", StopReason.STALE_SENSOR, "old"),
        ("future", StopReason.INVALID_TIME, "after the check"),
        ("no_data", StopReason.NO_SENSOR_DATA, "no frame"),
        ("empty_depth", StopReason.EMPTY_CLOUD, "valid returns"),
        ("nan_cloud", StopReason.EMPTY_CLOUD, "valid returns"),
        ("empty_cloud", StopReason.EMPTY_CLOUD, "valid returns"),
        ("bad_image", StopReason.SENSOR_FAULT, "shape"),
        ("bad_pose", StopReason.SENSOR_FAULT, "T_world_cam"),
        ("nan_q_capture", StopReason.SENSOR_FAULT, "q_capture"),
        ("off_path", StopReason.OFF_TRAJECTORY, "off the planned path"),
        ("collision", StopReason.COLLISION, "occupied voxels in the window"),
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
    elif case == "nan_t":
        t = float("nan")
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
    elif case == "bad_image":
        assert not mon.update_depth(0, np.zeros((5, 8), np.float32), INTR, CAM, 0.99, q)
    elif case == "bad_pose":
        assert not mon.update_depth(0, _wall(), INTR, CAM * 2, 0.99, q)
    elif case == "nan_q_capture":
        assert not mon.update_depth(0, _wall(), INTR, CAM, 0.99, np.full(6, np.nan))
    elif case == "off_path":
        q = q + 0.05
    elif case == "collision":
        a, b, _ = mon.volume.world_capsules_q(sweep.q_path[3]).numpy()
        mon.update_points(1, a[0, -1:].astype(np.float32), np.eye(4), 0.99, q)
    res = mon.check(q, qd, t)
    assert isinstance(res, SafetyResult) and res.stop and res.speed_scale == 0.0
    assert res.reason is reason, res
    assert words in res.detail, res.detail


def test_robot_outside_the_grid_stops(rig):
    model, sweep, _ = rig
    small = VoxelGrid((-1.6, -1.6, 0.5), 0.1, (32, 32, 15))  # the base (z < 0.5 m) is outside
    sw = TrajectorySweep(small, sweep.volume, sweep.q_path, tol=0.02)
    assert sw.seg_outside.all()
    mon = SafetyMonitor(sw, 1, MonitorConfig(max_sensor_age_s=0.2))
    mon.update_depth(0, _wall(), INTR, CAM, 0.99, sweep.q_path[1])
    res = mon.check(sweep.q_path[1], np.zeros(6), 1.0)
    assert res.stop and res.reason is StopReason.ROBOT_OUTSIDE_GRID, res


def _malformed(rng, good_q, allow_none: bool = True):
    """A random malformed value for q / q̇ (never a valid joint vector; ``None`` is valid for q_capture)."""
    k = int(rng.integers(0, 12))
    if k == 3 and not allow_none:
        k = 4
    if k == 0:
        v = good_q.copy()
        v[rng.integers(0, 6)] = rng.choice([np.nan, np.inf, -np.inf])
        return v
    if k == 1:
        return good_q[: rng.integers(0, 6)]
    if k == 2:
        return np.concatenate([good_q, good_q[:1]])
    if k == 3:
        return None
    if k == 4:
        return "q"
    if k == 5:
        return [1.0, 2.0, "x", 4.0, 5.0, 6.0]
    if k == 6:
        return np.stack([good_q, good_q])
    if k == 7:
        return good_q + rng.choice([-1, 1]) * rng.uniform(8.0, 1e30)
    if k == 8:
        return {"q": 1}
    if k == 9:
        return np.full(6, 1e300) * rng.choice([-1, 1])
    if k == 10:
        return good_q.astype(complex) * 1j
    return np.array([object()] * 6)


def _pick(rng, options):
    return options[int(rng.integers(0, len(options)))]


def test_fuzz_10000_malformed_inputs_never_clear(rig):
    model, sweep, mon = rig
    rng = np.random.default_rng(123)
    counts: dict[str, int] = {}
    q_good, qd_good = _good(mon, sweep)
    n = 10_000
    for i in range(n):
        q, qd, t = q_good, qd_good, 1.0
        kind = int(rng.integers(0, 10))
        refresh = rng.uniform() < 0.05
        if refresh:
            q_good, qd_good = _good(mon, sweep)
        if kind == 0:
            q = _malformed(rng, q_good)
        elif kind == 1:
            qd = _malformed(rng, qd_good)
        elif kind == 2:
            t = _pick(rng, [np.nan, np.inf, -np.inf, None, "1.0", 1.0 + rng.uniform(0.25, 1e9), True, [1.0]])
        elif kind == 3:  # a malformed depth frame
            img = rng.choice(["shape", "dtype", "none", "str", "3d"])
            bad = {"shape": np.zeros((6, 9), np.float32), "dtype": np.zeros((6, 8), np.int64), "none": None,
                   "str": "depth", "3d": np.zeros((6, 8, 1), np.float32)}[img]  # fmt: skip
            mon.update_depth(0, bad, INTR, CAM, 0.99, q_good)
        elif kind == 4:  # a malformed pose or intrinsics
            pose = rng.choice(["scaled", "nan", "shape", "mirror"])
            bad = {"scaled": CAM * 1.5, "nan": CAM * np.nan, "shape": CAM[:3], "mirror": CAM @ np.diag([1, 1, -1, 1])}
            mon.update_depth(0, _wall(), INTR if rng.uniform() < 0.8 else "intr", bad[pose], 0.99, q_good)
        elif kind == 5:  # a malformed cloud
            choice = int(rng.integers(0, 4))
            pts = [np.full((10, 3), np.nan), np.zeros((0, 3)), np.zeros((7, 4)), "pts"][choice]
            mon.update_points(1, pts, np.eye(4), 0.99, q_good)
        elif kind == 6:  # a stale or future timestamp, or a bad capture time
            tc = _pick(rng, [0.0, 1.5, np.nan, np.inf, None, "t"])
            mon.update_points(1, np.array([[1.0, 1.0, 1.0]], np.float32), np.eye(4), tc, q_good)
        elif kind == 7:  # capture-time joint vector malformed
            mon.update_points(
                1, np.array([[1.0, 1.0, 1.0]], np.float32), np.eye(4), 0.99, _malformed(rng, q_good, False)
            )
        elif kind == 8:  # an unknown sensor index is rejected; the sensors themselves then go stale
            mon.update_points(int(rng.choice([-1, 2, 99])), np.zeros((1, 3), np.float32), np.eye(4), 0.99, q_good)
            t = 1.3
        else:  # all returns missing (covered lens)
            mon.update_depth(0, np.zeros((6, 8), np.float32), INTR, CAM, 0.99, q_good)
        res = mon.check(q, qd, t)
        assert isinstance(res, SafetyResult) and res.stop, (i, kind, res)
        assert res.reason is not StopReason.CLEAR
        counts[res.reason.value] = counts.get(res.reason.value, 0) + 1
        if kind in (3, 4, 5, 6, 7, 9) and (i % 7 == 0 or res.reason is not StopReason.INTERNAL_ERROR):
            q_good, qd_good = _good(mon, sweep)  # recover: a good frame clears the fault
    assert sum(counts.values()) == n
    assert counts.get(StopReason.INTERNAL_ERROR.value, 0) == 0, counts
    for r in ("invalid_state", "invalid_time", "sensor_fault", "empty_cloud", "stale_sensor"):
        assert counts.get(r, 0) > 100, counts
    res = mon.check(*_good(mon, sweep), 1.0)
    assert res.clear, "after the fuzz a valid cycle is clear again"
