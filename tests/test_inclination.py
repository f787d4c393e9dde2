"""Knife-inclination control (Eq 6.15–6.18) against independent references.

The PI design is checked by integrating the closed loop with scipy's ODE solver; the 100 Hz PI by running the
controller against a plant discretized here with a matrix exponential; the Kalman upsampler against a
matrix-form NumPy Kalman filter and the steady-state DARE/Lyapunov variance; the geometry against
Rodrigues rotations written here; the identification against known systems simulated with ``solve_ivp``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.signal
import torch
from scipy.spatial.transform import Rotation

import controllers as ctl
from train.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

EQ618 = (1.63, 0.0043, 0.1036)


def _metrics(t, y, band):
    """Overshoot over 1 and the last time |y - 1| > band (the first sample after it on a grid)."""
    out = np.nonzero(np.abs(y - 1.0) > band)[0]
    return float(y.max() - 1.0), float(t[min(out[-1] + 1, t.size - 1)])


def _rodrigues(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis, axis=-1, keepdims=True)
    K = np.zeros((*a.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


# ------------------------------------------------------------------------------------------ PI design
@pytest.fixture(scope="module")
def design():
    return ctl.design_inclination_pi(T=0.01)


def _ode_step(plant, kp, ki, t):
    """Closed-loop unit step of PI + plant by scipy's ODE solver: x = [y, ẏ, ∫e], a2 ÿ + a1 ẏ + y = K u."""
    K, a2, a1 = plant

    def rhs(_, x):
        e = 1.0 - x[0]
        return [x[1], (K * (kp * e + ki * x[2]) - a1 * x[1] - x[0]) / a2, e]

    sol = scipy.integrate.solve_ivp(rhs, (0, t[-1]), [0.0, 0.0, 0.0], rtol=1e-11, atol=1e-13, method="DOP853",
                                    dense_output=True)  # fmt: skip
    return sol.sol(t)[0]


def test_design_reproduces_7pct_455ms_in_an_independent_ode_simulation(design):
    K, a2, a1 = EQ618
    t = np.arange(0.0, 3.0, 1e-5)
    y = _ode_step(EQ618, design.kp, design.ki, t)
    os_, ts = _metrics(t, y, 0.02)
    assert abs(os_ - 0.07) <= 0.005, f"overshoot {100 * os_:.3f} % vs the thesis's 7.0 ± 0.5 %"
    assert abs(ts - 0.455) <= 0.010, f"2 % settling {1e3 * ts:.1f} ms vs the thesis's 455 ± 10 ms"
    np.testing.assert_allclose(design.overshoot, os_, atol=2e-6, err_msg="reported overshoot vs the ODE")
    np.testing.assert_allclose(design.settling_time, ts, atol=2e-5, err_msg="reported settling vs the ODE")
    # the poles are those of the characteristic polynomial, with the placed pair and the fixed pole sum
    p = np.sort_complex(np.roots([a2, a1, 1 + K * design.kp, K * design.ki]))
    np.testing.assert_allclose(np.sort_complex(design.poles), p, rtol=1e-9, err_msg="closed-loop poles")
    pair = p[np.argmax(p.imag)]
    np.testing.assert_allclose([abs(pair), -pair.real / abs(pair)], [design.omega_n, design.zeta], rtol=1e-9)
    np.testing.assert_allclose(p.real.sum(), -a1 / a2, rtol=1e-9, err_msg="a PI cannot move the pole sum")


def _run_pi_loop(pi, plant, T, n, r=1.0):
    """The controller in the loop with the plant discretized here (ZOH by the augmented matrix exponential)."""
    B = pi.n_worlds
    K, a2, a1 = plant
    A = np.array([[0.0, 1.0], [-1 / a2, -a1 / a2]])
    M = np.zeros((3, 3))
    M[:2, :2], M[1, 2] = A, K / a2
    E = scipy.linalg.expm(M * T)
    x = np.zeros((B, 2))
    ys, us = [], []
    for _ in range(n):
        y = x[:, 0].copy()
        u = pi.step(torch.as_tensor(r - y)).numpy().copy()
        ys.append(y)
        us.append(u)
        x = x @ E[:2, :2].T + u[:, None] * E[:2, 2]
    return np.arange(n) * T, np.stack(ys, -1), np.stack(us, -1)


def test_100hz_pi_meets_10pct_and_0_55s(design):
    pi = ctl.InclinationPI(design.kp, design.ki, n_worlds=1, dt=0.01, u_max=100.0)
    t, y, _ = _run_pi_loop(pi, EQ618, 0.01, 400)
    os_, ts = _metrics(t, y[0], 0.02)
    assert os_ <= 0.10 and ts <= 0.55, f"100 Hz PI: {100 * os_:.2f} % overshoot, {ts:.3f} s settling"
    np.testing.assert_allclose(os_, design.discrete_overshoot, rtol=1e-9, err_msg="design's discrete overshoot")
    assert abs(ts - design.discrete_settling_time) <= 0.01, "design's discrete settling within one sample"
    t2, y2 = ctl.pi_step_response(ctl.EQ_6_18, design.kp, design.ki, 3.99, T=0.01)
    np.testing.assert_allclose(y2, y[0], rtol=0, atol=1e-12, err_msg="pi_step_response(T) vs the running PI")


@pytest.mark.parametrize("spec, plant", [((0.10, 0.5, 0.05), EQ618), ((0.05, 0.4, 0.02), (2.5, 0.002, 0.07))])
def test_design_on_other_bands_and_plants(spec, plant):
    overshoot, settling, band = spec
    d = ctl.design_inclination_pi(plant, overshoot, settling, band)  # (K, a2, a1) tuples are accepted
    t = np.arange(0, 3.0, 1e-5)
    os_, ts = _metrics(t, _ode_step(plant, d.kp, d.ki, t), band)
    assert abs(os_ - overshoot) < 1e-4 and abs(ts - settling) < 1e-4, f"{plant}, {spec}: {os_:.5f}, {ts:.5f} s"


def test_design_rejects_bad_arguments():
    for kw in ({"overshoot": 0.0}, {"overshoot": 1.5}, {"settling": -1.0}, {"band": 0.0}, {"band": 1.0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            ctl.design_inclination_pi(**kw)
    with pytest.raises(ValueError, match="a1"):
        ctl.design_inclination_pi(ctl.SecondOrderPlant(1.0, 0.01, -0.1))
    with pytest.raises(ValueError, match="T"):
        ctl.design_inclination_pi(T=0.2)
    with pytest.raises(TypeError, match="plant"):
        ctl.design_inclination_pi("eq6.18")
    with pytest.raises(ValueError, match="gain"):
        ctl.design_inclination_pi((0.0, 0.0043, 0.1036))
    with pytest.raises(ValueError, match="no PI pole placement"):
        ctl.design_inclination_pi(settling=0.02)  # far faster than the plant allows with a 2-gain PI


# ------------------------------------------------------------------------------------- the batched PI
def _pi_reference(kp, ki, umax, T, errors, hold_on=True):
    I = np.zeros_like(kp)
    us = []
    for e in errors:
        cand = I + ki * T * e
        v = kp * e + cand
        hold = (np.abs(v) > umax) & (v * ki * e > 0) & hold_on
        I = np.where(hold, I, cand)
        us.append(np.clip(kp * e + I, -umax, umax))
    return np.stack(us), I


def test_pi_batch_per_world_gains_saturation_antiwindup_and_reset():
    rng = np.random.default_rng(0)
    B, T = 6, 0.01
    kp, ki, umax = rng.uniform(0.1, 1.0, B), rng.uniform(1, 8, B), rng.uniform(0.05, 0.3, B)
    errors = np.concatenate([np.full((120, B), 0.4), -0.3 * np.ones((80, B)), 0.05 * rng.standard_normal((50, B))])
    pi = ctl.InclinationPI(torch.as_tensor(kp), torch.as_tensor(ki), dt=T, u_max=torch.as_tensor(umax))
    ptrs = (pi.integral.data_ptr(), pi.output.data_ptr())
    out = np.stack([pi.step(torch.as_tensor(e)).clone().numpy() for e in errors])
    ref, I_ref = _pi_reference(kp, ki, umax, T, errors)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13, err_msg="PI vs the NumPy clamping reference")
    assert (pi.integral.data_ptr(), pi.output.data_ptr()) == ptrs, "state must be updated in place"
    assert np.all(np.abs(out) <= umax + 1e-15)
    # without anti-windup the integral winds up during the 1.2 s of saturation and the output stays pinned
    # longer after the error reverses; with clamping it leaves the limit as soon as the error changes sign
    windup, _ = _pi_reference(kp, ki, umax, T, errors, hold_on=False)

    def leave(u):  # ticks after the reversal until the output leaves +u_max (80 if it never does)
        off = u[120:200] < umax - 1e-12
        return np.where(off.any(0), np.argmax(off, 0), 80)

    assert np.all(leave(ref) == 0) and np.all(leave(windup) > 5), (leave(ref), leave(windup))
    # reset by mask
    mask = torch.tensor([True, False, True, False, False, True])
    pi.reset(mask, integral=0.01)
    expect = np.where(mask.numpy(), 0.01, I_ref)
    np.testing.assert_allclose(pi.integral.numpy(), expect, rtol=0, atol=1e-15, err_msg="masked reset")
    assert pi.integral.data_ptr() == ptrs[0]


def test_pi_rejects_bad_input():
    with pytest.raises(ValueError, match="n_worlds"):
        ctl.InclinationPI(0.2, 5.0)
    with pytest.raises(ValueError, match="kp has shape"):
        ctl.InclinationPI(torch.ones(3), 5.0, n_worlds=4)
    with pytest.raises(ValueError, match="u_max"):
        ctl.InclinationPI(0.2, 5.0, n_worlds=2, u_max=0.0)
    pi = ctl.InclinationPI(0.2, 5.0, n_worlds=2)
    with pytest.raises(ValueError, match=r"expected \(2,\)"):
        pi.step(torch.zeros(3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        pi.step(np.zeros(2))
    with pytest.raises(ValueError, match="mask"):
        pi.reset(torch.ones(2))


# ------------------------------------------------------------------------------------------ geometry
def test_knife_tip_transform_follows_the_frame_convention():
    rng = np.random.default_rng(1)
    B = 50
    shape = np.stack([rng.uniform(0, 10, B), rng.uniform(-5, 30, B), rng.uniform(-20, 60, B)], -1)
    L = rng.uniform(80, 120, B)
    T_FM = np.eye(4)
    T_FM[:3, :3], T_FM[:3, 3] = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), [0.01, -0.02, 0.15]
    T = ctl.knife_tip_transform(shape, L, T_FM)
    assert isinstance(T, np.ndarray) and T.shape == (B, 4, 4) and T.dtype == np.float64
    phi = np.deg2rad(shape[:, 2])
    R_FM, p_FM = T_FM[:3, :3], T_FM[:3, 3]
    tip_M = np.stack([L - shape[:, 0], np.zeros(B), shape[:, 1]], -1) * 1e-3
    np.testing.assert_allclose(T[:, :3, 3], tip_M @ R_FM.T + p_FM, atol=1e-15, err_msg="tip position [m]")
    z_M = np.stack([np.cos(phi), np.zeros(B), np.sin(phi)], -1)
    np.testing.assert_allclose(T[:, :3, 2], z_M @ R_FM.T, atol=1e-15, err_msg="z_K = blade tangent")
    np.testing.assert_allclose(T[:, :3, 0], np.broadcast_to(-R_FM[:, 1], (B, 3)), atol=1e-15, err_msg="x_K = -y_M")
    np.testing.assert_allclose(T[:, :3, 1], np.cross(T[:, :3, 2], T[:, :3, 0]), atol=1e-15, err_msg="y = z × x")
    np.testing.assert_allclose(np.linalg.det(T[:, :3, :3]), 1.0, atol=1e-14)
    # torch in, torch out, identity mount by default; float32 input keeps float32
    Tt = ctl.knife_tip_transform(torch.tensor(shape, dtype=torch.float32), 100.0)
    assert Tt.dtype == torch.float32 and Tt.shape == (B, 4, 4)
    ref = ctl.knife_tip_transform(shape, 100.0)
    np.testing.assert_allclose(Tt.numpy(), ref, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        ctl.knife_tip_transform(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="length_mm"):
        ctl.knife_tip_transform(np.zeros((4, 3)), np.ones(3))


def test_inclination_error_is_signed_exact_and_finite():
    rng = np.random.default_rng(2)
    n = 1000
    axis = rng.standard_normal((n, 3))
    za = np.cross(axis, rng.standard_normal((n, 3)))  # ⟂ axis
    za *= rng.uniform(0.1, 10, (n, 1))
    theta = rng.uniform(-np.pi + 1e-6, np.pi - 1e-6, n)
    zd = np.einsum("nij,nj->ni", _rodrigues(axis, theta), za) * rng.uniform(0.1, 10, (n, 1))
    err = ctl.inclination_error(zd, za, axis)
    np.testing.assert_allclose(err, theta, rtol=0, atol=1e-12, err_msg="signed angle about the axis")
    # the thesis's Eq 6.15 magnitude is |sin Δα|
    cr = np.linalg.norm(np.cross(zd, za), axis=-1) / (np.linalg.norm(zd, axis=-1) * np.linalg.norm(za, axis=-1))
    np.testing.assert_allclose(np.abs(np.sin(err)), cr, atol=1e-12, err_msg="relation to Eq 6.15")
    # any nonzero vectors: finite, the defining formula; torch in gives torch out
    a, b, c = (rng.standard_normal((n, 3)) for _ in range(3))
    got = ctl.inclination_error(torch.as_tensor(a), torch.as_tensor(b), torch.as_tensor(c))
    chat = c / np.linalg.norm(c, axis=-1, keepdims=True)
    ref = np.arctan2(np.sum(np.cross(b, a) * chat, -1), np.sum(a * b, -1))
    assert isinstance(got, torch.Tensor)
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-12)
    assert np.isfinite(ctl.inclination_error([1e-30, 0, 0], [0, 1e-30, 0], [0, 0, 1.0]))
    np.testing.assert_allclose(ctl.inclination_error([0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0]), np.pi / 2)  # y→z about x
    with pytest.raises(ValueError, match="axis"):
        ctl.inclination_error(a, b, c[:, :2])


def test_rotation_about_the_tip_keeps_the_tip_and_aligns_the_tangent():
    rng = np.random.default_rng(3)
    B = 200
    T_BF = np.tile(np.eye(4), (B, 1, 1))
    T_BF[:, :3, :3] = Rotation.random(B, random_state=4).as_matrix()
    T_BF[:, :3, 3] = rng.uniform(-1, 1, (B, 3))
    shape = np.stack([rng.uniform(0, 10, B), rng.uniform(-5, 30, B), rng.uniform(-20, 60, B)], -1)
    T_FK = ctl.knife_tip_transform(shape, 100.0)
    T_BK = T_BF @ T_FK
    x_K, z_K = T_BK[:, :3, 0], T_BK[:, :3, 2]
    # a desired approach vector in the bending plane, up to ±40° away
    target = rng.uniform(-np.deg2rad(40), np.deg2rad(40), B)
    z_d = np.einsum("nij,nj->ni", _rodrigues(x_K, target), z_K)
    dalpha = ctl.inclination_error(z_d, z_K, x_K)
    T_BF_new = ctl.rotate_about_tip(T_BK, T_FK, dalpha)
    T_BK_new = T_BF_new @ T_FK  # the knife keeps its shape relative to the flange
    tip_err = np.linalg.norm(T_BK_new[:, :3, 3] - T_BK[:, :3, 3], axis=-1)
    assert tip_err.max() < 1e-6, f"the tip moved by {tip_err.max():.2e} m"
    assert tip_err.max() < 1e-13  # in fact to rounding
    np.testing.assert_allclose(T_BK_new[:, :3, 2], z_d, atol=1e-12, err_msg="z_K lands on z_d")
    np.testing.assert_allclose(T_BK_new[:, :3, 0], x_K, atol=1e-12, err_msg="the bending axis is the rotation axis")
    np.testing.assert_allclose(ctl.inclination_error(z_d, T_BK_new[:, :3, 2], x_K), 0.0, atol=1e-12)
    # torch, float64, scalar angle; NumPy in gives NumPy out
    Tt = ctl.rotate_about_tip(torch.as_tensor(T_BK), torch.as_tensor(T_FK), 0.1)
    np.testing.assert_allclose(Tt.numpy(), ctl.rotate_about_tip(T_BK, T_FK, np.full(B, 0.1)), atol=1e-14)
    with pytest.raises(ValueError, match="T_F_K"):
        ctl.rotate_about_tip(T_BK, T_FK[:, :3], dalpha)


# ------------------------------------------------------------------------------------ Kalman upsampler
class _NumpyKF:
    """Matrix-form Kalman filter of one channel (the test's reference)."""

    def __init__(self, T, q, r, x0, p0):
        self.F = np.array([[1.0, T], [0.0, 1.0]])
        self.Q = q * np.array([[T**3 / 3, T**2 / 2], [T**2 / 2, T]])
        self.r, self.T = r, T
        self.x, self.P = np.array(x0, float), np.array(p0, float)

    def predict(self):
        self.x = self.F @ self.x
        self.P = self.F @ self.P @ self.F.T + self.Q

    def update(self, z, d):
        H = np.array([[1.0, -d * self.T]])  # z = x(k - d) = x(k) - d T ẋ(k) on the model
        S = H @ self.P @ H.T + self.r
        K = self.P @ H.T / S
        self.x = self.x + (K * (z - H @ self.x)).ravel()
        self.P = (np.eye(2) - K @ H) @ self.P


def test_kalman_matches_a_numpy_reference_with_masks_and_delays():
    rng = np.random.default_rng(5)
    B, C, T, n = 4, 3, 0.01, 300
    sig = rng.uniform(0.5, 2.0, (B, C))
    q = rng.uniform(10, 1e4, C)
    delay = np.array([0.0, 3.0, 5.0, 2.5])
    kf = ctl.KalmanUpsampler(B, T, meas_std=sig, process_psd=q)
    z0 = rng.standard_normal((B, C))
    kf.reset(torch.as_tensor(z0))
    ref = [[_NumpyKF(T, q[c], sig[b, c] ** 2, [z0[b, c], 0.0], np.diag([sig[b, c] ** 2, (10 * sig[b, c]) ** 2]))
            for c in range(C)] for b in range(B)]  # fmt: skip
    ptr = kf.x.data_ptr()
    for _ in range(n):
        mask = rng.random(B) < 0.33
        z = rng.standard_normal((B, C)) * 5
        out = kf.step(torch.as_tensor(z), torch.as_tensor(mask), torch.as_tensor(delay))
        for b in range(B):
            for c in range(C):
                ref[b][c].predict()
                if mask[b]:
                    ref[b][c].update(z[b, c], delay[b])
        xs = np.array([[r.x for r in row] for row in ref])
        Ps = np.array([[r.P[[0, 0, 1], [0, 1, 1]] for r in row] for row in ref])
        np.testing.assert_allclose(kf.x.numpy(), xs, rtol=1e-9, atol=1e-9, err_msg="state vs reference")
        np.testing.assert_allclose(kf.P.numpy(), Ps, rtol=1e-9, atol=1e-12, err_msg="covariance vs reference")
        np.testing.assert_allclose(out.numpy(), xs[..., 0], rtol=1e-9, atol=1e-9)
    assert kf.x.data_ptr() == ptr, "state must be updated in place"


@pytest.mark.parametrize("delay", [0, 4])
def test_kalman_tracks_a_ramp_with_zero_steady_state_lag(delay):
    B, T, n = 3, 0.01, 600
    slope = np.array([[2.0, -3.0, 15.0], [0.5, 1.0, -8.0], [0.0, 4.0, 30.0]])  # mm/s, mm/s, deg/s
    kf = ctl.KalmanUpsampler(B, T)
    kf.reset(torch.zeros(B, 3))
    lag = []
    for k in range(1, n + 1):
        arrives = k % 3 == 0 or k % 10 == 5  # ~43 estimates per second, irregular
        z = slope * (k - delay) * T  # the estimate of the state `delay` ticks ago, noise free
        out = kf.step(torch.as_tensor(z), torch.full((B,), arrives), delay)
        lag.append(slope * k * T - out.numpy())
    lag = np.array(lag)
    assert np.abs(lag[-100:]).max() < 1e-6 * np.abs(slope).max(), f"steady-state lag {np.abs(lag[-100:]).max():.2e}"
    if delay:  # the same filter ignoring the delay lags by slope · delay · T
        kf.reset(torch.zeros(B, 3))
        for k in range(1, n + 1):
            out = kf.step(torch.as_tensor(slope * (k - delay) * T), torch.full((B,), k % 3 == 0))
        np.testing.assert_allclose(slope * n * T - out.numpy(), slope * delay * T, rtol=1e-3, atol=1e-9)


def test_kalman_delay_handling_is_near_the_exact_state_augmented_filter():
    """On a constant-velocity truth with the default noise, ~30 Hz estimates 7 ticks late: the H = [1, -dT]
    fusion is within 5 % RMS of the optimal filter, which carries the last d states (exact for delays)."""
    B, T, d, n = 64, 0.01, 7, 1500
    q, sig = ctl.KNIFE_PROCESS_PSD[2], ctl.KNIFE_MEAS_STD[2]  # the Δφ channel [deg]
    rng = np.random.default_rng(10)
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = q * np.array([[T**3 / 3, T**2 / 2], [T**2 / 2, T]])
    na = 2 * (d + 1)  # augmented [x_k, x_{k-1}, ..., x_{k-d}]
    Fa = np.zeros((na, na))
    Fa[:2, :2] = F
    Fa[2:, :-2] = np.eye(na - 2)
    Qa = np.zeros((na, na))
    Qa[:2, :2] = Q
    xa = np.zeros((B, na))
    Pa = np.tile(np.eye(na) * 1e-9, (B, 1, 1))
    Pa[:, :2, :2] = np.diag([sig**2, (10 * sig) ** 2])
    Pa[:, 2:, 2:] += np.kron(np.eye(d), np.diag([sig**2, (10 * sig) ** 2]))
    kf = ctl.KalmanUpsampler(B, T, meas_std=sig, process_psd=q, n_channels=1)
    kf.reset(torch.zeros(B, 1))
    truth = np.zeros((B, 2))
    truth[:, 1] = rng.normal(0, 10 * sig, B)
    hist = [truth.copy() for _ in range(d + 1)]
    L = np.linalg.cholesky(Q)
    e_ours, e_opt = [], []
    for k in range(n):
        truth = truth @ F.T + rng.standard_normal((B, 2)) @ L.T
        hist = [truth.copy(), *hist[:d]]
        arrives = int((k + 1) * 0.3) != int(k * 0.3)  # 30 Hz in a 100 Hz loop
        z = hist[d][:, 0] + sig * rng.standard_normal(B)
        out = kf.step(torch.as_tensor(z[:, None]), torch.full((B,), arrives), d)
        xa = xa @ Fa.T
        Pa = Fa @ Pa @ Fa.T + Qa
        if arrives:
            S = Pa[:, 2 * d, 2 * d] + sig**2
            K = Pa[:, :, 2 * d] / S[:, None]
            xa = xa + K * (z - xa[:, 2 * d])[:, None]
            Pa = Pa - K[:, :, None] * Pa[:, 2 * d, None, :]
        if k > 300:
            e_ours.append(out.numpy()[:, 0] - truth[:, 0])
            e_opt.append(xa[:, 0] - truth[:, 0])
    rms_ours, rms_opt = np.sqrt(np.mean(np.square(e_ours))), np.sqrt(np.mean(np.square(e_opt)))
    assert rms_opt <= rms_ours <= 1.05 * rms_opt, (rms_ours, rms_opt)  # 2.9 % with these seeds


def test_kalman_cuts_white_noise_variance_by_the_steady_state_factor():
    B, T, n, sigma, q = 256, 0.01, 2000, 2.0, 500.0
    kf = ctl.KalmanUpsampler(B, T, meas_std=sigma, process_psd=q)
    kf.reset(torch.zeros(B, 3))
    rng = np.random.default_rng(6)
    est = []
    everyone = torch.ones(B, dtype=torch.bool)
    for _ in range(n):
        est.append(kf.step(torch.as_tensor(sigma * rng.standard_normal((B, 3))), everyone).numpy().copy())
    ratio = np.var(np.array(est)[500:]) / sigma**2
    # expected: the steady-state filter x⁺ = (I - K H) F x⁺ + K z driven by white z, K from the DARE
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = q * np.array([[T**3 / 3, T**2 / 2], [T**2 / 2, T]])
    H = np.array([[1.0, 0.0]])
    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, np.array([[sigma**2]]))  # prior covariance
    K = P @ H.T / (H @ P @ H.T + sigma**2)
    A = (np.eye(2) - K @ H) @ F
    S = scipy.linalg.solve_discrete_lyapunov(A, sigma**2 * K @ K.T)
    expect = S[0, 0] / sigma**2
    assert expect < 0.5
    np.testing.assert_allclose(ratio, expect, rtol=0.05, err_msg="output/input noise variance")


def test_kalman_rejects_bad_input():
    with pytest.raises(ValueError, match="meas_std"):
        ctl.KalmanUpsampler(4, meas_std=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="process_psd"):
        ctl.KalmanUpsampler(4, process_psd=np.ones((3, 3)))
    kf = ctl.KalmanUpsampler(4)
    with pytest.raises(ValueError, match="z has shape"):
        kf.step(torch.zeros(4, 2), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        kf.step(torch.zeros(4, 3), torch.ones(4))
    with pytest.raises(ValueError, match="delay"):
        kf.step(torch.zeros(4, 3), torch.ones(4, dtype=torch.bool), torch.ones(3))


# --------------------------------------------------------------------------------------- PT1 on torch
def test_pt1_runs_batched_in_place_on_torch():
    x = np.random.default_rng(7).standard_normal((8, 3, 200))
    f = ctl.PT1(0.05, 0.01)
    f.reset(torch.zeros(8, 3, dtype=torch.float64))
    ptr = f.state.data_ptr()
    y = np.stack([f.step(torch.as_tensor(x[..., k])).clone().numpy() for k in range(200)], -1)
    a = math.exp(-0.01 / 0.05)
    np.testing.assert_allclose(y, scipy.signal.lfilter([1 - a], [1, -a], x, axis=-1), atol=1e-12, err_msg="vs lfilter")
    assert f.state.data_ptr() == ptr, "the torch state is updated in place"
    mask = torch.zeros(8, 3, dtype=torch.bool)
    mask[2] = True
    before = f.state.clone()
    f.reset(torch.full((8, 3), 7.0, dtype=torch.float64), mask)
    assert f.state.data_ptr() == ptr
    np.testing.assert_allclose(f.state.numpy(), np.where(mask.numpy(), 7.0, before.numpy()), atol=0)
    g = ctl.PT1(0.05, 0.01)  # filter() of a torch block still equals lfilter
    np.testing.assert_allclose(g.filter(torch.as_tensor(x)).numpy(), y, atol=1e-12)
    y0 = torch.ones(8, 3, dtype=torch.float64)
    g.reset(y0)
    g.step(torch.zeros(8, 3, dtype=torch.float64))
    assert float(y0.sum()) == 24.0, "reset copies y0, the in-place step must not write into it"


# ------------------------------------------------------------------------------- one captured outer tick
def _outer_tick(kf, pi, pt1, z, mask, delay, z_desired, T_B_F, T_F_M):
    """Kalman → shape → Eq 6.15 → PI → Eq 6.16 → PT1 on the correction angle, as the plastering loop does."""
    est = kf.step(z, mask, delay)
    T_F_K = ctl.knife_tip_transform(est, 100.0, T_F_M)
    T_B_K = T_B_F @ T_F_K
    err = ctl.inclination_error(z_desired, T_B_K[:, :3, 2], T_B_K[:, :3, 0])
    u = pt1.step(pi.step(err))
    return ctl.rotate_about_tip(T_B_K, T_F_K, u)


def test_the_outer_tick_replays_in_a_cuda_graph(device):
    if not device.is_cuda:
        pytest.skip("CUDA graphs need a GPU; on the CPU the same code runs eagerly in the other tests")
    dev, B = device.torch, 256
    rng = np.random.default_rng(11)

    def build():
        kf = ctl.KalmanUpsampler(B, device=dev)
        kf.reset(torch.zeros(B, 3, device=dev, dtype=torch.float64))
        pi = ctl.InclinationPI(torch.full((B,), 0.228, device=dev, dtype=torch.float64), 4.97)
        pt1 = ctl.PT1(0.02, 0.01)
        pt1.reset(torch.zeros(B, device=dev, dtype=torch.float64))
        return kf, pi, pt1

    T_F_M = torch.eye(4, dtype=torch.float64, device=dev)
    T_B_F = torch.eye(4, dtype=torch.float64, device=dev).repeat(B, 1, 1)
    zd = torch.tensor([0.7071, 0.0, 0.7071], dtype=torch.float64, device=dev).expand(B, 3)
    z = torch.zeros(B, 3, dtype=torch.float64, device=dev)
    mask = torch.zeros(B, dtype=torch.bool, device=dev)
    delay = torch.full((B,), 3.0, dtype=torch.float64, device=dev)
    eager, graphed = build(), build()
    side = torch.cuda.Stream(dev)
    side.wait_stream(torch.cuda.current_stream(dev))
    with torch.cuda.stream(side):  # warm-up on a side stream, as torch requires before capture
        warm = build()
        _outer_tick(*warm, z, mask, delay, zd, T_B_F, T_F_M)
    torch.cuda.current_stream(dev).wait_stream(side)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = _outer_tick(*graphed, z, mask, delay, zd, T_B_F, T_F_M)
    for k in range(60):
        z.copy_(torch.as_tensor(rng.normal([3.0, 10.0, 20.0], 1.0, (B, 3)), device=dev))
        mask.copy_(torch.as_tensor(rng.random(B) < 0.33, device=dev))
        g.replay()
        ref = _outer_tick(*eager, z, mask, delay, zd, T_B_F, T_F_M)
        torch.testing.assert_close(out, ref, rtol=0, atol=1e-12, msg=f"replay {k} vs eager")
    torch.testing.assert_close(graphed[0].x, eager[0].x, rtol=0, atol=1e-12)
    torch.testing.assert_close(graphed[1].integral, eager[1].integral, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------- identification
def _simulate(K, w, z, td, t, u_fn):
    def rhs(s, x):
        return [x[1], w * w * (K * u_fn(s - td) - x[0]) - 2 * z * w * x[1]]

    return scipy.integrate.solve_ivp(rhs, (t[0], t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-12,
                                     max_step=1e-3).y[0]  # fmt: skip


def test_identify_recovers_eq618_from_a_noisy_step():
    K, w, z = 1.63, 1 / math.sqrt(0.0043), 0.1036 / (2 * math.sqrt(0.0043))
    t = np.arange(0, 1.5, 0.002)
    amp = math.radians(5)
    y = _simulate(K, w, z, 0.0, t, lambda s: amp * (s >= 0)) + 0.01 * K * amp * np.random.default_rng(
        8
    ).standard_normal(t.size)
    fit = ctl.identify_second_order(t, np.full(t.size, amp), y)
    np.testing.assert_allclose(fit.gain, K, rtol=0.01, err_msg="K")
    np.testing.assert_allclose(fit.omega_n, w, rtol=0.02, err_msg="ω_n")
    np.testing.assert_allclose(fit.zeta, z, rtol=0.03, err_msg="ζ")
    assert fit.dead_time == 0.0 and 0.5 < fit.rms / (0.01 * K * amp) < 1.5, fit.rms
    np.testing.assert_allclose([fit.plant.a2, fit.plant.a1], [0.0043, 0.1036], rtol=0.05)


def _simulate_held(K, w, z, delay, u, dt):
    """Exact response to an input held over each sample (eigen-decomposition of A), delayed by whole samples."""
    A = np.array([[0.0, 1.0], [-w * w, -2 * z * w]])
    lam, V = np.linalg.eig(A)
    E = (V @ np.diag(np.exp(lam * dt)) @ np.linalg.inv(V)).real
    x, y = np.zeros(2), np.empty(u.size)
    for k in range(u.size):
        y[k] = x[0]
        xss = np.array([K * (u[k - delay] if k >= delay else 0.0), 0.0])
        x = xss + E @ (x - xss)
    return y


def test_identify_fits_a_held_chirp_with_dead_time():
    K, w, z, dt = 0.8, 25.0, 0.35, 0.001
    t = np.arange(0, 4.0, dt)
    u = scipy.signal.chirp(t, 0.2, 4.0, 8.0)  # commanded every 1 ms and held, as a digital loop does
    y = _simulate_held(K, w, z, 23, u, dt) + 0.01 * np.random.default_rng(9).standard_normal(t.size)
    fit = ctl.identify_second_order(t, u, y, dead_time=True, max_dead_time=0.1)
    np.testing.assert_allclose(fit.gain, K, rtol=0.005, err_msg="K")
    np.testing.assert_allclose(fit.omega_n, w, rtol=0.005, err_msg="ω_n")
    np.testing.assert_allclose(fit.zeta, z, rtol=0.01, err_msg="ζ")
    assert abs(fit.dead_time - 0.023) < 2e-4, fit.dead_time
    assert 0.95 < fit.rms / 0.01 < 1.05, fit.rms  # the residual is the noise


def test_identify_rejects_bad_input():
    t = np.arange(0, 1, 0.01)
    with pytest.raises(ValueError, match="uniform"):
        ctl.identify_second_order(np.r_[t[:50], t[50:] + 0.003], np.ones(100), np.ones(100))
    with pytest.raises(ValueError, match="N >= 10"):
        ctl.identify_second_order(t, np.ones(99), np.ones(100))
    with pytest.raises(ValueError, match="nonzero input"):
        ctl.identify_second_order(t, np.zeros(100), np.ones(100))
    with pytest.raises(ValueError, match="finite"):
        ctl.identify_second_order(t, np.ones(100), np.r_[np.ones(99), np.nan])


# ------------------------------------------------------------------------------- cfw reproduce eq6.18
def test_cfw_reproduce_eq618_quick(tmp_path, capsys):
    assert main(["reproduce", "list", "--out", str(tmp_path / "list"), "--device", "cpu"]) == 0
    listed = json.loads((tmp_path / "list" / "metrics.json").read_text())["experiments"]
    assert "eq6.18" in [e["name"] for e in listed]
    out = tmp_path / "eq618"
    assert main(["reproduce", "eq6.18", "--quick", "--out", str(out), "--device", "cpu"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"] == "pass"
    assert abs(m["overshoot_pct"] - 7.0) <= 0.5 and abs(m["settling_s"] - 0.455) <= 0.010
    assert m["discrete_overshoot_pct"] <= 10.0 and m["discrete_settling_s"] <= 0.55
    # the gains reproduce the reported metrics in an independent simulation
    t = np.arange(0, 3.0, 1e-5)
    os_, ts = _metrics(t, _ode_step(EQ618, m["kp"], m["ki"], t), 0.02)
    np.testing.assert_allclose(100 * os_, m["overshoot_pct"], atol=1e-3, err_msg="overshoot of the reported gains")
    np.testing.assert_allclose(ts, m["settling_s"], atol=1e-4, err_msg="settling of the reported gains")
    assert Path(out / "step_response.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "eq6.18" in report and "| overshoot (continuous) |" in report and "verdict" in capsys.readouterr().out
