"""The 3-mass contact model (Eq 3.18–3.37) against independent references: the dynamic-stiffness matrix,
numpy eigenvalues, scipy.signal step responses and scipy.integrate on the raw ODEs."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize
import scipy.signal

import controllers as ctl


def _matrices(p: ctl.ContactParams, i: int):
    """Mass, damping, stiffness matrices of Eq 3.18–3.20 written out by hand (element i)."""
    g = {
        f: float(np.asarray(getattr(p, f)).reshape(-1)[i])
        for f in ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")
    }
    M = np.diag([g["m_r"], g["m_s"], g["m_e"]])
    B = np.array(
        [
            [g["b_r"] + g["b_1"], -g["b_r"], 0],
            [-g["b_r"], g["b_r"] + g["b_s"], -g["b_s"]],
            [0, -g["b_s"], g["b_s"] + g["b_e"]],
        ]
    )
    K = np.array(
        [[g["K_r"], -g["K_r"], 0], [-g["K_r"], g["K_r"] + g["K_s"], -g["K_s"]], [0, -g["K_s"], g["K_s"] + g["K_e"]]]
    )
    return M, B, K, g


def _match(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reorder b to a by optimal assignment (independent of any sorting convention)."""
    _, col = scipy.optimize.linear_sum_assignment(np.abs(a[:, None] - b[None, :]))
    return b[col]


def test_polynomials_equal_dynamic_stiffness_determinant_and_solution(random_contact_params):
    p = random_contact_params(50, 1)
    P = ctl.contact_polynomials(p)
    assert P.D6.shape == (50, 7) and P.N4.shape == (50, 5) and P.N3.shape == (50, 4) and P.N2.shape == (50, 3)
    rng = np.random.default_rng(2)
    for i in range(50):
        M, B, K, _ = _matrices(p, i)
        for s in rng.normal(size=3) * 50 + 1j * rng.normal(size=3) * 200:
            Z = M * s * s + B * s + K
            D6 = np.polyval(P.D6[i], s)
            np.testing.assert_allclose(D6, np.linalg.det(Z), rtol=1e-9, err_msg=f"D6 != det(Ms²+Bs+K), set {i}")
            x = np.linalg.solve(Z, [1.0, 0.0, 0.0])  # response to a unit force on the robot mass
            got = np.array([np.polyval(P.N4[i], s), np.polyval(P.N3[i], s), np.polyval(P.N2[i], s)]) / D6
            np.testing.assert_allclose(got, x, rtol=1e-8, err_msg=f"N4/N3/N2 over D6 != Z(s)^-1 e1, set {i}")


@pytest.mark.parametrize("K_f", [0.0, 1.0, 10.0])
def test_closed_loop_poles_equal_state_space_eigenvalues(K_f):
    p = ctl.ContactParams.stack(
        list(ctl.thesis_contact_cases(2).values()) + list(ctl.sensor_stiffness_cases(4).values())
    )
    poles = ctl.closed_loop_poles(p, K_f)
    for i in range(p.batch_shape[0]):
        M, B, K, g = _matrices(p, i)
        # Independent build: F = K_f (F_d - K_s (x_s - x_e)) moved into the stiffness matrix by hand.
        Kc = K.copy()
        Kc[0, 1] += K_f * g["K_s"]
        Kc[0, 2] -= K_f * g["K_s"]
        A = np.block([[np.zeros((3, 3)), np.eye(3)], [-np.linalg.solve(M, Kc), -np.linalg.solve(M, B)]])
        ev = np.linalg.eigvals(A)
        np.testing.assert_allclose(_match(ev, poles[i]), ev, rtol=1e-8, err_msg=f"poles vs eig(A), case {i}, K_f={K_f}")
    # the library's own state space has the same spectrum
    ss = ctl.contact_state_space(p, K_f)
    ev = np.linalg.eigvals(ss.A)
    for i in range(p.batch_shape[0]):
        np.testing.assert_allclose(_match(ev[i], poles[i]), ev[i], rtol=1e-8, err_msg=f"contact_state_space, case {i}")


def test_closed_loop_poles_match_eig_for_a_random_batch(random_contact_params):
    p = random_contact_params(500, 3)
    K_f = np.random.default_rng(4).uniform(0, 20, 500)
    poles = ctl.closed_loop_poles(p, K_f)
    ev = np.linalg.eigvals(ctl.contact_state_space(p, K_f).A)
    worst = max(np.max(np.abs(_match(ev[i], poles[i]) - ev[i]) / np.abs(ev[i])) for i in range(500))
    assert worst < 1e-8, f"largest relative pole error {worst:.2e} over 500 random sets"


def test_step_responses_match_scipy_transfer_functions():
    cases = ctl.thesis_contact_cases(2)
    p = ctl.ContactParams.stack(list(cases.values()))
    t = np.linspace(0.0, 1.0, 10001)
    step = 7.0
    open_ = ctl.simulate_contact(p, t, step)  # open loop: robot force step
    K_f = 0.5 * ctl.kf_max(p).K_max
    closed = ctl.simulate_contact(p, t, step, K_f=K_f)  # closed loop: force-reference step
    tfs = ctl.contact_transfer_functions(p)
    for i, name in enumerate(cases):
        for key, sim in (("x_r", open_.x_r), ("x_e", open_.x_e), ("F_s", open_.F_s)):
            _, ref = scipy.signal.step(tfs[key].item(i), T=t)
            rms = np.sqrt(np.mean((sim[i] - step * ref) ** 2))
            assert rms < 1e-6 * step * np.max(np.abs(ref)), f"{name} open-loop {key}: RMS {rms:.3e}"
        _, ref = scipy.signal.step(ctl.closed_loop_tf(p, K_f, "F_s").item(i), T=t)
        rms = np.sqrt(np.mean((closed.F_s[i] - step * ref) ** 2))
        assert rms < 1e-6 * step, f"{name} closed-loop F_s/F_d: RMS {rms:.3e} of a step of {step}"
        np.testing.assert_allclose(
            closed.F_s[i, -1], step * K_f[i] / (1 + K_f[i]), rtol=2e-3, err_msg="DC gain K_f/(1+K_f)"
        )


def test_foh_simulation_matches_raw_ode_integration():
    p = ctl.thesis_contact_cases(4)["softer"]
    M, B, K, _ = _matrices(ctl.ContactParams.stack([p]), 0)
    t = np.linspace(0.0, 0.5, 5001)
    F = lambda tt: 20.0 * np.sin(2 * np.pi * 7.0 * tt) + 5.0 * tt  # noqa: E731

    def rhs(tt, z):
        x, v = z[:3], z[3:]
        return np.concatenate([v, np.linalg.solve(M, np.array([F(tt), 0, 0]) - B @ v - K @ x)])

    ref = scipy.integrate.solve_ivp(rhs, (0, t[-1]), np.zeros(6), t_eval=t, method="Radau", rtol=1e-11, atol=1e-14)
    sim = ctl.simulate_contact(p, t, F(t), hold="foh")
    scale = np.max(np.abs(ref.y[:3]))
    np.testing.assert_allclose(
        sim.state[:, :3].T, ref.y[:3], atol=2e-6 * scale, err_msg="FOH simulation vs Radau on Eq 3.18-3.20"
    )


def test_adjusted_model_eq_3_37_against_eq_3_35_integration():
    p = ctl.thesis_contact_cases(2)["matched"].replace(K_s=5e4, b_s=30.0)  # soft enough to see the dynamics
    t = np.linspace(0.0, 0.4, 20001)  # fine grid: lsim/FOH interpolate the input linearly
    xr = lambda tt: 1e-3 * np.sin(2 * np.pi * 5 * tt) ** 2  # noqa: E731
    vr = lambda tt: 1e-3 * 2 * np.pi * 5 * np.sin(4 * np.pi * 5 * tt)  # noqa: E731
    m_e, K_s, b_s, K_e, b_e = (float(getattr(p, f)) for f in ("m_e", "K_s", "b_s", "K_e", "b_e"))

    def rhs(tt, z):  # Eq 3.35 verbatim
        xe, ve = z
        return [ve, (-K_s * (xe - xr(tt)) - b_s * (ve - vr(tt)) - K_e * xe - b_e * ve) / m_e]

    ref = scipy.integrate.solve_ivp(rhs, (0, t[-1]), [0, 0], t_eval=t, method="Radau", rtol=1e-11, atol=1e-15)
    F_ref = K_s * (ref.y[0] - xr(t))
    tf = ctl.adjusted_transfer_functions(p)
    _, F_tf, _ = scipy.signal.lsim(tf["F_s"].item(), xr(t), t)
    np.testing.assert_allclose(F_tf, F_ref, atol=1e-6 * np.max(np.abs(F_ref)), err_msg="Eq 3.37 (with m_e) vs Eq 3.35")
    # The printed Eq 3.37 has m_s in the denominator; that version does not match Eq 3.35.
    num, den = tf["F_s"].item()
    wrong = scipy.signal.lsim((num, [float(p.m_s), den[1], den[2]]), xr(t), t)[1]
    assert np.max(np.abs(wrong - F_ref)) > 1e-2 * np.max(np.abs(F_ref)), "the m_s typo would go unnoticed"
    # the state-space realization agrees as well
    sys = ctl.DiscreteLTI(ctl.adjusted_state_space(p), t[1] - t[0], hold="foh")
    _, Y = sys.simulate(xr(t)[:, None])
    np.testing.assert_allclose(Y[:, 1], F_ref, atol=1e-6 * np.max(np.abs(F_ref)), err_msg="adjusted_state_space")
    np.testing.assert_allclose(Y[:, 0], ref.y[0], atol=1e-6 * np.max(np.abs(ref.y[0])), err_msg="x_e")


def test_discrete_lti_torch_step_equals_numpy(random_contact_params):
    torch = pytest.importorskip("torch")
    p = random_contact_params(8, 5)
    sys = ctl.DiscreteLTI(ctl.contact_state_space(p, 2.0), 1e-4)
    tsys = sys.to_torch("cpu")
    x = np.zeros((8, 6))
    xt = torch.zeros(8, 6, dtype=torch.float64)
    for k in range(50):
        u = np.full((8, 1), np.sin(0.1 * k))
        x, y = sys.step(x, u)
        xt, yt = tsys.step(xt, torch.as_tensor(u))
    np.testing.assert_allclose(xt.numpy(), x, rtol=1e-12, atol=1e-18, err_msg="torch vs numpy stepping")
    np.testing.assert_allclose(yt.numpy(), y, rtol=1e-12, atol=1e-15, err_msg="torch vs numpy outputs")


def test_params_broadcast_index_stack_and_environment_simulator():
    p = ctl.ContactParams.from_impedance(
        np.array([1e3, 2e3, 4e3])[:, None], np.array([10.0, 20.0]), 0.5, 2.0, 4000.0, 40.0
    )
    assert p.batch_shape == (3, 2)
    assert ctl.contact_polynomials(p).D6.shape == (3, 2, 7)
    assert p[1, 0].batch_shape == ()
    np.testing.assert_allclose(p[2, 1].m_r, 4e3 / 20.0**2, err_msg="m_r = K_r/ω²")
    np.testing.assert_allclose(p[2, 1].b_r, 2 * 0.5 * 4e3 / 20.0, err_msg="b_r = 2ζK_r/ω")
    s = ctl.ContactParams.stack([p[0, 0], p[1, 1]])
    assert s.batch_shape == (2,)
    m_e, K_e, b_e = ctl.environment_simulator([2, 4])
    np.testing.assert_allclose(K_e, [4000.0, 8000.0], err_msg="N springs in parallel")
    np.testing.assert_allclose(m_e, [2.0, 2.0], err_msg="plate mass")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"m_r": 0.0}, "m_r"),
        ({"K_s": -1.0}, "K_s"),
        ({"b_e": np.nan}, "b_e"),
        ({"K_r": np.ones(3), "K_e": np.ones(4)}, "broadcast"),
    ],
)
def test_params_reject_bad_values(kwargs, match):
    base = dict(m_r=1.0, K_r=1e3, b_r=10.0, m_s=0.2, K_s=1e6, b_s=10.0, m_e=1.0, K_e=1e3, b_e=10.0)
    with pytest.raises(ValueError, match=match):
        ctl.ContactParams(**{**base, **kwargs})


def test_bad_inputs_raise():
    p = ctl.thesis_contact_cases(2)["matched"]
    with pytest.raises(ValueError, match="K_f"):
        ctl.closed_loop_tf(p, -1.0)
    with pytest.raises(ValueError, match="uniform"):
        ctl.simulate_contact(p, np.array([0.0, 0.1, 0.3]), 1.0)
    with pytest.raises(ValueError, match="output"):
        ctl.closed_loop_tf(p, 1.0, output="x_q")
    with pytest.raises(ValueError, match="n_springs"):
        ctl.environment_simulator(0)
    with pytest.raises(ValueError, match="leading coefficient"):
        ctl.poly_roots(np.array([0.0, 1.0, 2.0]))
