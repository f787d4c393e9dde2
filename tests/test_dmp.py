"""DMP (Eq 4.21–4.23) against its analytic properties: reproduction, goal modulation (the goal-shift
transient solved independently), time scaling (an independent ODE solve in physical time), batching, and
the drilling parameters K = 10 000, D = 400, N_b = 4 on a peck-drilling demonstration."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate

import controllers as ctl


def _demo_1d(n: int = 1001, T: float = 2.0):
    t = np.linspace(0.0, T, n)
    x = t / T
    y = 0.3 * (10 * x**3 - 15 * x**4 + 6 * x**5) + 0.05 * np.sin(np.pi * x) ** 2 * np.sin(3 * t)
    return t, y


def _demo_3d(n: int = 801, T: float = 3.0):
    t = np.linspace(0.0, T, n)
    x = t / T
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    bump = np.sin(np.pi * x) ** 2
    return t, np.stack([0.4 * mj, -0.2 * mj + 0.05 * bump, 0.1 * bump * np.cos(4 * x)], 1)


def _rms_over_range(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.ptp(b))


def test_rollout_reproduces_the_demonstration_1d_and_nd():
    t, y = _demo_1d()
    m = ctl.fit_dmp(t, y)
    r = ctl.dmp_rollout(m, n_samples=t.size)
    np.testing.assert_allclose(r.t[0], t, rtol=1e-12, err_msg="rollout time grid")
    assert _rms_over_range(r.y[0, :, 0], y) < 0.01, f"1-D RMS/range {_rms_over_range(r.y[0, :, 0], y):.2e}"
    t3, y3 = _demo_3d()
    m3 = ctl.fit_dmp(t3, y3)
    assert m3.n_dims == 3 and m3.weights.shape == (3, 30)
    r3 = ctl.dmp_rollout(m3, n_samples=t3.size)
    for d in range(3):
        e = _rms_over_range(r3.y[0, :, d], y3[:, d])
        assert e < 0.01, f"N-D dim {d}: RMS/range {e:.2e}"


def test_weights_are_the_least_squares_solution():
    t, y = _demo_1d()
    m = ctl.fit_dmp(t, y, n_basis=12, ridge=0.0)
    tau = t[-1]
    yd = np.gradient(y, t, edge_order=2)
    ydd = np.gradient(yd, t, edge_order=2)
    s = np.exp(-m.alpha * t / tau)
    f_target = (tau**2 * ydd + m.damping * tau * yd) / m.stiffness - (y[-1] - y) + (y[-1] - y[0]) * s
    psi = np.exp(-m.widths * (s[:, None] - m.centers) ** 2)
    X = s[:, None] * psi / psi.sum(1, keepdims=True)
    ref = np.linalg.lstsq(X, f_target, rcond=None)[0]
    np.testing.assert_allclose(
        m.weights[0], ref, rtol=1e-6, atol=1e-9, err_msg="Θ vs numpy lstsq on J = Σ(f_target - f)²"
    )


def test_changed_goal_is_reached_and_the_shape_kept():
    t, y = _demo_1d()
    m = ctl.fit_dmp(t, y)
    g0, g1 = y[-1], 1.25 * y[-1]
    base = ctl.dmp_rollout(m, n_samples=t.size)
    r = ctl.dmp_rollout(m, goal=[g1], n_samples=t.size)
    assert abs(r.y[0, -1, 0] - g1) / abs(g1) < 0.005, f"goal error {abs(r.y[0, -1, 0] - g1) / abs(g1):.2e} at t = τ"
    # shape: d' - d is the goal-shift transient τ² ë + D τ ė + K e = K (g' - g)(1 - s), solved independently
    tau, K, D, a = m.tau, m.stiffness, m.damping, m.alpha

    def rhs(tt, z):
        e, ed = z
        return [ed, (K * (g1 - g0) * (1 - np.exp(-a * tt / tau)) - D * tau * ed - K * e) / tau**2]

    ref = scipy.integrate.solve_ivp(rhs, (0, t[-1]), [0.0, 0.0], t_eval=t, method="Radau", rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(
        r.y[0, :, 0] - base.y[0, :, 0], ref.y[0], atol=1e-6 * np.ptp(y), err_msg="goal-shift transient"
    )


def test_doubled_duration_is_the_same_path_at_half_speed():
    t, y = _demo_1d()
    m = ctl.fit_dmp(t, y)
    r = ctl.dmp_rollout(m, tau=[m.tau, 2 * m.tau], n_samples=t.size)
    np.testing.assert_allclose(r.t[1], 2 * r.t[0], rtol=1e-12, err_msg="time axis doubles")
    np.testing.assert_allclose(r.y[1], r.y[0], atol=1e-9 * np.ptp(y), err_msg="same path")
    np.testing.assert_allclose(r.yd[1], 0.5 * r.yd[0], atol=1e-9 * np.ptp(y) / m.tau, err_msg="half speed")
    # independent integration of Eq 4.21-4.23 in physical time with τ' = 2τ
    tau2, K, D, a = 2 * m.tau, m.stiffness, m.damping, m.alpha
    d0, g = y[0], y[-1]

    def rhs(tt, z):
        d, v, s = z
        f = ctl.dmp_forcing(m, np.array(s))[0]
        return [v / tau2, (K * (g - d) - D * v - K * (g - d0) * s + K * f) / tau2, -a * s / tau2]

    ref = scipy.integrate.solve_ivp(
        rhs, (0, 2 * t[-1]), [d0, 0.0, 1.0], t_eval=r.t[1], method="DOP853", rtol=1e-11, atol=1e-13
    )
    np.testing.assert_allclose(r.y[1, :, 0], ref.y[0], atol=1e-6 * np.ptp(y), err_msg="rollout vs solve_ivp at τ' = 2τ")
    np.testing.assert_allclose(r.s[1], ref.y[2], rtol=1e-8, atol=1e-12, err_msg="canonical system")


def test_batched_rollout_equals_single_rollouts():
    t3, y3 = _demo_3d()
    m = ctl.fit_dmp(t3, y3, n_basis=20)
    goals = np.array([[0.4, -0.2, 0.0], [0.5, -0.1, 0.05], [0.3, -0.3, -0.05]])
    taus = np.array([3.0, 4.5, 2.0])
    rb = ctl.dmp_rollout(m, goal=goals, tau=taus, n_samples=300)
    assert rb.y.shape == (3, 300, 3)
    for b in range(3):
        r1 = ctl.dmp_rollout(m, goal=goals[b], tau=taus[b], n_samples=300)
        np.testing.assert_allclose(rb.y[b], r1.y[0], rtol=0, atol=1e-14, err_msg=f"batch element {b}")
        np.testing.assert_allclose(rb.t[b], r1.t[0], rtol=1e-14, err_msg=f"time grid {b}")


def test_drilling_dmp_K10000_D400_Nb4_on_peck_drilling():
    t, d = ctl.peck_drilling_demo(depths=(0.005, 0.010, 0.015), retract=0.002, duration=8.0)
    m = ctl.fit_dmp(t, d, n_basis=4, stiffness=10_000.0, damping=400.0)
    assert (m.n_basis, m.stiffness, m.damping) == (4, 10_000.0, 400.0)
    own = ctl.dmp_rollout(m, n_samples=t.size)
    rms = _rms_over_range(own.y[0, :, 0], d)
    assert rms < 0.10, f"4 basis functions track the peck demo to {100 * rms:.1f} % RMS of its range"
    targets = np.array([0.010, 0.015, 0.020])  # 5 mm depth steps as in §6.2
    r = ctl.dmp_rollout(m, goal=targets[:, None], n_samples=3001, t_end=1.5)
    final = r.y[:, -1, 0]
    np.testing.assert_allclose(final, targets, rtol=0.005, err_msg="each target depth is reached")
    # settled: the final feed is below 0.1 mm/s (6 mm/min, vs drilling feeds of ~300 mm/min)
    assert np.all(np.isfinite(r.y)) and np.all(np.abs(r.yd[:, -1, 0]) < 1e-4), f"final feed {r.yd[:, -1, 0]} m/s"
    assert np.all(r.y[:, :, 0].max(1) < 1.05 * targets), "no deep overshoot past the target depth"


def test_bad_inputs_raise():
    t, y = _demo_1d(50)
    with pytest.raises(ValueError, match="increase"):
        ctl.fit_dmp(t[::-1], y)
    with pytest.raises(ValueError, match="n_basis"):
        ctl.fit_dmp(t, y, n_basis=0)
    with pytest.raises(ValueError, match="stiffness"):
        ctl.fit_dmp(t, y, stiffness=-1.0)
    m = ctl.fit_dmp(t, y, n_basis=5)
    with pytest.raises(ValueError, match="tau"):
        ctl.dmp_rollout(m, tau=[-1.0])
    with pytest.raises(ValueError, match="goal"):
        ctl.dmp_rollout(ctl.fit_dmp(*_demo_3d(100), n_basis=5), goal=[1.0, 2.0])
    with pytest.raises(ValueError, match="depths"):
        ctl.peck_drilling_demo(depths=(0.01, 0.005))
