"""S_v (Eq 5.2, motion-aware, and the ISO variant), the two windows, reverse motion, against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from cfw_learn import load_kr10
from safety_gpu import (
    MonitorConfig,
    RobotVolume,
    SafetyMonitor,
    SeparationParams,
    StopReason,
    TrajectorySweep,
    VoxelGrid,
    lin_path,
    separation_distance,
)

GRID = VoxelGrid((-1.6, -1.6, -0.2), 0.04, (80, 80, 55))


def test_eq52_by_hand():
    p = SeparationParams(separation_m=0.25, reaction_time_s=0.008, stopping_time_s=0.15)
    assert separation_distance(0.5, p) == pytest.approx(0.5 * 0.158 + 0.25, abs=1e-15)  # 0.329 m
    assert separation_distance(0.0, p) == pytest.approx(0.25, abs=1e-15)
    # Motion-aware: the robot keeps accelerating for T_R before braking starts.
    assert separation_distance(0.5, p, accel_mps2=10.0) == pytest.approx((0.5 + 10 * 0.008) * 0.158 + 0.25)
    assert separation_distance(0.5, p, accel_mps2=-10.0) == pytest.approx(0.329), "braking never shortens S_v"
    cap = SeparationParams(0.25, 0.008, 0.15, max_speed_mps=0.52)
    assert separation_distance(0.5, cap, accel_mps2=10.0) == pytest.approx(0.52 * 0.158 + 0.25)
    assert separation_distance(0.6, cap, accel_mps2=10.0) == pytest.approx(0.6 * 0.158 + 0.25), "never below v"
    off = SeparationParams(0.25, 0.008, 0.15, motion_aware=False)
    assert separation_distance(0.5, off, accel_mps2=10.0) == pytest.approx(0.329)
    iso = SeparationParams(0.25, 0.008, 0.15, formula="iso", human_speed_mps=1.6, stop_duration_s=0.3,
                           sensing_time_s=0.0833)  # fmt: skip
    # v_R (T_R + T_B) + v_H (T_R + T_S + T_sense) + S_d = 0.079 + 1.6 · 0.3913 + 0.25
    assert separation_distance(0.5, iso) == pytest.approx(0.079 + 1.6 * 0.3913 + 0.25, abs=1e-12)
    assert separation_distance(0.5, iso, human_speed_mps=2.0) == pytest.approx(0.079 + 2.0 * 0.3913 + 0.25)
    assert SeparationParams(formula="iso", stopping_time_s=0.2).human_term_m == pytest.approx(1.6 * (0.008 + 0.4))
    with pytest.raises(ValueError, match="v_r"):
        separation_distance(float("nan"), p)
    with pytest.raises(ValueError, match="separation.formula"):
        SeparationParams(formula="nope")
    with pytest.raises(ValueError, match="separation.protect"):
        SeparationParams(protect="elbow")


@pytest.fixture(scope="module")
def lin_setup():
    model = load_kr10("drill")
    vol = RobotVolume(model, "cpu")
    path = lin_path(vol, (0.8, 0.45, 0.40), (0.8, -0.45, 0.40), (-0.55, -1.2, 1.6, 0.0, 1.2, 0.0), 0.01)
    return model, vol, TrajectorySweep(GRID, vol, path, tol=0.01)


def _monitor(sweep, **sep):
    sep = {"protect": "tcp", "accel_bound_mps2": 0.0, **sep}
    cfg = MonitorConfig(separation=SeparationParams(**sep), ssm_enabled=False, self_filter=False, max_sensor_age_s=1.0)
    mon = SafetyMonitor(sweep, 1, cfg)
    mon.update_points(0, np.array([[1.5, 1.5, 1.5]], np.float32), None, 0.0)  # one far point: a valid frame
    return mon


def _dqds(sweep, k):
    return (sweep.q_path[k + 1] - sweep.q_path[k]) / (sweep.s[k + 1] - sweep.s[k])


def test_sv_from_a1_rotation_by_hand(lin_setup):
    """Pure A1 rotation: the tcp moves on a circle, v = ω·ρ with ρ its distance from the A1 axis (z)."""
    model, vol, sweep = lin_setup
    k = 30
    q = sweep.q_path[k]
    rho = float(np.hypot(*sweep.ee[k][:2]))
    for omega in (0.0, 0.2, 0.5, 1.0):
        mon = _monitor(sweep, separation_m=0.25, reaction_time_s=0.008, stopping_time_s=0.15)
        res = mon.check(q, np.array([omega, 0, 0, 0, 0, 0.0]), 0.01)
        assert res.clear, res
        np.testing.assert_allclose(res.v_R, omega * rho, rtol=1e-5, atol=1e-7, err_msg="v_R = ω ρ")
        np.testing.assert_allclose(res.S_v, omega * rho * 0.158 + 0.25, rtol=1e-5, atol=1e-6, err_msg="Eq 5.2")
        k0, k_end = res.window
        assert k0 in (k - 1, k)
        s0 = sweep.s[k]
        assert sweep.s[k_end] - s0 >= res.S_v - 1e-6 and sweep.s[k_end - 1] - s0 < res.S_v, "first sample ≥ S_v"
        lo, hi = (sweep.window_host(s0, res.S_v + e, k0) for e in (-1e-6, 1e-6))  # float32 ties at a sample
        assert lo <= k_end <= hi, (lo, k_end, hi)


def test_window_grows_with_speed_and_shrinks_to_sd_at_rest(lin_setup):
    model, vol, sweep = lin_setup
    k = 10
    q = sweep.q_path[k]
    lengths, svs = [], []
    for v in (0.0, 0.1, 0.3, 0.6, 1.0):
        res = _monitor(sweep, separation_m=0.2).check(q, _dqds(sweep, k) * v, 0.01)
        np.testing.assert_allclose(res.v_R, v, rtol=2e-3, atol=1e-6, err_msg="tcp speed along the lin path")
        svs.append(res.S_v)
        lengths.append(sweep.s[res.window[1]] - sweep.s[k])
    assert svs[0] == pytest.approx(0.2, abs=1e-6), "at rest S_v = S_d"
    assert lengths[0] >= 0.2 - 1e-6 and lengths[0] < 0.2 + 0.0101, "at rest the window is S_d long (+ one sample)"
    assert all(b > a for a, b in zip(svs, svs[1:], strict=False)) and all(
        b >= a for a, b in zip(lengths, lengths[1:], strict=False)
    ), (svs, lengths)
    np.testing.assert_allclose(np.array(lengths) - np.array(svs), 0.005, atol=0.0051, err_msg="window ≈ S_v")


def test_robot_window_is_the_braking_envelope(lin_setup):
    """protect="robot": the window ends at the first sample more than v_reach (T_R + T_B) of path ahead."""
    model, vol, sweep = lin_setup
    k = 10
    for v in (0.0, 0.3, 1.0):
        res = _monitor(sweep, protect="robot", separation_m=0.2).check(sweep.q_path[k], _dqds(sweep, k) * v, 0.01)
        s0 = res.path_position_m
        expect = next(i for i in range(k + 1, sweep.n_samples) if sweep.s[i] - s0 > v * 0.158 + 1e-6)
        assert abs(res.window[1] - expect) <= 1 and sweep.s[res.window[1]] - s0 >= v * 0.158 - 1e-5, (res, expect)
        np.testing.assert_allclose(res.v_R, v, rtol=2e-3, atol=1e-6, err_msg="tcp speed along the lin path")
        assert res.margin_m == pytest.approx(0.2, abs=1e-6)
        assert res.S_v == pytest.approx(res.v_R * 0.158 + 0.2, rel=1e-5, abs=1e-6)


def test_motion_aware_sv_from_two_checks(lin_setup):
    """v_reach = v + max(a, 0)·T_R with a measured between checks; the bound on the first check; the cap."""
    model, vol, sweep = lin_setup
    k = 12
    q, dqds = sweep.q_path[k], _dqds(sweep, k)
    T = 0.008 + 0.15
    for v1, v2, dt in ((0.2, 0.3, 0.004), (0.5, 0.5, 0.004), (0.6, 0.4, 0.004), (0.0, 0.05, 0.008)):
        mon = _monitor(sweep, accel_bound_mps2=7.0)
        first = mon.check(q, dqds * v1, 0.01)
        np.testing.assert_allclose(first.S_v, (first.v_R + 7.0 * 0.008) * T + 0.25, rtol=1e-5, atol=1e-6,
                                   err_msg="first check: the acceleration bound")  # fmt: skip
        res = mon.check(q, dqds * v2, 0.01 + dt)
        np.testing.assert_allclose([first.v_R, res.v_R], [v1, v2], rtol=2e-3, atol=1e-6)  # tcp speed on the lin path
        a = max((res.v_R - first.v_R) / dt, 0.0)
        np.testing.assert_allclose(res.accel_mps2, a, rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(res.v_reach, res.v_R + a * 0.008, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(res.S_v, separation_distance(res.v_R, mon.config.separation, a), rtol=1e-5,
                                   atol=1e-5)  # fmt: skip
    capped = _monitor(sweep, accel_bound_mps2=7.0, max_speed_mps=0.21)
    capped.check(q, dqds * 0.2, 0.01)
    res = capped.check(q, dqds * 0.3, 0.014)
    assert res.v_reach == pytest.approx(res.v_R, rel=1e-6), "the cap never lowers v_reach below the current speed"


def test_reverse_motion_stops(lin_setup):
    """Backwards along the path: a fast reversal stops at once, a slow creep once it fell back 1 cm (σ bound)."""
    model, vol, sweep = lin_setup
    k = 20
    dqds = _dqds(sweep, k)
    mon = _monitor(sweep)
    assert mon.check(sweep.q_path[k], dqds * 0.3, 0.01).clear
    res = mon.check(sweep.q_path[k], -dqds * 0.3, 0.014)
    assert res.reason is StopReason.REVERSE_MOTION and "backwards" in res.detail, res
    assert res.path_speed_mps == pytest.approx(-0.3, rel=2e-2)  # projected on the located segment (k or k - 1)
    mon = _monitor(sweep)
    t, reasons, fell = 0.01, [], []
    for i in range(40):  # creep back at 2 mm/s (below reverse_speed_mps) by 2 mm per check
        s = sweep.s[k] - 0.002 * i
        j = int(np.searchsorted(sweep.s, s, side="right") - 1)
        q = sweep.q_path[j] + (s - sweep.s[j]) * _dqds(sweep, j)
        r = mon.check(q, -dqds * 0.002, t)
        reasons.append(r.reason)
        fell.append(sweep.sigma[k] - (sweep.sigma[j] + (s - sweep.s[j]) / (sweep.s[j + 1] - sweep.s[j])
                                      * (sweep.sigma[j + 1] - sweep.sigma[j])))  # fmt: skip
        t += 0.004
    first = next(i for i, r in enumerate(reasons) if r is not StopReason.CLEAR)
    assert reasons[first] is StopReason.REVERSE_MOTION and fell[first] > 0.01 - 1e-4 and fell[first - 1] <= 0.0101


def test_options_fastest_euclidean_iso(lin_setup):
    model, vol, sweep = lin_setup
    k = 20
    q = sweep.q_path[k]
    qd = (sweep.q_path[k + 1] - sweep.q_path[k]) * 40
    ee = _monitor(sweep).check(q, qd, 0.01)
    fast = _monitor(sweep, speed_source="fastest").check(q, qd, 0.01)
    assert fast.v_R >= ee.v_R - 1e-6 and fast.S_v >= ee.S_v - 1e-6
    # On a straight tcp line the thesis' straight-line distance d(p, p_i) equals the path length.
    eu = _monitor(sweep, metric="euclidean").check(q, qd, 0.01)
    assert abs(eu.window[1] - ee.window[1]) <= 1
    iso = _monitor(sweep, formula="iso", sensing_time_s=0.08).check(q, qd, 0.01)
    np.testing.assert_allclose(iso.S_v - ee.S_v, 1.6 * (0.008 + 0.3 + 0.08), rtol=1e-5)
    run = _monitor(sweep, formula="iso", sensing_time_s=0.08).check(q, qd, 0.01, human_speed_mps=2.5)
    np.testing.assert_allclose(run.S_v - ee.S_v, 2.5 * (0.008 + 0.3 + 0.08), rtol=1e-5, err_msg="a running person")
    slow = _monitor(sweep, formula="iso", sensing_time_s=0.08).check(q, qd, 0.01, human_speed_mps=0.0)
    np.testing.assert_allclose(slow.S_v, iso.S_v, rtol=1e-6, err_msg="never below the walking speed")


def test_euclidean_window_is_never_shorter_on_a_curve():
    model = load_kr10("drill")
    vol = RobotVolume(model, "cpu")
    q0 = np.array([-1.0, -1.2, 1.5, 0.0, 1.2, 0.0])
    path = q0 + np.linspace(0, 1, 60)[:, None] * np.array([2.0, 0, 0, 0, 0, 0])  # tcp on a circle arc
    sweep = TrajectorySweep(GRID, vol, path, tol=0.01)
    qd = np.array([0.5, 0, 0, 0, 0, 0.0])
    p = _monitor(sweep, separation_m=0.3).check(path[5], qd, 0.01)
    e = _monitor(sweep, separation_m=0.3, metric="euclidean").check(path[5], qd, 0.01)
    assert e.window[1] >= p.window[1], "a chord is never longer than its arc"
