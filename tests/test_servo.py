"""Joint servo models (§6.2.3, Table 6.2): discretization vs scipy lsim, the RSI PD recursion, the closed
loop vs an explicit sample-by-sample loop, the PD design's step responses (sampled and between samples),
chirp identification with its identifiability, and the drill-tip deviation study (Fig 6.11)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

import controllers as ctl

T = ctl.T_RSI
JOINTS = list(ctl.TABLE_6_2)


def _explicit_loop(model: ctl.JointModel, gains: ctl.PDGains, r: np.ndarray, integrator: bool = True, sub: int = 1):
    """Reference loop: continuous plant (state space, held input) + the RSI PD recursion
    ``u_k = K_p e_k + K_p T_d (e_k - e_{k-1}) / T``. With ``sub > 1`` the plant is also sampled between
    the controller samples (returns the fine-grid output too)."""
    num, den = ctl.joint_open_loop_tf(model, integrator)
    A, B, C, _ = scipy.signal.tf2ss(num, den)
    Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((A, B, C, np.zeros((1, 1))), T / sub, "zoh")
    x = np.zeros((A.shape[0], 1))
    e_prev, y, fine = 0.0, np.empty(r.size), []
    for k in range(r.size):
        y[k] = (Cd @ x).item()
        e = r[k] - y[k]
        u = gains.Kp * e + gains.Kp * gains.Td * (e - e_prev) / T
        e_prev = e
        for _ in range(sub):
            fine.append((Cd @ x).item())
            x = Ad @ x + Bd * u
    return y, np.array(fine)


@pytest.mark.parametrize("integrator", [True, False])
def test_zoh_model_equals_lsim(integrator):
    model = ctl.TABLE_6_2["A5"][0]
    t, u = ctl.chirp_signal(T, 4.0, 0.2, 20.0)
    y = ctl.simulate_joint(model, u, T, integrator)
    _, ref, _ = scipy.signal.lsim(ctl.joint_open_loop_tf(model, integrator), u, t, interp=False)
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)), err_msg="ZOH discretization vs lsim")


def test_rsi_pd_transfer_function_is_the_recursion():
    g = ctl.TABLE_6_2["A3"][1]
    e = np.random.default_rng(0).standard_normal(300)
    num, den = ctl.rsi_pd_tf(g, T)
    u = scipy.signal.lfilter(num, den, e)
    ref = g.Kp * e + g.Kp * g.Td * np.diff(e, prepend=0.0) / T
    np.testing.assert_allclose(u, ref, rtol=1e-12, atol=1e-12, err_msg="Eq 6.14 vs u_k = Kp e_k + Kp Td Δe_k / T")


@pytest.mark.parametrize("integrator", [True, False])
def test_closed_loop_eq_6_13_equals_explicit_loop(integrator):
    model, gains = ctl.TABLE_6_2["A2"]
    t, y = ctl.closed_loop_step(model, gains, T, 3.0, integrator)
    ref, _ = _explicit_loop(model, gains, np.ones(t.size), integrator)
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-9, err_msg="Eq 6.13 vs explicit loop")
    if not integrator:  # the literal G_An loop is type 0: DC gain K Kp / (1 + K Kp)
        kk = model.K * gains.Kp
        np.testing.assert_allclose(y[-1], kk / (1 + kk), rtol=1e-9, err_msg="type-0 DC gain")


@pytest.mark.parametrize("joint", JOINTS)
def test_table_6_2_pd_design_meets_settling_and_overshoot(joint):
    model = ctl.TABLE_6_2[joint][0]
    target = ctl.JOINT_SETTLING_TARGETS[joint]
    d = ctl.design_pd(model, target, overshoot=0.05)
    n = int(2.0 / T)
    y, fine = _explicit_loop(model, d.gains, np.ones(n), sub=40)
    info = ctl.step_info(np.arange(n) * T, y, final=1.0)
    assert abs(info.settling_time / target - 1) <= 0.05, f"{joint}: sampled t_1% = {info.settling_time * 1e3:.2f} ms"
    assert info.overshoot <= 0.05, f"{joint}: overshoot {100 * info.overshoot:.2f} %"
    fi = ctl.step_info(np.arange(fine.size) * T / 40, fine, final=1.0)  # the joint between RSI samples
    assert abs(fi.settling_time / target - 1) <= 0.05, f"{joint}: continuous t_1% = {fi.settling_time * 1e3:.2f} ms"
    assert fi.overshoot <= 0.05, f"{joint}: continuous overshoot {100 * fi.overshoot:.2f} %"
    np.testing.assert_allclose(d.settling_time, info.settling_time, rtol=1e-9, err_msg="reported t_1%")
    assert np.all(np.abs(d.poles) < 1)


def test_place_pd_places_the_requested_poles():
    model = ctl.TABLE_6_2["A3"][0]
    want = np.exp(np.array([-30 + 20j, -30 - 20j]) * T)
    g = ctl.place_pd(model, want, T)
    _, den = ctl.joint_closed_loop(model, g, T)
    np.testing.assert_allclose(
        np.polyval(den, want), 0.0, atol=1e-12, err_msg="closed-loop characteristic at the placed poles"
    )


def _identify_case(joint: str, seed: int, noise: float = 0.01):
    model = ctl.TABLE_6_2[joint][0]
    _, u = ctl.chirp_signal(T, 20.0, 0.1, 10.0)
    y0 = ctl.simulate_joint(model, u, T)
    sigma = noise * np.sqrt(np.mean(y0**2))
    y = y0 + sigma * np.random.default_rng(seed).standard_normal(y0.size)
    return model, u, y, sigma


@pytest.mark.parametrize("joint", JOINTS)
def test_chirp_identification_recovers_the_identifiable_parameters(joint):
    model, u, y, sigma = _identify_case(joint, seed=JOINTS.index(joint))
    for x0 in (ctl.JointModel(200.0, 30.0, 5.0), ctl.JointModel(320.0, 300.0, 80.0)):
        fit = ctl.identify_joint(u, y, T, x0=x0)
        np.testing.assert_allclose(fit.model.K, model.K, rtol=0.02, err_msg=f"{joint}: K")
        np.testing.assert_allclose(
            fit.model.slow_time_constant_sum, model.slow_time_constant_sum, rtol=0.02, err_msg=f"{joint}: 2ζ/ω_n"
        )
        assert fit.rms <= 1.01 * sigma, f"{joint}: residual {fit.rms:.3e} vs noise {sigma:.3e}"


def test_omega_n_and_zeta_are_not_identifiable_from_4ms_samples():
    """ζ ≫ 1: one slow pole (τ_s ≈ 2ζ/ω_n ≈ 1 s), one sub-sample pole (τ_f ≈ 1/ω_n²)."""
    for joint in JOINTS:
        model, u, y, sigma = _identify_case(joint, seed=10)
        crb = ctl.identifiability(model, u, sigma, T)
        assert crb.tau_fast_over_T < 0.15, f"{joint}: τ_f / T = {crb.tau_fast_over_T:.3f}"
        assert crb.rel_std["K"] < 0.002 and crb.rel_std["2zeta/omega_n"] < 0.002, f"{joint}: {crb.rel_std}"
        assert crb.rel_std["omega_n"] > 0.1 and crb.rel_std["zeta"] > 0.1, f"{joint}: ω_n, ζ bounds {crb.rel_std}"
    # profile: hold ω_n at half / twice its value — the fit is as good and K, 2ζ/ω_n do not move
    model, u, y, sigma = _identify_case("A2", seed=11)
    free = ctl.identify_joint(u, y, T)
    for f in (0.5, 2.0):
        prof = ctl.profile_omega_n(u, y, f * model.omega_n, T)
        assert prof.rms <= free.rms * (1 + 1e-3), f"ω_n x{f}: RMS {prof.rms:.4e} vs free {free.rms:.4e}"
        np.testing.assert_allclose(prof.model.K, model.K, rtol=0.02, err_msg=f"K with ω_n x{f}")
        np.testing.assert_allclose(
            prof.model.slow_time_constant_sum, model.slow_time_constant_sum, rtol=0.02, err_msg=f"2ζ/ω_n with ω_n x{f}"
        )
        assert abs(prof.model.zeta / model.zeta - f) < 0.05 * f, "ζ follows ω_n along the ridge ζ/ω_n = const"


def test_second_order_model_function():
    num, den = ctl.second_order_model(0.120, 0.05)
    t = np.linspace(0, 0.6, 60001)
    _, y = scipy.signal.step((num, den), T=t)
    info = ctl.step_info(t, y, final=1.0)
    np.testing.assert_allclose(
        [info.overshoot, info.settling_time], [0.05, 0.120], rtol=1e-4, err_msg="model function spec"
    )


def test_drill_kinematics_jacobian_and_ik():
    kin = ctl.DrillKinematics()
    J0 = kin.jacobian(np.zeros(3))
    l2, l3, l4 = kin.l2, kin.l3, kin.l4
    np.testing.assert_allclose(J0, [[l2 - l4, -l4, -l4], [-l3, -l3, 0.0]], atol=1e-15, err_msg="Eq 6.6 at q0 = 0")
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.4, 0.4, (20, 3))
    h = 1e-7
    fd = np.stack([(kin.fk(q + h * e) - kin.fk(q - h * e)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(kin.jacobian(q), fd, atol=1e-7, err_msg="Jacobian vs central differences")
    q_ik = kin.ik(kin.fk(q), q.sum(-1))
    np.testing.assert_allclose(q_ik, q, atol=1e-12, err_msg="IK round trip")


def test_tip_deviation_fig_6_11_claims():
    t, d = ctl.depth_chirp(duration=6.0, dt=1e-3)
    M = ctl.second_order_model(0.120, 0.05)
    slow = ctl.second_order_model(0.121, 0.05)
    equal = ctl.simulate_tip_deviation(t, d, [M, M, M])
    np.testing.assert_allclose(
        equal.tip_ref[:, 0], equal.tip_ref[0, 0], atol=1e-12, err_msg="references stay on the axis"
    )
    lat = {}
    for i, n in enumerate(("A2", "A3", "A5")):
        loops = [M, M, M]
        loops[i] = slow
        r = ctl.simulate_tip_deviation(t, d, loops)
        lat[n] = np.max(np.abs(r.lateral - equal.lateral))  # the part caused by the unequal joint
        assert lat[n] > 1e-12, f"{n} slowed by 1 ms must move the tip off the axis"
    axial = np.max(np.abs(equal.axial))
    assert equal.max_lateral < 1e-3 * axial, (
        f"equal joints: lateral {equal.max_lateral:.2e} m vs axial lag {axial:.2e} m"
    )
    assert lat["A3"] > 10 * equal.max_lateral and lat["A5"] > 10 * equal.max_lateral, (
        f"{lat}, equal {equal.max_lateral:.2e}"
    )
    assert lat["A2"] < 0.1 * min(lat["A3"], lat["A5"]), f"A2 must matter least: {lat}"
    # discrete designed loops (Table 6.2 design) run on the RSI grid as dlti
    loops = []
    for n in ("A2", "A3", "A5"):
        g = ctl.design_pd(ctl.TABLE_6_2[n][0], ctl.JOINT_SETTLING_TARGETS[n]).gains
        num, den = ctl.joint_closed_loop(ctl.TABLE_6_2[n][0], g, T)
        loops.append(scipy.signal.dlti(np.trim_zeros(num, "f"), den, dt=T))
    tt, dd = ctl.depth_chirp(duration=6.0, dt=T)
    rsi = ctl.simulate_tip_deviation(tt, dd, loops)
    assert rsi.max_lateral > equal.max_lateral  # A2 at 180 ms differs from A3/A5 at 120 ms


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="JointModel.zeta"):
        ctl.JointModel(250.0, 50.0, -1.0)
    with pytest.raises(ValueError, match="T"):
        ctl.discretize_joint(ctl.TABLE_6_2["A2"][0], T=0.0)
    with pytest.raises(ValueError, match="settling_time"):
        ctl.design_pd(ctl.TABLE_6_2["A3"][0], 0.03)
    with pytest.raises(ValueError, match="poles"):
        ctl.place_pd(ctl.TABLE_6_2["A3"][0], [0.5, 0.6, 0.7])
    with pytest.raises(ValueError, match="loops"):
        ctl.simulate_tip_deviation(np.arange(3.0), np.zeros(3), [None, None])
    with pytest.raises(ValueError, match="f0, f1"):
        ctl.chirp_signal(T, 1.0, 10.0, 200.0)
