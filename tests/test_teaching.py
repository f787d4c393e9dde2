"""Kinesthetic teaching (Eq 4.1–4.2): friction-less F/I motion, bumpless switching, recorded actual poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cfw_learn import load_kr10, matrix_to_axis_angle, matrix_to_pose7, rpy_to_matrix
from controllers import ComplianceConfig, ComplianceController, ComplianceGains, TeachingMode, teaching_gains

Q_MID = np.array([0.3, -1.3, 1.7, 0.2, 1.0, 0.4])
FI_TOL = 0.01  # relative (the bar)


def _moved(ctrl, T0, q):
    T = ctrl.tcp_pose(q)
    return (T[0, :3, 3] - T0[0, :3, 3]).numpy(), matrix_to_axis_angle(T[1, :3, :3] @ T0[1, :3, :3].T).numpy()


@pytest.mark.parametrize("mapping", ["fd", "jacobian"])
def test_constant_wrench_accelerates_as_F_over_I(mapping):
    """Eq 4.1–4.2: with the teaching spring on and no damper, the corrected desired pose lets a constant wrench
    move the tool from rest like the free inertia (force and torque worlds, 1 %): the correction covers the
    acceleration, the spring pulls back the motion ``v ΔT`` of each cycle — averaged over a cycle,
    ``I ẍ = F (1 + K ΔT²/3I) − (K ΔT / 2) ẋ`` (closed form). The same impedance without the correction (the
    desired pose held where teaching began) stops it at the spring, below 2 F/K."""
    ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(mapping=mapping, wrench_frame="base"), n_envs=2)
    g = ctrl.config.gains
    teach = TeachingMode(ctrl, teaching=teaching_gains(g, damping_ratio=0.0))
    assert min(teach.teaching.stiffness) > 0, "the correction only matters with a teaching spring"
    st = ctrl.reset(Q_MID)
    T0 = teach.set_mode(st, "teach")
    F = torch.tensor([[10.0, -5.0, 3.0, 0, 0, 0], [0, 0, 0, 0.2, -0.1, 0.15]], dtype=torch.float64)
    n = 100
    for _ in range(n):
        q = teach.step(st, T0, F)
    t, T = n * ctrl.config.cycle, ctrl.config.cycle
    dp, dr = _moved(ctrl, T0, q)

    def free(F, m, K):  # m ẍ = F (1 + K T² / 3m) − (K T / 2) ẋ from rest: the spring averaged over a cycle
        b, Fe = K * T / 2, F * (1 + K * T**2 / (3 * m))
        return Fe / b * (t - m / b * (1 - np.exp(-b * t / m)))

    K = np.array(g.stiffness)
    want_p = free(F[0, :3].numpy(), g.mass, K[:3])
    want_r = free(F[1, 3:].numpy(), np.diag(g.inertia_matrix()), K[3:])
    e_p = np.linalg.norm(dp - want_p) / np.linalg.norm(want_p)
    e_r = np.linalg.norm(dr - want_r) / np.linalg.norm(want_r)
    assert e_p < FI_TOL, f"translation {dp} vs ½F/m t² {want_p}: {e_p:.2e}"
    assert e_r < FI_TOL, f"rotation {dr} vs ½τ/I t² {want_r}: {e_r:.2e}"
    # the correction disabled: the same teaching impedance with the desired pose held
    st2 = ctrl.reset(Q_MID)
    for _ in range(n):
        q2 = ctrl.step(st2, T0, F)
    dp2, dr2 = _moved(ctrl, T0, q2)
    assert np.all(np.abs(dp2) <= 2 * np.abs(F[0, :3].numpy()) / K[:3] + 1e-9), dp2
    assert np.all(np.abs(dr2) <= 2 * np.abs(F[1, 3:].numpy()) / K[3:] + 1e-9), dr2
    assert np.linalg.norm(dp) > 3 * np.linalg.norm(dp2) and np.linalg.norm(dr) > 3 * np.linalg.norm(dr2)


def test_released_tool_stays_where_the_operator_left_it():
    """The default teaching impedance (spring + critical damper): pushed for 0.3 s the tool moves like
    ``m ẍ = F − b ẋ`` (closed form, 2 %); released it stops there. Without the correction it springs back."""
    ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(wrench_frame="base"), n_envs=1)
    teach = TeachingMode(ctrl)
    g = teach.teaching
    st = ctrl.reset(Q_MID)
    T0 = teach.set_mode(st, "teach")
    F = torch.tensor([[6.0, 0.0, -4.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    T_cyc, n_push, n_free = ctrl.config.cycle, 75, 150
    for _ in range(n_push):
        teach.step(st, T0, F)
    for _ in range(n_free):
        q = teach.step(st, T0, torch.zeros(1, 6, dtype=torch.float64))
    m, b = g.mass, g.damping[0]
    t = n_push * T_cyc
    x_push = (F[0, :3].numpy() / b) * (t - m / b * (1 - math.exp(-b * t / m)))
    v_push = (F[0, :3].numpy() / b) * (1 - math.exp(-b * t / m))
    want = x_push + v_push * m / b * (1 - math.exp(-b * n_free * T_cyc / m))
    got = (ctrl.tcp_pose(q)[0, :3, 3] - T0[0, :3, 3]).numpy()
    np.testing.assert_allclose(got, want, rtol=0.02, atol=1e-5, err_msg="pushed, then released")
    # without the correction the same impedance pulls the tool back to where teaching began
    st2 = ctrl.reset(Q_MID)
    ctrl.set_gains(g)
    for _ in range(n_push):
        ctrl.step(st2, T0, F)
    for _ in range(n_free):
        q2 = ctrl.step(st2, T0, torch.zeros(1, 6, dtype=torch.float64))
    back = float((ctrl.tcp_pose(q2)[0, :3, 3] - T0[0, :3, 3]).norm())
    assert back < 0.05 * np.linalg.norm(want), f"uncorrected: {back:.2e} m from the start (corrected {want})"


def test_desired_pose_correction_is_eq_4_1_4_2():
    ctrl = ComplianceController(load_kr10("sander"), n_envs=1)
    teach = TeachingMode(ctrl)
    st = ctrl.reset(Q_MID)
    T = ctrl.tcp_pose(st.q)
    F = torch.tensor([[4.0, -2.0, 1.0, 0.1, 0.05, -0.2]], dtype=torch.float64)
    g, dt = ctrl.config.gains, ctrl.config.cycle
    dX = 0.5 * F[0].numpy() / np.r_[[g.mass] * 3, np.diag(g.inertia_matrix())] * dt**2
    dT = np.eye(4)
    dT[:3, :3], dT[:3, 3] = rpy_to_matrix(dX[3:]), dX[:3]
    np.testing.assert_allclose(teach.correction(T, F)[0].numpy(), T[0].numpy() @ dT, rtol=0, atol=1e-15)


def increments(ctrl, st, n, step):
    q_prev = st.q.clone()
    out = []
    for _ in range(n):
        q = step()
        out.append((q - q_prev)[0])
        q_prev = q
    return out


@pytest.mark.parametrize("mapping", ["fd", "jacobian"])
def test_switching_is_bumpless(mapping):
    ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(mapping=mapping), n_envs=1)
    teach = TeachingMode(ctrl)
    st = ctrl.reset(Q_MID)
    X = ctrl.tcp_pose(st.q).clone()
    X[0, :3, 3] += torch.tensor([0.05, 0.03, -0.02], dtype=torch.float64)
    F = torch.tensor([2.0, 1.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    before = increments(ctrl, st, 40, lambda: teach.step(st, X, F))
    teach.set_mode(st, "teach")
    switch = increments(ctrl, st, 40, lambda: teach.step(st, X, F))
    hold = teach.set_mode(st, "auto")
    back = increments(ctrl, st, 5, lambda: teach.step(st, hold, F))
    for name, prev, at in (("auto→teach", before[-1], switch[0]), ("teach→auto", switch[-1], back[0])):
        jump = float((at - prev).norm())
        assert jump < float(prev.norm()), (
            f"{name}: q_cmd increment changed by {jump:.2e} > one increment {prev.norm():.2e}"
        )


def test_records_actual_not_desired_pose():
    ctrl = ComplianceController(load_kr10("sander"), n_envs=2)
    teach = TeachingMode(ctrl)
    st = ctrl.reset(Q_MID)
    teach.set_mode(st, "teach", env_ids=[1])
    X = ctrl.tcp_pose(st.q)
    F = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    q_meas = []
    for k in range(10):
        qm = st.q + 1e-3 * (k + 1)  # a robot that lags its command by a known offset
        q_meas.append(qm[1].clone())
        teach.step(st, X, F, q_meas=qm)
    rec = teach.recording(1)
    assert rec.shape == (10, 7) and teach.recording(0).shape == (0, 7), "only the teaching world is recorded"
    want = matrix_to_pose7(ctrl.tcp_pose(torch.stack(q_meas)))
    np.testing.assert_allclose(rec.numpy(), want.numpy(), rtol=0, atol=1e-15, err_msg="recorded = FK(q_meas)")
    teach.clear_recording()
    assert teach.recording(1).shape == (0, 7)
    with pytest.raises(ValueError, match="mode must be one of"):
        teach.set_mode(st, "manual")
    with pytest.raises(ValueError, match=r"F_sens\[0\] must be finite"):
        teach.step(st, X, torch.tensor([[float("nan")] * 6, [0.0] * 6], dtype=torch.float64))


def _cycle_map(F, m, K, T, n, dX: bool):
    """Independent 1-DOF reference: each cycle ``m ẍ = F + K (x_d − x)`` exactly, with the desired pose
    ``x_d = x_k + ½ F/m T²`` (Eq 4.1–4.2; ``dX=False``: ``x_d = x_k``, the correction without Eq 4.1)."""
    import scipy.linalg

    A = np.array([[0.0, 1.0, 0.0], [-K / m, 0.0, 1.0 / m], [0.0, 0.0, 0.0]])  # [x, v, F + K x_d]
    E = scipy.linalg.expm(A * T)
    x, v = 0.0, 0.0
    for _ in range(n):
        xd = x + (0.5 * F / m * T**2 if dX else 0.0)
        x, v, _ = E @ np.array([x, v, F + K * xd])
    return x


@pytest.mark.parametrize("mapping", ["fd", "jacobian"])
def test_correction_is_eq_4_1_with_a_stiff_teaching_spring(mapping):
    """With a stiff teaching spring (K T²/2m = 3 %) the per-cycle ΔX of Eq 4.1 is visible: the tool follows the
    exact cycle map with it (0.3 %), and not the one without it (the desired pose re-anchored at the actual)."""
    K, m, F = 2e4, 5.0, 8.0
    ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(mapping=mapping, wrench_frame="base"), n_envs=1)
    stiff = ComplianceGains.critically_damped((K,) * 3 + (50.0,) * 3, mass=m, zeta=0.0)
    teach = TeachingMode(ctrl, autonomous=ctrl.config.gains, teaching=stiff)
    st = ctrl.reset(Q_MID)
    T0 = teach.set_mode(st, "teach")
    n, T = 60, ctrl.config.cycle
    for _ in range(n):
        q = teach.step(st, T0, torch.tensor([F, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    x = float(ctrl.tcp_pose(q)[0, 0, 3] - T0[0, 0, 3])
    with_dX, without = _cycle_map(F, m, K, T, n, True), _cycle_map(F, m, K, T, n, False)
    assert abs(x / with_dX - 1) < 0.003, (x, with_dX)
    assert abs(x / without - 1) > 0.02, (x, without)
