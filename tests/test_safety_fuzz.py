"""Property-based fuzz (hypothesis) of the public safety API.

1. **The monitor's state machine** (≥ 100 000 cases: one case = one ``update_depth`` / ``update_points`` /
   ``check`` / ``reset`` call): sequences of calls whose every argument is drawn from pools of valid and
   malformed values (torch "meta" tensors, objects whose array conversion raises, integers ≥ 1e309, NumPy
   scalars, wrong shapes and dtypes, time going backwards, stale, future and repeated capture times, …). An
   independent oracle (the specification, restated here) tracks each sensor's state and predicts every answer:
   no call raises; an update is accepted exactly when every argument is valid and its capture time is after
   the sensor's previous accepted frame; a check answers exactly the predicted reason — never ``CLEAR`` while a
   sensor is missing, faulted, stale, from the future or implausible, the clock went backwards or the state is
   invalid, until fresh valid frames arrive.
2. **Constructors and free functions**: random arguments either construct/return or raise ``ValueError`` /
   ``TypeError`` — nothing else.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import safety_gpu as sg  # noqa: E402
from cfw_learn import load_kr10  # noqa: E402

GRID = sg.VoxelGrid((-1.6, -1.6, -0.2), 0.1, (32, 32, 22))
INTR = sg.Intrinsics(20, 16, 15.0, 15.0, 9.5, 7.5)  # 320 px: 1 % = 4 valid returns needed
CAM = np.array([[0, 0, -1, 2.0], [1, 0, 0, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]], float)  # at x=2 m, looking at -x
AGE = 0.2
N_CASES = 100_000


class _Evil:
    """An object whose array conversion raises (a sensor driver bug)."""

    shape = (16, 20)

    def __array__(self, *a, **k):
        raise RuntimeError("driver bug")


class _EvilDetach:
    def detach(self):
        raise OSError("device lost")


def _frames(q_cap: np.ndarray, tool_ahead: np.ndarray):
    """Valid frames with the verdict the device part must give (``None`` = clear), by construction."""
    wall = np.full((16, 20), 0.45, np.float32)  # x = 1.55 m: in the grid, far from the robot
    two = np.zeros((16, 20), np.float32)
    two[3, 4] = two[8, 9] = 0.45
    far = CAM.copy()
    far[2, 3] += 9.0  # every return lands above the grid
    depth = [  # (image, pose, depth_scale, verdict)
        (wall, CAM, 1.0, None),
        (np.full((16, 20), 450, np.uint16), CAM, np.float32(0.001), None),
        (torch.from_numpy(wall.copy()), CAM, 1, None),
        (wall.astype(np.float16), CAM.tolist(), np.float64(1.0), None),
        (np.zeros((16, 20), np.float32), CAM, 1.0, sg.StopReason.EMPTY_CLOUD),
        (np.full((16, 20), np.nan, np.float32), CAM, 1.0, sg.StopReason.EMPTY_CLOUD),
        (two, CAM, 1.0, sg.StopReason.IMPLAUSIBLE_FRAME),
        (wall, far, 1.0, sg.StopReason.IMPLAUSIBLE_FRAME),
    ]
    points = [  # (points, pose, verdict)
        (np.array([[1.0, 1.0, 1.0]], np.float32), np.eye(4), None),
        (torch.tensor([[1.0, 1.0, 1.0], [1.2, 1.0, 1.0]]), None, None),
        (tool_ahead[None].astype(np.float32), np.eye(4), sg.StopReason.COLLISION),
        (np.full((10, 3), np.nan), np.eye(4), sg.StopReason.EMPTY_CLOUD),
        (np.zeros((0, 3), np.float32), np.eye(4), sg.StopReason.EMPTY_CLOUD),
        (np.array([[1.0, 1.0, 100.0]]), np.eye(4), sg.StopReason.IMPLAUSIBLE_FRAME),
    ]
    return depth, points


_BAD_IMAGES = [None, "depth", np.zeros((16, 21), np.float32), np.zeros((16, 20, 1), np.float32),
               np.zeros((16, 20), np.int64), np.zeros((16, 20), complex), np.array([[object()] * 20] * 16),
               _Evil(), _EvilDetach(), torch.empty((16, 20), device="meta"), [[0.45] * 20] * 15, True, 3.0]  # fmt: skip
_BAD_POINTS = [None, "pts", np.zeros((7, 4)), np.zeros(3), np.array([["a", "b", "c"]]), _Evil(), _EvilDetach(),
               torch.empty((5, 3), device="meta"), [[1, 2]], np.zeros((2, 3), complex), 5]  # fmt: skip
_BAD_POSES = [CAM * 1.5, CAM * np.nan, CAM[:3], CAM @ np.diag([1, 1, -1, 1]), "pose", None, _Evil(),
              np.array([[10**400] * 4] * 4, dtype=object), np.eye(4) + np.eye(4, k=3) * 800.0,
              torch.empty((4, 4), device="meta")]  # fmt: skip
_BAD_INTR = ["intr", None, sg.Intrinsics(8, 6, 6.0, 6.0, 3.5, 2.5), (20, 16, 15.0, 15.0, 9.5, 7.5)]
_BAD_SCALARS = [float("nan"), float("inf"), -1.0, "1", None, True, 10**400, 1j, [1.0], _Evil()]
_BAD_TIMES = [float("nan"), float("inf"), -float("inf"), None, "1.0", True, 10**400, 1j, [1.0], _Evil(),
              np.array([1.0, 2.0])]  # fmt: skip
_BAD_SENSORS = [-1, 2, 99, 1.0, "0", True, None, np.float32(0)]


def _bad_vectors(q: np.ndarray) -> list:
    out = [q[:5], np.concatenate([q, q[:1]]), None, "q", [1.0, 2.0, "x", 4.0, 5.0, 6.0], np.stack([q, q]),
           q + 8.0, {"q": 1}, np.full(6, 1e300), q.astype(complex) * 1j, np.array([object()] * 6), _Evil(),
           _EvilDetach(), torch.empty(6, device="meta"), np.array([10**400] * 6, dtype=object), q > 0]  # fmt: skip
    for j in (0, 3):
        for v in (np.nan, np.inf):
            x = q.copy()
            x[j] = v
            out.append(x)
    return out


class Oracle:
    """The specification of the sensor state machine and the check's host part, restated independently."""

    def __init__(self, n_sensors: int):
        self.n = n_sensors
        self.reset()

    def reset(self) -> None:
        self.state = ["missing"] * self.n  # "missing" | "valid" | "faulted"
        self.t_frame = [None] * self.n
        self.t_accepted = [None] * self.n
        self.verdict = [None] * self.n
        self.t_check = None
        self.have_q = False

    def update(self, sensor, valid_args: bool, t, verdict) -> bool:
        if not (isinstance(sensor, int | np.integer) and not isinstance(sensor, bool) and 0 <= sensor < self.n):
            return False
        s = int(sensor)
        prev = self.t_accepted[s]
        ok = valid_args and t is not None and (prev is None or t > prev)
        if ok:
            self.state[s], self.t_frame[s], self.t_accepted[s], self.verdict[s] = "valid", t, t, verdict
        else:
            self.state[s] = "faulted"
        return ok

    def check(self, t, state_ok: bool) -> sg.StopReason:
        R = sg.StopReason
        if t is None:
            return R.INVALID_TIME
        if self.t_check is not None and t < self.t_check:
            return R.INVALID_TIME
        self.t_check = t
        if not state_ok:
            return R.INVALID_STATE
        self.have_q = True
        for s in range(self.n):
            if self.state[s] == "faulted":
                return R.SENSOR_FAULT
            if self.state[s] == "missing":
                return R.NO_SENSOR_DATA
            if self.t_frame[s] > t + 1e-6:
                return R.INVALID_TIME
            if t - self.t_frame[s] > AGE:
                return R.STALE_SENSOR
        frame_stops = [v for v in self.verdict if v in (R.EMPTY_CLOUD, R.IMPLAUSIBLE_FRAME)]
        if frame_stops:
            return frame_stops[0]
        return R.COLLISION if R.COLLISION in self.verdict else R.CLEAR


@pytest.fixture(scope="module")
def rig():
    model = load_kr10("drill")
    vol = sg.RobotVolume(model, "cpu")
    q0 = np.array([-0.4, -1.2, 1.5, 0.0, 1.2, 0.0])
    path = q0 + np.linspace(0, 1, 6)[:, None] * np.array([0.4, 0, 0, 0, 0, 0])
    sweep = sg.TrajectorySweep(GRID, vol, path, tol=0.02)
    # Two monitors: with self-removal (q_capture is validated and used) and without (q_capture is ignored; no
    # forward kinematics per frame, so most cases run there).
    mons = [sg.SafetyMonitor(sweep, 2, sg.MonitorConfig(max_sensor_age_s=AGE, self_filter=f)) for f in (True, False)]
    q = path[1]
    a, b, _ = vol.world_capsules_q(path[3]).numpy()
    tool_ahead = b[0, vol.names.index("tool")]  # the tool's tip two samples ahead: in the S_d margin
    return mons, q, _frames(q, tool_ahead)


class Tape:
    """Choices read from one hypothesis-drawn byte string (one draw per example keeps a case ≪ 1 ms; hypothesis
    still shrinks the bytes)."""

    def __init__(self, raw: bytes):
        self.raw, self.i = raw, 0

    def int(self, n: int) -> int:
        """A choice in ``[0, n)``."""
        b = self.raw[self.i % len(self.raw)] if self.raw else 0
        self.i += 1
        return b % n

    def pick(self, pool: list):
        return pool[self.int(len(pool))]


def test_fuzz_monitor_state_machine(rig):
    mons, q_good, (depth_frames, point_frames) = rig
    bad_q = _bad_vectors(q_good)
    good_q = [q_good, q_good.astype(np.float32), torch.tensor(q_good), list(q_good)]
    good_qd = [np.zeros(6), np.zeros(6, np.float32), torch.zeros(6), [0] * 6]
    counter = {"cases": 0, "reasons": {}, "accepted": 0, "examples": 0}

    ops = ("depth", "depth", "points", "points", "check", "check", "check", "check", "tick", "tick") * 3 + ("reset",)

    @settings(
        max_examples=2200, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(st.binary(min_size=720, max_size=720))
    def run(raw):
        data = Tape(raw)
        self_filter = counter["examples"] % 4 == 0
        mon = mons[0 if self_filter else 1]
        counter["examples"] += 1
        mon.reset()
        oracle = Oracle(2)
        clock = 10.0
        for _ in range(len(raw) // 12):
            op = data.pick(ops)
            counter["cases"] += op != "tick"
            if op == "tick":
                clock += data.pick([0.0, 0.001, 0.01, 0.05, 0.15, 0.3, 1.0])
                continue
            if op == "reset":
                mon.reset()
                oracle.reset()
                continue
            lag = data.pick([0.001, 0.01, 0.05, 0.19, 0.25, -0.1, 0.0])
            if data.int(10) == 0:  # a malformed time
                t, t_val = data.pick(_BAD_TIMES), None
            else:
                t_val = clock - (lag if op != "check" else 0.0)
                t = data.pick([t_val, np.float64(t_val)])
            if op == "check":
                valid = data.int(6) > 0
                q = data.pick(good_q) if valid else data.pick(bad_q)
                qd = data.pick(good_qd) if valid or data.int(2) == 1 else data.pick(bad_q)
                state_ok = valid and any(qd is g for g in good_qd)
                hs = None
                if data.int(8) == 0:
                    hs = data.pick([1.0, np.float32(2.0), -1.0, float("nan"), "fast", 10**400, 25.0])
                    state_ok = state_ok and isinstance(hs, float | np.floating) and 0 <= float(hs) <= 20
                res = mon.check(q, qd, t, human_speed_mps=hs)
                expect = oracle.check(t_val, state_ok)
                assert isinstance(res, sg.SafetyResult), res
                assert res.reason is expect, (expect, res, oracle.state, oracle.t_frame, t_val)
                assert res.stop == (expect is not sg.StopReason.CLEAR) and (res.speed_scale == 0.0) == res.stop
                counter["reasons"][res.reason.value] = counter["reasons"].get(res.reason.value, 0) + 1
                continue
            sensor_ok = data.int(12) > 0
            sensor = (0 if op == "depth" else 1) if sensor_ok else data.pick(_BAD_SENSORS)
            if sensor_ok:
                sensor = data.pick([sensor, np.int64(sensor)])
            q_cap = None if data.int(4) == 0 else q_good
            corrupt = data.int(3) == 0  # one argument replaced by a malformed value
            which = data.int(6) if corrupt else -1
            if which == 5:
                q_cap = data.pick(bad_q)
            if op == "depth":
                img, pose, scale, verdict = data.pick(depth_frames)
                intr, rng_lo, rng_hi = INTR, 0.05, 10.0
                if which == 0:
                    img = data.pick(_BAD_IMAGES)
                elif which == 1:
                    pose = data.pick(_BAD_POSES)
                elif which == 2:
                    intr = data.pick(_BAD_INTR)
                elif which == 3:
                    scale = data.pick(_BAD_SCALARS + [0.0])
                elif which == 4:
                    rng_lo, rng_hi = data.pick([(5.0, 1.0), (float("nan"), 10.0), (0.05, "10"), (-1.0, 10.0)])
                ok = mon.update_depth(sensor, img, intr, pose, t, q_cap, depth_scale=scale, min_range=rng_lo,
                                      max_range=rng_hi)  # fmt: skip
            else:
                pts, pose, verdict = data.pick(point_frames)
                if which in (0, 2, 3):
                    pts = data.pick(_BAD_POINTS)
                elif which in (1, 4):
                    pose = data.pick([p for p in _BAD_POSES if p is not None])
                ok = mon.update_points(sensor, pts, pose, t, q_cap)
            ok_cap = q_cap is q_good or (q_cap is None and oracle.have_q) or not self_filter
            valid_args = t_val is not None and not (0 <= which <= 4) and ok_cap
            expect = oracle.update(sensor, valid_args, t_val, verdict)
            assert ok is expect, (op, sensor, valid_args, t_val, oracle.t_accepted, mon.sensor_state(0),
                                  mon.sensor_state(1))  # fmt: skip
            counter["accepted"] += int(ok)

    run()
    n = counter["cases"]
    assert n >= N_CASES, f"only {n} cases"
    reasons = counter["reasons"]
    for r in sg.StopReason:
        if r not in (
            sg.StopReason.OFF_TRAJECTORY,
            sg.StopReason.ROBOT_OUTSIDE_GRID,
            sg.StopReason.REVERSE_MOTION,
            sg.StopReason.LATE_CHECK,
            sg.StopReason.SEPARATION,
            sg.StopReason.INTERNAL_ERROR,
        ):
            assert reasons.get(r.value, 0) > 50, (r, reasons)
    assert sg.StopReason.INTERNAL_ERROR.value not in reasons, reasons
    assert counter["accepted"] > 2000, counter


_NUM = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-(10**400), 10**400),
                 st.sampled_from([None, "1", True, np.float32(0.5), np.int64(3), 1j, [1.0]]))  # fmt: skip


@settings(max_examples=3000, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(
    st.sampled_from(["grid", "intr", "sep", "zones", "box", "pose", "sdist", "mcfg", "timing", "cbd"]),
    st.lists(_NUM, min_size=1, max_size=8),
)
def test_fuzz_constructors_raise_only_value_or_type_errors(kind, xs):
    x = (xs * 8)[:8]
    try:
        if kind == "grid":
            sg.VoxelGrid(tuple(x[:3]), x[3], (x[4], x[5], x[6]))
        elif kind == "intr":
            sg.Intrinsics(x[0], x[1], x[2], x[3], x[4], x[5])
        elif kind == "sep":
            sg.SeparationParams(x[0], x[1], x[2], accel_bound_mps2=x[3], max_speed_mps=x[4])
        elif kind == "zones":
            sg.SSMZones(tuple(x[:2]), tuple(x[2:4]))
        elif kind == "box":
            sg.Box(tuple(x[:3]), tuple(x[3:6]))
        elif kind == "pose":
            T = np.eye(4, dtype=object)
            T[0, 3], T[1, 1], T[2, 3] = x[0], x[1], x[2]
            sg.check_pose(T)
        elif kind == "sdist":
            sg.separation_distance(x[0], sg.SeparationParams(), accel_mps2=x[1], human_speed_mps=x[2])
        elif kind == "mcfg":
            sg.MonitorConfig(max_sensor_age_s=x[0], min_valid_fraction=x[1], reverse_speed_mps=x[2])
        elif kind == "timing":
            sg.CellTiming(detect_cycle_s=(x[0], x[1]), robot_reaction_s=(x[2], x[3]), brake_spread=x[4]).validate()
        else:
            sg.capsule_box_distance([x[:3]], [x[3:6]], [x[6]], [[0, 0, 0]], [[x[7], 1, 1]])
    except (ValueError, TypeError):
        pass
    else:
        for v in x:
            if isinstance(v, float) and not math.isfinite(v) and kind in ("grid", "intr", "box", "cbd"):
                pytest.fail(f"{kind} accepted a non-finite value {x}")
