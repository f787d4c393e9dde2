"""1-DOF drill controller (Eq 3.16–3.17) in kinematic simulation: axial-only motion, compliance, abort."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cfw_learn import load_kr10, matrix_to_axis_angle
from controllers import Q_TOOL_DOWN, ComplianceConfig, ComplianceGains, DrillConfig, DrillController

STROKE = 0.015  # m
LATERAL_TOL = 1e-12  # m: two Newton steps of Eq 3.17 per cycle (one step: ~2e-9, its linearization error)
ROT_TOL = 1e-12  # rad


def line_errors(ctrl, q, T0):
    """Lateral distance from the drilling line, axial position and orientation error ``(B,)`` each."""
    T = ctrl.controller.tcp_pose(q)
    r = T[:, :3, 3] - T0[:, :3, 3]
    z = T0[:, :3, 2]
    axial = (r * z).sum(-1)
    lateral = (r - axial[:, None] * z).norm(dim=-1)
    rot = matrix_to_axis_angle(T[:, :3, :3] @ T0[:, :3, :3].mT).norm(dim=-1)
    return lateral, axial, rot


def test_tool_moves_only_along_its_axis():
    q0 = np.stack([Q_TOOL_DOWN, [0.4, -1.1, 1.3, 0.5, 0.9, -0.3], [-0.6, -1.4, 1.9, -0.4, 1.2, 0.8]])
    drill = DrillController(load_kr10("drill"), n_envs=3)
    st = drill.reset(q0)
    T0 = st.T_e0.clone()
    F = torch.zeros(3, 6, dtype=torch.float64)
    F[1, :2] = torch.tensor([15.0, -10.0])  # lateral force and torques are ignored by the 1-DOF law
    F[2, 3:] = torch.tensor([1.0, -2.0, 0.5])
    lat_max, rot_max = torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    n_ramp, n = 500, 750
    for k in range(n):
        d_ref = STROKE * 0.5 * (1 - math.cos(math.pi * min(k / n_ramp, 1.0)))
        q = drill.step(st, d_ref, F)
        lat, axial, rot = line_errors(drill, q, T0)
        lat_max, rot_max = torch.maximum(lat_max, lat), torch.maximum(rot_max, rot)
    np.testing.assert_array_less(lat_max.numpy(), LATERAL_TOL, err_msg=f"lateral deviation {lat_max.tolist()} m")
    np.testing.assert_array_less(rot_max.numpy(), ROT_TOL, err_msg=f"orientation deviation {rot_max.tolist()} rad")
    np.testing.assert_allclose(axial.numpy(), STROKE, rtol=0, atol=2e-5, err_msg="stroke reached")
    np.testing.assert_allclose(st.d.numpy(), axial.numpy(), rtol=0, atol=1e-12, err_msg="q_cmd realizes d")
    assert not bool(st.aborted.any())


@pytest.mark.parametrize(("a5_deg", "lateral_max"), [(1.1, 3e-5), (5.0, 1e-6)])
def test_line_error_next_to_the_wrist_singularity(a5_deg, lateral_max):
    """Near A5 = 0 the damped least squares (σ_min below dls_threshold) hold the Newton steps off the line: the
    error is bounded and shrinks away from the singularity; one step (the thesis's Eq 3.17) errs more."""
    q0 = np.array([[0.2, -1.2, 1.5, 0.3, math.radians(a5_deg), 0.1]])
    errs = {}
    for steps in (1, 2):
        drill = DrillController(load_kr10("drill"), DrillConfig(newton_steps=steps), n_envs=1)
        st = drill.reset(q0)
        T0 = st.T_e0.clone()
        worst = 0.0
        for k in range(600):
            q = drill.step(st, STROKE * 0.5 * (1 - math.cos(math.pi * min(k / 500, 1.0))), torch.zeros(6))
            worst = max(worst, float(line_errors(drill, q, T0)[0][0]))
        errs[steps] = worst
        assert not bool(st.compliance.fault.any())
    assert errs[2] < lateral_max, errs
    assert errs[2] < errs[1], errs


def test_axial_compliance_is_the_impedance():
    """Constant axial reaction F: the depth settles at d_ref + F/K (1-DOF spring), step as m ẍ + b ẋ + K x."""
    K, m = 2000.0, 5.0
    g = ComplianceGains.critically_damped((K,) * 3 + (50.0,) * 3, mass=m, zeta=0.7)
    drill = DrillController(load_kr10("drill"), DrillConfig(compliance=ComplianceConfig(gains=g)), n_envs=1)
    st = drill.reset(np.array(Q_TOOL_DOWN))
    F = torch.tensor([0.0, 0.0, -8.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # pushes the tool back (−z)
    n = 400
    ds = []
    for _ in range(n):
        drill.step(st, 0.01, F)
        ds.append(float(st.d[0]))
    np.testing.assert_allclose(ds[-1], 0.01 - 8.0 / K, rtol=0, atol=1e-6, err_msg="static axial compliance")
    t = (np.arange(n) + 1) * 0.004
    wn, z = math.sqrt(K / m), 0.7
    wd = wn * math.sqrt(1 - z * z)
    ref = (0.01 - 8.0 / K) * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t)))
    np.testing.assert_allclose(ds, ref, rtol=0, atol=2e-5, err_msg="axial step vs closed form")


def test_abort_above_force_threshold():
    cfg = DrillConfig(abort_force=30.0)
    drill = DrillController(load_kr10("drill"), cfg, n_envs=2)
    st = drill.reset(np.array(Q_TOOL_DOWN))
    F = torch.zeros(2, 6, dtype=torch.float64)
    for k in range(100):
        F[1, 2] = -0.5 * k  # a rising reaction in world 1: 0 … −49.5 N
        q = drill.step(st, 0.01 * min(k / 50, 1.0), F)
        if k == 61:  # 30.5 N: first cycle above the threshold
            assert bool(st.aborted[1]), "should have aborted above 30 N"
            q_abort = q[1].clone()
        if k <= 60:
            assert not bool(st.aborted[1]), f"aborted too early at {0.5 * k} N"
    np.testing.assert_array_equal(q[1].numpy(), q_abort.numpy(), err_msg="command held after the abort")
    assert not bool(st.aborted[0]) and float(st.d[0]) > 0.009
    drill.reset(q[1:], env_ids=[1], state=st)
    assert not bool(st.aborted[1])


def test_lateral_force_aborts_too():
    drill = DrillController(load_kr10("drill"), DrillConfig(abort_force=20.0), n_envs=1)
    st = drill.reset(np.array(Q_TOOL_DOWN))
    q0 = st.compliance.q.clone()
    q = drill.step(st, 0.005, torch.tensor([25.0, 0, 0, 0, 0, 0], dtype=torch.float64))
    assert bool(st.aborted[0])
    np.testing.assert_array_equal(q.numpy(), q0.numpy())


def test_measured_joints_close_the_loop():
    """With q_meas, Eq 3.17 corrects from the actual joints: an offset robot is pulled back onto the line."""
    drill = DrillController(load_kr10("drill"), n_envs=1)
    st = drill.reset(np.array(Q_TOOL_DOWN))
    T0 = st.T_e0.clone()
    q_meas = torch.tensor(Q_TOOL_DOWN, dtype=torch.float64)[None] + 1e-3
    for _ in range(5):
        q_meas = drill.step(st, 0.0, torch.zeros(6), q_meas=q_meas)  # ideal servo: next q_meas = q_cmd
    lat, axial, rot = line_errors(drill, q_meas, T0)
    assert float(lat[0]) < LATERAL_TOL and float(rot[0]) < ROT_TOL and abs(float(axial[0])) < LATERAL_TOL
    with pytest.raises(ValueError, match="DrillConfig.newton_steps"):
        DrillConfig(newton_steps=0).validate()


def test_bad_input():
    drill = DrillController(load_kr10("drill"), n_envs=2)
    st = drill.reset(np.array(Q_TOOL_DOWN))
    with pytest.raises(ValueError, match=r"d_ref\[1\] must be finite"):
        drill.step(st, torch.tensor([0.0, math.nan], dtype=torch.float64), torch.zeros(6))
    with pytest.raises(ValueError, match=r"F_sens\[0\] must be finite"):
        drill.step(st, 0.0, torch.tensor([[math.inf, 0, 0, 0, 0, 0], [0.0] * 6], dtype=torch.float64))
    with pytest.raises(ValueError, match="DrillConfig.abort_force"):
        DrillController(config=DrillConfig(abort_force=-1.0))
    with pytest.raises(ValueError, match="DrillConfig.compliance.gains_frame"):
        DrillConfig(compliance=ComplianceConfig(gains_frame="base")).validate()
    hold = DrillController(load_kr10("drill"), DrillConfig(compliance=ComplianceConfig(on_bad_input="hold")), n_envs=2)
    st = hold.reset(np.array(Q_TOOL_DOWN))
    q = hold.step(st, torch.tensor([0.005, math.nan], dtype=torch.float64), torch.zeros(6))
    assert st.compliance.fault.tolist() == [False, True] and bool(torch.isfinite(q).all())
