"""Kinesthetic teaching (Eq 4.1–4.2): friction-less F/I motion, bumpless switching, recorded actual poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cfw_learn import load_kr10, matrix_to_axis_angle, matrix_to_pose7, rpy_to_matrix
from controllers import ComplianceConfig, ComplianceController, TeachingMode

Q_MID = np.array([0.3, -1.3, 1.7, 0.2, 1.0, 0.4])
FI_TOL = 0.01  # relative (the bar)


@pytest.mark.parametrize("mapping", ["fd", "jacobian"])
def test_constant_wrench_accelerates_as_F_over_I(mapping):
    """Eq 4.1: from rest, a constant wrench moves the tool by ½ (F/I) t² (force and torque worlds)."""
    ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(mapping=mapping, wrench_frame="base"), n_envs=2)
    teach = TeachingMode(ctrl)
    st = ctrl.reset(Q_MID)
    teach.set_mode(st, "teach")
    T0 = ctrl.tcp_pose(st.q)
    F = torch.tensor([[10.0, -5.0, 3.0, 0, 0, 0], [0, 0, 0, 0.2, -0.1, 0.15]], dtype=torch.float64)
    n = 50
    for _ in range(n):
        q = teach.step(st, T0, F)
    T, t = ctrl.tcp_pose(q), n * ctrl.config.cycle
    g = ctrl.config.gains
    dp = (T[0, :3, 3] - T0[0, :3, 3]).numpy()
    dr = matrix_to_axis_angle(T[1, :3, :3] @ T0[1, :3, :3].T).numpy()
    want_p = 0.5 * F[0, :3].numpy() / g.mass * t**2
    want_r = 0.5 * F[1, 3:].numpy() / np.diag(g.inertia_matrix()) * t**2
    e_p = np.linalg.norm(dp - want_p) / np.linalg.norm(want_p)
    e_r = np.linalg.norm(dr - want_r) / np.linalg.norm(want_r)
    assert e_p < FI_TOL, f"translation {dp} vs ½F/m t² {want_p}: {e_p:.2e}"
    assert e_r < FI_TOL, f"rotation {dr} vs ½τ/I t² {want_r}: {e_r:.2e}"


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
