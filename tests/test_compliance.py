"""ComplianceController: closed-form impedance, force regulation on springs, substitution, batching, limits.

References are independent of the controller: the closed-form step response of ``m ẍ + b ẋ + K x = K x_d``
(and the scipy transfer function with the PD), the static balance of §3.2.1 for the unsubstituted spring, and
the 1-DOF sampled loop model of the normal axis. Contact runs the 6-DOF controller on the one contact model
(``controllers.LoopPlant``: the commanded tcp along the normal, the servos, the sensor and environment), lag-free
on a spring or behind the thesis-like joint servos.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy import signal

from cfw_learn import load_kr10, matrix_to_axis_angle
from controllers import (
    Q_TOOL_DOWN,
    ComplianceConfig,
    ComplianceController,
    ComplianceGains,
    LoopPlant,
    SampledLoop,
    ServoModel,
    contact_gains,
    contact_params,
    damped_pinv,
    run_contact_demo,
    sampled_step_response,
)

Q_MID = np.array([0.3, -1.3, 1.7, 0.2, 1.0, 0.4])
K_T, M, ZETA = 1000.0, 5.0, 0.5
K_R, I_R = 50.0, 0.05
STEP_GAINS = ComplianceGains.critically_damped((K_T,) * 3 + (K_R,) * 3, mass=M, inertia=(I_R,) * 3, zeta=ZETA)
STEP_TOL = 0.02  # overshoot and 2 % settling time, relative (the bar)
TRAJ_TOL = 0.01  # whole trajectory vs closed form, fraction of the step
FORCE_TOL = 0.5  # N, steady-state force error (the bar)


def closed_form_step(t, K, b, m):
    wn, z = math.sqrt(K / m), b / (2 * math.sqrt(K * m))
    wd = wn * math.sqrt(1 - z * z)
    return 1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))


def overshoot_settling(t, y):
    out = np.nonzero(np.abs(y - 1.0) > 0.02)[0]
    return y.max() - 1.0, t[out[-1] + 1]


def run_step(ctrl, q0, axis: int, amp: float, frame: str, n: int):
    """Step the target by ``amp`` along/about ``axis`` of ``frame``; the response along that axis / amp."""
    st = ctrl.reset(q0)
    T0 = st.T_base_tcp[0].clone()
    X_d = T0.clone()
    e = T0[:3, axis % 3] if frame == "tool" else torch.eye(3, dtype=T0.dtype)[axis % 3]
    if axis < 3:
        X_d[:3, 3] += amp * e
    else:
        from cfw_learn import axis_angle_to_matrix

        X_d[:3, :3] = axis_angle_to_matrix(amp * e) @ T0[:3, :3]
    y, off = [0.0], []
    for _ in range(n):
        T = ctrl.tcp_pose(ctrl.step(st, X_d, torch.zeros(6)))[0]
        if axis < 3:
            d = T[:3, 3] - T0[:3, 3]
        else:
            d = matrix_to_axis_angle(T[:3, :3] @ T0[:3, :3].T)
        y.append(float(d @ e) / amp)
        off.append(float((d - (d @ e) * e).norm()) / amp)
    return np.array(y), max(off)


@pytest.mark.parametrize(
    ("mapping", "frame", "axis", "amp"),
    [("fd", "tool", 0, 0.01), ("fd", "base", 1, 0.01), ("fd", "tool", 5, 0.05), ("jacobian", "tool", 2, 0.01)],
)
def test_free_space_step_matches_closed_form(mapping, frame, axis, amp):
    cfg = ComplianceConfig(mapping=mapping, gains_frame=frame, gains=STEP_GAINS)
    ctrl = ComplianceController(load_kr10("drill"), cfg)
    n = 250
    y, off = run_step(ctrl, Q_MID, axis, amp, frame, n)
    t = np.arange(n + 1) * cfg.cycle
    K, m = (K_T, M) if axis < 3 else (K_R, I_R)
    ref = closed_form_step(t, K, STEP_GAINS.damping[axis], m)
    (os_, ts), (os_ref, ts_ref) = overshoot_settling(t, y), overshoot_settling(t, ref)
    np.testing.assert_allclose(os_, os_ref, rtol=STEP_TOL, err_msg=f"overshoot {os_:.4f} vs {os_ref:.4f}")
    np.testing.assert_allclose(ts, ts_ref, rtol=STEP_TOL, err_msg=f"2 % settling {ts:.3f} s vs {ts_ref:.3f} s")
    np.testing.assert_allclose(y, ref, rtol=0, atol=TRAJ_TOL, err_msg="trajectory vs closed form")
    assert off < TRAJ_TOL, f"cross-axis motion {off:.2e} of the step"


def test_pd_gains_match_their_transfer_function():
    kp, kd = 2.0, 0.005
    g = dataclasses.replace(STEP_GAINS, kp=(kp,) * 6, kd=(kd,) * 6)
    cfg = ComplianceConfig(gains=g)
    y, _ = run_step(ComplianceController(load_kr10("drill"), cfg), Q_MID, 0, 0.01, "tool", 250)
    t = np.arange(251) * cfg.cycle
    b = g.damping[0]
    # (m + kd b) s² + (kp b + kd K) s + kp K; the step is applied at reset, so no derivative kick.
    _, ref = signal.step(signal.lti([kp * K_T], [M + kd * b, kp * b + kd * K_T, kp * K_T]), T=t)
    np.testing.assert_allclose(y, ref, rtol=0, atol=0.005, err_msg="PD on the net wrench vs its closed loop")


def contact_run(ctrl, n, K_e, F_d, loop, X_d=None):
    """The 6-DOF controller on the one contact model (LoopPlant) along the start approach axis, from touching.

    The plant reads the commanded tcp along the normal; the measured force acts on the tool along −z_tool.
    Returns the true contact force ``(n, B)`` and the last ``F_sens``.
    """
    st = ctrl.reset(torch.tensor(Q_TOOL_DOWN, dtype=torch.float64))
    T0 = st.T_base_tcp.clone()
    nrm, p_s = T0[:, :3, 2], T0[:, :3, 3]
    X_d = T0 if X_d is None else X_d(T0, p_s, nrm)
    b = ctrl.damping[:, 2].numpy()
    plant = LoopPlant(contact_params(np.asarray(K_e, float), b).replace(m_r=ctrl.mass.numpy()), loop)
    F_sens = torch.zeros(ctrl.n_envs, 6, dtype=torch.float64)
    f = []
    for _ in range(n):
        T = ctrl.tcp_pose(ctrl.step(st, X_d, F_sens, F_d))
        meas, true = plant.step(((T[:, :3, 3] - p_s) * nrm).sum(-1).numpy())
        F_sens = torch.zeros_like(F_sens)  # F_sens in tool axes; the environment's force is along −z_tool
        F_sens[:, :3] = (T[:, :3, :3].mT @ (-torch.as_tensor(meas)[:, None] * nrm)[..., None])[..., 0]
        f.append(true)
    return np.array(f), F_sens


LAG_FREE_SPRING = SampledLoop(contact="spring", delay=0, hold="zoh", substeps=1, integrator="rk4",
                              force_substitution=True)  # fmt: skip
"""The controller tests' plant: a spring on the commanded tcp, read the next cycle (no servo, no delay)."""


def test_former_single_gain_set_needs_a_lag_free_robot():
    """The former demo set (5 kg, 400 N·s/m) on 1e5 N/m: stable lag-free, unstable behind the thesis-like servo —
    predicted by the sampled loop and simulated with the 6-DOF controller (which then faults or diverges)."""
    g = ComplianceGains(damping=(400.0, 400.0, 400.0, 5.0, 5.0, 5.0))
    F_d = torch.tensor([0, 0, 20.0, 0, 0, 0], dtype=torch.float64)
    lagging = LAG_FREE_SPRING.replace(servo=ServoModel.from_spec(0.12, 0.05), delay=1, hold="linear")
    peaks = {}
    for name, loop in (("lag-free", LAG_FREE_SPRING), ("thesis-like servo", lagging)):
        ctrl = ComplianceController(load_kr10("drill"), ComplianceConfig(gains=g, on_bad_input="hold"), n_envs=1)
        f, _ = contact_run(ctrl, 400, [1e5], F_d, loop)
        peaks[name] = np.nanmax(np.abs(f))
        pred = sampled_step_response(contact_params(1e5, 400.0), loop, 1.0, 20.0, 400)
        if name == "lag-free":
            np.testing.assert_allclose(f[:, 0], pred, rtol=0, atol=2e-3 * 20, err_msg="6-DOF vs the loop model")
            assert abs(f[-1, 0] - 20.0) < FORCE_TOL
        else:
            assert not np.all(np.abs(pred) < 1e3), "the model must predict instability"
    assert peaks["thesis-like servo"] > 5 * peaks["lag-free"], peaks


@pytest.mark.parametrize("substitution", [True, False])
def test_force_substitution_example(substitution):
    """§3.2.1: 40 N target, 5 mm localization error, 1000 N/m: 40 N, not 35/45 N (45.5/34.7 N at K_e = 1e5)."""
    K, K_e, F_d, err = 1000.0, 1e5, 40.0, np.array([0.005, -0.005])
    cfg = ComplianceConfig(gains=contact_gains(K_e, ServoModel.ideal()), force_substitution=substitution)
    ctrl = ComplianceController(load_kr10("drill"), cfg, n_envs=2)
    e = torch.tensor(err)

    def believed(T0, p_s, nrm):  # the target is the believed surface (touching), off by ±5 mm along the normal
        X = T0.clone()
        X[:, :3, 3] = p_s + e[:, None] * nrm
        return X

    loop = LAG_FREE_SPRING.replace(force_substitution=substitution)
    f, _ = contact_run(ctrl, 500, [K_e, K_e], torch.tensor([0, 0, F_d, 0, 0, 0], dtype=torch.float64), loop, believed)
    # Static balance without substitution: K (e − pen) + F_d − K_e pen = 0.
    expected = np.full(2, F_d) if substitution else K_e * (F_d + K * err) / (K_e + K)
    np.testing.assert_allclose(f[-1], expected, rtol=0, atol=0.05, err_msg=f"substitution={substitution}")


def random_gains(rng, n):
    out = []
    for _ in range(n):
        K, inertia = rng.uniform(200, 3000, 6).tolist(), rng.uniform(0.02, 0.1, 3).tolist()
        kp, kd = rng.uniform(0.5, 2, 6).tolist(), rng.uniform(0, 0.004, 6).tolist()
        g = ComplianceGains.critically_damped(
            K, float(rng.uniform(2, 8)), inertia, float(rng.uniform(0.4, 1.2)), kp=kp, kd=kd
        )
        out.append(g)
    return out


@pytest.mark.parametrize(
    ("mapping", "dtype"), [("fd", torch.float64), ("jacobian", torch.float64), ("fd", torch.float32)]
)
def test_batched_equals_per_env(mapping, dtype):
    rng = np.random.default_rng(3)
    B, n = 4, 25
    model = load_kr10("sander")
    gains = random_gains(rng, B)
    q0 = Q_MID + rng.uniform(-0.3, 0.3, (B, 6))
    cfg = ComplianceConfig(mapping=mapping)
    batched = ComplianceController(model, cfg, n_envs=B, dtype=dtype)
    for i, g in enumerate(gains):
        batched.set_gains(g, [i])
    st = batched.reset(torch.tensor(q0, dtype=dtype))
    X_d = st.T_base_tcp.clone()
    X_d[:, :3, 3] += torch.tensor(rng.uniform(-0.02, 0.02, (B, 3)), dtype=dtype)
    F = torch.tensor(rng.uniform(-10, 10, (n, B, 6)), dtype=dtype)
    F_d = torch.tensor(rng.uniform(-5, 5, (B, 6)), dtype=dtype)
    out = torch.stack([batched.step(st, X_d, F[k], F_d) for k in range(n)])
    for i in range(B):
        single = ComplianceController(model, dataclasses.replace(cfg, gains=gains[i]), n_envs=1, dtype=dtype)
        s1 = single.reset(torch.tensor(q0[i : i + 1], dtype=dtype))
        one = torch.stack([single.step(s1, X_d[i : i + 1], F[k, i : i + 1], F_d[i : i + 1]) for k in range(n)])
        tol = 1e-12 if dtype == torch.float64 else 1e-5
        np.testing.assert_allclose(out[:, i].double(), one[:, 0].double(), rtol=0, atol=tol, err_msg=f"world {i}")


def test_bad_input_raises():
    ctrl = ComplianceController(load_kr10(), n_envs=2)
    st = ctrl.reset(Q_MID)
    X, F = st.T_base_tcp.clone(), torch.zeros(2, 6, dtype=torch.float64)
    F_nan = F.clone()
    F_nan[1, 2] = math.nan
    with pytest.raises(ValueError, match=r"F_sens\[1\] must be finite"):
        ctrl.step(st, X, F_nan)
    X_inf = X.clone()
    X_inf[0, 0, 3] = math.inf
    with pytest.raises(ValueError, match=r"X_d\[0\] must be a rigid transform"):
        ctrl.step(st, X_inf, F)
    X_bad = X.clone()
    X_bad[1, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"X_d\[1\] must be a rigid transform"):
        ctrl.step(st, X_bad, F)
    with pytest.raises(ValueError, match=r"F_d\[0\] must be finite"):
        ctrl.step(st, X, F, torch.tensor([[math.inf] + [0.0] * 5, [0.0] * 6], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"F_sens must have shape \(2, 6\)"):
        ctrl.step(st, X, torch.zeros(3, 6))
    assert bool(torch.isfinite(st.q).all()) and st.steps == 0


def test_bad_input_hold_flags_and_holds_the_world():
    ctrl = ComplianceController(load_kr10(), ComplianceConfig(on_bad_input="hold"), n_envs=3)
    st = ctrl.reset(Q_MID)
    X = st.T_base_tcp.clone()
    X[:, 0, 3] += 0.05
    F = torch.zeros(3, 6, dtype=torch.float64)
    for _ in range(5):
        q_prev = ctrl.step(st, X, F)
    F_bad = F.clone()
    F_bad[1] = math.nan
    X_bad = X.clone()
    X_bad[2, 1, 1] = -math.inf
    q = ctrl.step(st, X_bad, F_bad)
    assert st.fault.tolist() == [False, True, True]
    assert bool(torch.isfinite(q).all()), "NaN in q_cmd"
    np.testing.assert_array_equal(q[1:].numpy(), q_prev[1:].numpy(), err_msg="faulted worlds must hold")
    assert float((q[0] - q_prev[0]).abs().max()) > 0, "healthy world must keep moving"
    q2 = ctrl.step(st, X, F)  # good input again: still held until reset
    np.testing.assert_array_equal(q2[1:].numpy(), q_prev[1:].numpy())
    ctrl.reset(q_prev[1:], env_ids=[1, 2], state=st)
    q3 = ctrl.step(st, X, F)
    assert not bool(st.fault.any()) and float((q3[1:] - q_prev[1:]).abs().max()) > 0


def test_joint_speed_and_position_limits():
    g = dataclasses.replace(STEP_GAINS, stiffness=(2e5,) * 3 + (5e3,) * 3)
    ctrl = ComplianceController(load_kr10(), ComplianceConfig(gains=g, velocity_scale=0.5), n_envs=1)
    st = ctrl.reset(Q_MID)
    X = st.T_base_tcp.clone()
    X[0, :3, 3] += torch.tensor([0.5, -0.4, 0.3], dtype=torch.float64)
    q_prev, limited = torch.tensor(Q_MID)[None], False
    step_max = torch.tensor(ctrl.model.qd_max) * 0.5 * ctrl.config.cycle
    for _ in range(40):
        q = ctrl.step(st, X, torch.zeros(6))
        assert bool(((q - q_prev).abs() <= step_max * (1 + 1e-12)).all()), "speed limit violated"
        limited |= bool(st.limited[0])
        q_prev = q
    assert limited, "the far target should have hit the speed limit"
    qc, lim = ctrl.limit_command(torch.tensor(Q_MID)[None], torch.tensor(Q_MID)[None] + 10.0)
    hi = torch.tensor(ctrl.model.q_upper) - ctrl.config.limit_margin
    assert bool(lim[0]) and bool((qc <= hi).all()), "position limit"


def test_gains_frame_invariance_and_wrench_frames():
    """Isotropic gains: tool- and base-frame gains give the same motion; wrench frames map by R."""
    q0 = Q_MID
    runs = {}
    for frame in ("tool", "base"):
        ctrl = ComplianceController(load_kr10(), ComplianceConfig(gains_frame=frame, wrench_frame=frame), n_envs=1)
        st = ctrl.reset(q0)
        X = st.T_base_tcp.clone()
        X[0, :3, 3] += torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64)
        runs[frame] = torch.stack([ctrl.step(st, X, torch.zeros(6)) for _ in range(30)])
    np.testing.assert_allclose(
        runs["tool"].numpy(), runs["base"].numpy(), rtol=0, atol=1e-12, err_msg="tool vs base gains"
    )
    F_tool = torch.tensor([3.0, -2.0, 5.0, 0.1, 0.2, -0.3], dtype=torch.float64)
    out = {}
    for wf in ("tool", "base"):  # one evaluation per cycle: a wrench is held in its own frame over RK4 stages
        cfg = ComplianceConfig(wrench_frame=wf, integrator="semi_implicit_euler")
        ctrl = ComplianceController(load_kr10(), cfg, n_envs=1)
        st = ctrl.reset(q0)
        R = st.T_base_tcp[0, :3, :3]
        F = F_tool if wf == "tool" else torch.cat([R @ F_tool[:3], R @ F_tool[3:]])
        out[wf] = ctrl.step(st, st.T_base_tcp, F)
    np.testing.assert_allclose(out["tool"].numpy(), out["base"].numpy(), rtol=0, atol=1e-14, err_msg="wrench frames")


def test_fd_mapping_out_of_the_wrist_singularity():
    """Forward dynamics needs no inverse: from A5 = 0 exactly the tool reaches a 6-DOF target."""
    from cfw_learn import axis_angle_to_matrix

    ctrl = ComplianceController(load_kr10("drill"), n_envs=1)
    st = ctrl.reset(np.array([0.0, -1.2, 1.4, 0.3, 0.0, 0.2]))
    X = st.T_base_tcp.clone()
    X[0, :3, 3] += torch.tensor([0.0, 0.03, 0.02], dtype=torch.float64)
    X[0, :3, :3] = axis_angle_to_matrix(torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)) @ X[0, :3, :3]
    for _ in range(500):
        q = ctrl.step(st, X, torch.zeros(6))
    T = ctrl.tcp_pose(q)[0]
    assert float((T[:3, 3] - X[0, :3, 3]).norm()) < 1e-6
    assert float(matrix_to_axis_angle(T[:3, :3] @ X[0, :3, :3].T).norm()) < 1e-6
    assert not bool(st.fault.any())


def test_jacobian_mapping_through_wrist_singularity():
    cfg = ComplianceConfig(mapping="jacobian")
    ctrl = ComplianceController(load_kr10("drill"), cfg, n_envs=1)
    q0 = np.array([0.0, -1.2, 1.4, 0.3, 0.0, 0.2])  # A5 = 0
    st = ctrl.reset(q0)
    X = st.T_base_tcp.clone()
    X[0, :3, 3] += torch.tensor([0.0, 0.02, 0.0], dtype=torch.float64)
    for _ in range(100):
        q = ctrl.step(st, X, torch.zeros(6))
        assert bool(torch.isfinite(q).all())
    J = ctrl.kinematics.jacobian(torch.tensor(q0)[None])
    P = damped_pinv(J, cfg.dls_threshold, cfg.dls_lambda)
    assert float(torch.linalg.matrix_norm(P, ord=2)) < 1 / (2 * cfg.dls_lambda) + 1e-9, "DLS bounds ‖J⁺‖ by 1/(2λ)"
    reg = torch.tensor(Q_MID)[None]
    Jr = ctrl.kinematics.jacobian(reg)
    np.testing.assert_allclose(damped_pinv(Jr, 0.05, 0.05).numpy(), torch.linalg.inv(Jr).numpy(), atol=1e-10)


def test_config_validation():
    with pytest.raises(ValueError, match="ComplianceConfig.mapping"):
        ComplianceController(config=ComplianceConfig(mapping="ik"))
    with pytest.raises(ValueError, match="ComplianceConfig.integrator"):
        ComplianceConfig(integrator="euler").validate()
    with pytest.raises(ValueError, match="ComplianceGains.stiffness"):
        ComplianceGains(stiffness=(1.0, -1, 1, 1, 1, 1)).validate()
    with pytest.raises(ValueError, match="ComplianceGains.inertia"):
        ComplianceGains(inertia=(0.1, 0.0, 0.1)).validate()
    ctrl = ComplianceController(n_envs=2)
    with pytest.raises(ValueError, match="inertia must be symmetric positive definite"):
        ctrl.set_gains(inertia=torch.tensor([[1.0, 2, 0], [2, 1, 0], [0, 0, 1]]), env_ids=[0])
    with pytest.raises(ValueError, match="mass must be > 0"):
        ctrl.set_gains(mass=0.0)
    with pytest.raises(ValueError, match="env_ids must lie in"):
        ctrl.set_gains(ComplianceGains(), env_ids=[5])
    with pytest.raises(ValueError, match="q0 must lie within the joint limits"):
        ctrl.reset(np.r_[Q_MID[:4], 3.0, 0.0])
    cfg = ComplianceConfig().override(["gains.mass=7.5", "mapping=jacobian"])
    assert cfg.gains.mass == 7.5 and cfg.mapping == "jacobian"


def test_device(device):
    ctrl_cpu = ComplianceController(load_kr10(), n_envs=2)
    ctrl_dev = ComplianceController(load_kr10(), n_envs=2, device=device)
    s0, s1 = ctrl_cpu.reset(Q_MID), ctrl_dev.reset(torch.tensor(Q_MID, device=device.torch))
    X = s0.T_base_tcp.clone()
    X[:, 0, 3] += 0.01
    for _ in range(5):
        a = ctrl_cpu.step(s0, X, torch.zeros(6))
        b = ctrl_dev.step(s1, X.to(device.torch), torch.zeros(6, device=device.torch))
    assert b.device == device.torch
    np.testing.assert_allclose(b.cpu().numpy(), a.numpy(), rtol=0, atol=1e-12, err_msg=f"{device} vs cpu")


def test_contact_demo_regulates_force_behind_lagging_servos(tmp_path):
    """The demo: 1e3–1e5 N/m behind the thesis-like servos (120 ms, 5 %), gains per world designed on the sampled
    loop: overshoot <= 5 %, settled in 0.5 s, and the 6-DOF simulation equals the loop model's prediction."""
    m = run_contact_demo("cpu", tmp_path, seconds=2.0)
    png, js = tmp_path / "contact_force.png", tmp_path / "contact_demo.json"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads(js.read_text())
    assert saved["worlds"] == m["worlds"] and len(m["worlds"]) == 3 and m["faults"] == 0
    for w in m["worlds"]:
        assert w["final_force_error"] < FORCE_TOL, w
        assert w["overshoot"] <= 0.05 + 1e-3 and w["settling_time_2pct"] < 0.5, w
        assert w["max_abs_difference_to_prediction"] < 2e-3 * 20.0, w
    with pytest.raises(ValueError, match="seconds must be finite and > 0"):
        run_contact_demo("cpu", tmp_path, seconds=0.0)


KERNEL_CASES = [
    {"mapping": "fd", "integrator": "rk4"},
    {"mapping": "fd", "integrator": "semi_implicit_euler", "gains_frame": "base", "wrench_frame": "base"},
    {"mapping": "fd", "integrator": "rk4", "wrench_frame": "base", "force_substitution": False, "joint_damping": 0.7,
     "iterations": 2},
    {"mapping": "jacobian", "integrator": "rk4", "gains_frame": "base"},
    {"mapping": "jacobian", "integrator": "semi_implicit_euler", "iterations": 3, "dt_virtual": 0.001},
    {"mapping": "fd", "integrator": "rk4", "on_bad_input": "hold", "velocity_scale": 0.05},
    {"mapping": "jacobian", "integrator": "rk4", "on_bad_input": "hold", "velocity_scale": 0.05},
]  # fmt: skip


@pytest.mark.parametrize("case", KERNEL_CASES, ids=lambda c: "-".join(f"{v}" for v in c.values()))
def test_fused_kernel_equals_the_batched_torch_path(case):
    """The one-launch kernel (the real-time path) and the torch step: every state field to 1e-12 (float64)."""
    rng = np.random.default_rng(8)
    B, n = 4, 40
    model = load_kr10("sander")
    gains = random_gains(rng, B)
    q0 = Q_MID + rng.uniform(-0.3, 0.3, (B, 6))
    q0[3, 4] = 0.01  # next to the wrist singularity: the damped least squares are active there
    dX = torch.tensor(rng.uniform(-0.05, 0.05, (B, 3)))
    runs = {}
    for backend in ("kernel", "torch"):
        ctrl = ComplianceController(model, ComplianceConfig(backend=backend, **case), n_envs=B)
        assert ctrl.backend == backend
        for i, g in enumerate(gains):
            ctrl.set_gains(g, [i])
        st = ctrl.reset(torch.tensor(q0))
        X = st.T_base_tcp.clone()
        X[:, :3, 3] += dX
        F = torch.tensor(np.random.default_rng(9).uniform(-10, 10, (n, B, 6)))
        F_d = torch.tensor(np.random.default_rng(10).uniform(-5, 5, (B, 6)))
        trace = []
        for k in range(n):
            Xk, Fk = X, F[k]
            if case.get("on_bad_input") == "hold" and k in (10, 15):
                Xk, Fk = X.clone(), F[k].clone()
                if k == 10:
                    Fk[1, 2] = math.nan
                else:
                    Xk[2, :3, :3] *= 1.01
            q = ctrl.step(st, Xk, Fk, F_d)
            if k == 20:  # a gain change restarts the PD derivative of that world in both paths
                ctrl.set_gains(gains[0], [3])
            trace.append([q.clone()] + [getattr(st, f.name).clone() for f in dataclasses.fields(st)])
        runs[backend] = trace
    names = ["q_cmd"] + [f.name for f in dataclasses.fields(st)]
    for k, (a, b) in enumerate(zip(runs["kernel"], runs["torch"], strict=True)):
        for name, x, y in zip(names, a, b, strict=True):
            # commands (rad) to 1e-12, wrenches to 1e-12 of their size, rates (u, qd, twist) to 1e-12 per cycle:
            # near the wrist singularity cond(D) ~ 1e6 turns rounding differences of one solve into ~1e-12 rad/s
            y = y.double().numpy()
            tol = (
                1e-12 * max(1.0, float(np.abs(y).max())) / (ctrl.config.cycle if name in ("qd", "u", "twist") else 1.0)
            )
            np.testing.assert_allclose(x.double().numpy(), y, rtol=0, atol=tol, err_msg=f"{name} at step {k}")
    if case.get("on_bad_input") == "hold":
        assert runs["kernel"][-1][names.index("fault")].tolist() == [False, True, True, False]
    if case.get("velocity_scale"):
        assert any(bool(r[names.index("limited")].any()) for r in runs["kernel"]), "the speed limit was not hit"


def test_auto_backend_and_kernel_input_errors():
    """One world steps the fused kernel; bad input raises its named error there too and leaves the state."""
    one = ComplianceController(load_kr10(), n_envs=1)
    assert one.backend == "kernel" and ComplianceController(load_kr10(), n_envs=2).backend == "torch"
    assert ComplianceController(load_kr10(), ComplianceConfig(backend="torch"), n_envs=1).backend == "torch"
    for ctrl in (one, ComplianceController(load_kr10(), ComplianceConfig(backend="kernel"), n_envs=3)):
        st = ctrl.reset(Q_MID)
        X, F = st.T_base_tcp.clone(), torch.zeros(ctrl.n_envs, 6, dtype=torch.float64)
        ctrl.step(st, X, F)
        before = {f.name: getattr(st, f.name).clone() for f in dataclasses.fields(st)}
        i = ctrl.n_envs - 1
        F_nan = F.clone()
        F_nan[i, 2] = math.nan
        with pytest.raises(ValueError, match=rf"F_sens\[{i}\] must be finite"):
            ctrl.step(st, X, F_nan)
        X_bad = X.clone()
        X_bad[i, :3, :3] *= 1.01
        with pytest.raises(ValueError, match=rf"X_d\[{i}\] must be a rigid transform"):
            ctrl.step(st, X_bad, F)
        with pytest.raises(ValueError, match=r"F_d\[0\] must be finite"):
            ctrl.step(st, X, F, torch.full((ctrl.n_envs, 6), math.inf, dtype=torch.float64))
        with pytest.raises(ValueError, match=r"F_sens must have shape"):
            ctrl.step(st, X, torch.zeros(5))
        for name, t in before.items():
            assert torch.equal(getattr(st, name), t), f"{name} changed by a rejected step"
        q = ctrl.step(st, X[0], F[0])  # unbatched inputs broadcast to every world
        assert q.shape == (ctrl.n_envs, 6) and int(st.steps) == 2


@pytest.mark.parametrize("mapping", ["fd", "jacobian"])
def test_steps_on_every_axis_follow_the_operational_space_inertia(mapping):
    """Each axis steps like ``Λ ẍ + b ẋ + K x = K x_d`` to 1e-4 of the step. With the FD mapping ``Λ`` is the
    virtual model's ``(J D⁻¹ Jᵀ)⁻¹`` at the start pose (``D`` checked against MuJoCo): the small links add up to
    0.6 % of the rotational inertia (about tool x, y here), which put rotational steps ~1e-3 off the ``I_r``
    closed form; with the Jacobian mapping ``Λ = I_r`` exactly."""
    cfg = ComplianceConfig(mapping=mapping, gains_frame="tool", gains=STEP_GAINS)
    ctrl = ComplianceController(load_kr10("drill"), cfg)
    Lam = np.diag([M] * 3 + [I_R] * 3)
    if mapping == "fd":
        q = torch.tensor(Q_MID)[None]
        _, D, _ = ctrl.fd.terms(q, torch.zeros(1, 6), torch.zeros(1, 6))
        J = ctrl.kinematics.jacobian(q)
        R = torch.block_diag(*(ctrl.tcp_pose(q)[0, :3, :3],) * 2)
        Lam = (R.T @ torch.linalg.inv(J @ torch.linalg.inv(D) @ J.mT)[0] @ R).numpy()
        assert 0.004 < Lam[3, 3] / I_R - 1 < 0.01, "the links' share of the rotational inertia"
    n = 200
    t = np.arange(n + 1) * cfg.cycle
    for axis in range(6):
        y, _ = run_step(ctrl, Q_MID, axis, 0.01 if axis < 3 else 0.05, "tool", n)
        ref = closed_form_step(t, STEP_GAINS.stiffness[axis], STEP_GAINS.damping[axis], Lam[axis, axis])
        np.testing.assert_allclose(y, ref, rtol=0, atol=1e-4, err_msg=f"axis {axis} vs the Λ closed form")
