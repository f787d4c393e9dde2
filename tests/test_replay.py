"""Time-optimal replay (TOPP-RA via toppra): closed-form bang-bang durations, limits, waypoint passing,
and the time-optimality signature (a limit is active almost everywhere)."""

from __future__ import annotations

import numpy as np
import pytest

import controllers as ctl


@pytest.mark.parametrize("L, v, a", [(1.0, 0.5, 1.0), (0.2, 0.5, 1.0), (0.05, 0.25, 2.0)])
def test_straight_line_duration_equals_the_bang_bang_closed_form(L, v, a):
    r = ctl.time_optimal_replay(np.array([0.0, L]), v, a)
    exact = L / v + v / a if L >= v * v / a else 2 * np.sqrt(L / a)  # trapezoid / triangle profile
    np.testing.assert_allclose(r.duration, exact, rtol=1e-3, err_msg=f"L={L}, v={v}, a={a}")


def test_task_space_replay_respects_limits_and_passes_the_waypoints():
    way = np.array([[0, 0, 0], [0.1, 0.05, 0], [0.2, 0.0, 0.05], [0.25, 0.1, 0.1], [0.3, 0.12, 0.05]])
    v, a = np.array([0.1, 0.1, 0.08]), np.array([0.5, 0.5, 0.4])
    r = ctl.time_optimal_replay(way, v, a, dt=0.004)
    assert np.all(np.abs(r.qd) <= v * (1 + 1e-9)), f"velocity ratio {np.max(np.abs(r.qd) / v)}"
    assert np.all(np.abs(r.qdd) <= a * (1 + 1e-9)), f"acceleration ratio {np.max(np.abs(r.qdd) / a)}"
    np.testing.assert_allclose(r.q[0], way[0], atol=1e-12, err_msg="start")
    np.testing.assert_allclose(r.q[-1], way[-1], atol=1e-9, err_msg="end")
    np.testing.assert_allclose(r.qd[[0, -1]], 0.0, atol=1e-9, err_msg="starts and ends at rest")
    np.testing.assert_allclose(r.path(r.waypoint_times), way, atol=1e-9, err_msg="waypoints passed at waypoint_times")
    assert np.all(np.diff(r.waypoint_times) > 0)
    # every waypoint is within one sample's travel of the sampled trajectory
    d = np.min(np.linalg.norm(r.q[None] - way[:, None], axis=-1), 1)
    assert np.all(d <= np.linalg.norm(v) * 0.004), f"distance of waypoints to the samples {d}"
    # time-optimal: on almost all samples a velocity or an acceleration limit is active
    active = np.maximum(np.max(np.abs(r.qd) / v, 1), np.max(np.abs(r.qdd) / a, 1)) >= 0.99
    assert active.mean() >= 0.9, f"only {100 * active.mean():.1f} % of samples at a limit"
    # time-scaling law of the optimum: with v/2 and a/4 the traversal takes exactly twice as long
    slow = ctl.time_optimal_replay(way, v / 2, a / 4)
    np.testing.assert_allclose(slow.duration, 2 * r.duration, rtol=1e-2, err_msg="time scaling law T(v/2, a/4) = 2 T")


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="waypoints"):
        ctl.time_optimal_replay(np.zeros((1, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match="v_max"):
        ctl.time_optimal_replay(np.eye(3), [1.0, -1.0, 1.0], 1.0)
    with pytest.raises(ValueError, match="differ"):
        ctl.time_optimal_replay(np.array([[0.0], [0.0], [1.0]]), 1.0, 1.0)
