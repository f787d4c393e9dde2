"""Stability analysis (§3.3): K_f,max against a brute-force eigenvalue scan + bisection, the §3.3 claims
as numbers, PT2 design (Eq 3.34) against scipy step responses, and the adjusted loop against an ODE."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

import controllers as ctl


def _max_real(p: ctl.ContactParams, K) -> np.ndarray:
    """Spectral abscissa of the independent state-space build (mass/spring/damper matrices + eig)."""
    return np.linalg.eigvals(ctl.contact_state_space(p, K).A).real.max(-1)


def _brute_force_kf_max(p: ctl.ContactParams, lo=1e-3, hi=1e5, n=3000, iters=60) -> np.ndarray:
    """First loss of stability on a log grid, refined by bisection (eigenvalues only)."""
    B = p.batch_shape[0]
    grid = np.geomspace(lo, hi, n)
    a = _max_real(p[:, None], grid[None, :])  # (B, n)
    unstable = a >= 0
    first = np.where(unstable.any(1), unstable.argmax(1), -1)
    out = np.full(B, np.inf)
    for b in range(B):
        if first[b] <= 0:
            continue
        k0, k1 = grid[first[b] - 1], grid[first[b]]
        for _ in range(iters):
            km = np.sqrt(k0 * k1)
            if _max_real(p[b], km) < 0:
                k0 = km
            else:
                k1 = km
        out[b] = np.sqrt(k0 * k1)
    return out


@pytest.mark.parametrize("n_springs", [2, 4])
def test_kf_max_equals_brute_force_for_thesis_cases(n_springs):
    cases = ctl.thesis_contact_cases(n_springs)
    p = ctl.ContactParams.stack(list(cases.values()) + list(ctl.sensor_stiffness_cases(n_springs).values()))
    got = ctl.kf_max(p).K_max
    ref = _brute_force_kf_max(p)
    np.testing.assert_allclose(
        got, ref, rtol=1e-7, err_msg=f"K_f,max vs eigenvalue scan + bisection ({n_springs} springs)"
    )


def test_kf_max_batched_thousands_in_one_call(random_contact_params):
    rng = np.random.default_rng(0)
    n = 3000
    p = random_contact_params(n, rng)
    gm = ctl.kf_max(p)
    k = gm.K_max
    assert k.shape == (n,) and np.all(k > 0)
    fin = np.isfinite(k)
    below = _max_real(p, np.where(fin, k * (1 - 1e-7), 1.0))
    above = _max_real(p, np.where(fin, k * (1 + 1e-7), 1.0))
    assert np.all(below[fin] < 0), "some K_f,max is not stable just below"
    assert np.all(above[fin] > 0), "some K_f,max is not unstable just above"
    # Sets reported unbounded are stable far beyond the scanned range.
    if np.any(~fin):
        assert np.all(_max_real(p[~fin], 1e6) < 0)
    idx = rng.choice(n, 25, replace=False)
    np.testing.assert_allclose(k[idx], _brute_force_kf_max(p[idx]), rtol=1e-7, err_msg="random subset vs brute force")
    # Conditional stability: the reported intervals agree with a dense eigenvalue scan.
    cond = np.nonzero(gm.conditional)[0][:10]
    for b in cond:
        grid = np.geomspace(
            1e-3, 10 * np.nanmax(np.where(np.isfinite(gm.boundaries[b]), gm.boundaries[b], np.nan)), 4000
        )
        stable = _max_real(p[b], grid) < 0
        expect = np.zeros_like(stable)
        for lo, hi in gm.intervals(b):
            expect |= (grid > lo) & (grid < hi)
        near = np.min(np.abs(grid[:, None] / gm.boundaries[b][np.isfinite(gm.boundaries[b])][None, :] - 1), 1) < 1e-6
        assert np.array_equal(stable[~near], expect[~near]), f"stable intervals of set {b}: {gm.intervals(b)}"


@pytest.mark.parametrize("n_springs", [2, 4])
def test_section_3_3_claims(n_springs):
    """Stiffer and slower robots widen the stable gain range; a stiffer sensor moves the poles left and up."""
    cases = ctl.thesis_contact_cases(n_springs)
    k = {name: float(ctl.kf_max(p).K_max) for name, p in cases.items()}
    assert k["stiffer"] > k["matched"] > k["softer"], f"K_f,max vs robot stiffness: {k}"
    assert k["slower"] > k["matched"] > k["faster"], f"K_f,max vs robot response time: {k}"
    # sweeps: monotone over a finer range of ratios (one batched call each)
    e = cases["matched"]
    K_e, m_e, b_e = float(e.K_e), float(e.m_e), float(e.b_e)
    w_e, z_e = np.sqrt(K_e / m_e), b_e / (2 * np.sqrt(K_e * m_e))
    r = np.geomspace(0.25, 4.0, 25)
    k_stiff = ctl.kf_max(ctl.ContactParams.from_impedance(r * K_e, w_e, z_e, m_e, K_e, b_e)).K_max
    k_speed = ctl.kf_max(ctl.ContactParams.from_impedance(K_e, r * w_e, z_e, m_e, K_e, b_e)).K_max
    assert np.all(np.diff(k_stiff) > 0), f"K_f,max must grow with K_r/K_e: {k_stiff}"
    assert np.all(np.diff(k_speed) < 0), f"K_f,max must fall as the robot gets faster: {k_speed}"

    # Root-locus reading of §3.3 (Fig 3.11): at a common gain the dominant pair of a stiffer or slower
    # robot sits closer to the origin ("slower") with a smaller imaginary part ("less oscillatory").
    names = list(cases)
    batch = ctl.ContactParams.stack(list(cases.values()))
    for K_f in (0.5, 1.0, 2.0, 5.0):
        dom = dict(zip(names, ctl.dominant_pair(ctl.closed_loop_poles(batch, K_f)), strict=True))
        for robot in ("stiffer", "slower"):
            assert abs(dom[robot].real) < abs(dom["matched"].real), f"K_f={K_f}: {robot} is not slower: {dom}"
            assert abs(dom[robot].imag) < abs(dom["matched"].imag), f"K_f={K_f}: {robot} is not less oscillatory: {dom}"
        for robot in ("softer", "faster"):
            assert abs(dom[robot].imag) > abs(dom["matched"].imag), f"K_f={K_f}: {robot}: {dom}"

    sens = ctl.ContactParams.stack(list(ctl.sensor_stiffness_cases(n_springs).values()))
    K_s = sens.K_s
    assert np.all(np.diff(K_s) > 0)
    for K_f in (0.5, 1.0, 2.0, 5.0):
        poles = ctl.closed_loop_poles(sens, K_f)
        dom = ctl.dominant_pair(poles)
        assert np.all(np.diff(dom.real) < 0), f"K_f={K_f}: dominant pair must move left with K_s: {dom}"
        assert np.all(np.diff(np.abs(dom.imag)) > 0), f"K_f={K_f}: dominant pair's |Im| must grow with K_s: {dom}"
        assert np.all(np.diff(poles.real.max(-1)) < 0), f"K_f={K_f}: spectral abscissa must fall with K_s"


def test_root_locus_structure():
    p = ctl.ContactParams.stack(list(ctl.thesis_contact_cases(2).values()))
    loc = ctl.root_locus(p, n=200)
    assert loc.poles.shape == (5, 200, 6) and loc.zeros.shape == (5, 3)
    np.testing.assert_allclose(
        np.sort_complex(loc.poles[:, 0]),
        np.sort_complex(loc.open_loop_poles),
        rtol=1e-12,
        err_msg="K_f = 0 gives the open-loop poles",
    )
    # three branches end at the three zeros, three go to infinity
    far = ctl.closed_loop_poles(p, 1e9)
    for b in range(5):
        d = np.min(np.abs(far[b][:, None] - loc.zeros[b][None, :]), 0)
        assert np.all(d < 1e-3 * np.abs(loc.zeros[b])), f"case {b}: branches must approach the zeros {loc.zeros[b]}"
    # at K_f,max a pair sits on the imaginary axis at the reported crossing frequency
    gm = ctl.kf_max(p)
    pm = loc.poles_at_max
    i = np.argmax(pm.real, -1)
    np.testing.assert_allclose(
        np.take_along_axis(pm.real, i[:, None], 1)[:, 0],
        0.0,
        atol=1e-6 * float(gm.omega.max()),
        err_msg="Re at K_f,max",
    )
    np.testing.assert_allclose(
        np.abs(np.take_along_axis(pm.imag, i[:, None], 1)[:, 0]), gm.omega, rtol=1e-8, err_msg="crossing ω"
    )


@pytest.mark.parametrize("overshoot, settling", [(0.05, 0.12), (0.2, 0.5), (0.0, 0.3)])
def test_pt2_design_matches_scipy_step(overshoot, settling):
    zeta, w = ctl.pt2_from_spec(overshoot, settling)
    t = np.linspace(0.0, 4 * settling, 400001)
    _, y = scipy.signal.step(([w * w], [1, 2 * zeta * w, w * w]), T=t)
    info = ctl.step_info(t, y, final=1.0)
    np.testing.assert_allclose(info.overshoot, overshoot, atol=1e-6, err_msg="overshoot of the designed PT2")
    np.testing.assert_allclose(info.settling_time, settling, rtol=1e-5, err_msg="t_1% of the designed PT2")
    m, b = ctl.pt2_impedance(4000.0, zeta, w)
    s = np.array([0.3 + 2j, -1 + 40j])
    np.testing.assert_allclose(
        1 / (m * s**2 + b * s + 4000.0),
        (w * w / (s**2 + 2 * zeta * w * s + w * w)) / 4000.0,
        rtol=1e-12,
        err_msg="Eq 3.34",
    )
    np.testing.assert_allclose(
        ctl.impedance_from_spec(4000.0, overshoot, settling), (m, b), rtol=1e-12, err_msg="impedance_from_spec"
    )


def test_adjusted_loop_against_time_domain_interconnection():
    p = ctl.thesis_contact_cases(2)["matched"].replace(K_s=2e5, b_s=50.0)
    K_f = 1.5
    t = np.linspace(0.0, 1.0, 5001)
    m_r, b_r, b_1, K_r = (float(getattr(p, f)) for f in ("m_r", "b_r", "b_1", "K_r"))
    m_e, K_s, b_s, K_e, b_e = (float(getattr(p, f)) for f in ("m_e", "K_s", "b_s", "K_e", "b_e"))

    def rhs(tt, z):  # robot impedance driven by the force error + Eq 3.35
        xr, vr, xe, ve = z
        Fc = K_s * (xr - xe)  # the sensor reads its spring deflection (Eq 3.31, 3.37): F_c = -F_s
        ar = (K_f * (1.0 - Fc) - (b_r + b_1) * vr - K_r * xr) / m_r
        ae = (-K_s * (xe - xr) - b_s * (ve - vr) - K_e * xe - b_e * ve) / m_e
        return [vr, ar, ve, ae]

    ref = scipy.integrate.solve_ivp(rhs, (0, 1), np.zeros(4), t_eval=t, method="Radau", rtol=1e-11, atol=1e-15)
    Fc = K_s * (ref.y[0] - ref.y[2])
    _, y = scipy.signal.step(ctl.adjusted_loop_tf(p, K_f).item(), T=t)
    assert np.sqrt(np.mean((y - Fc) ** 2)) < 1e-6, "adjusted loop step vs interconnected ODE"
    np.testing.assert_allclose(
        y[-1], K_f * K_s * K_e / (K_r * (K_s + K_e) + K_f * K_s * K_e), rtol=1e-3, err_msg="DC gain"
    )


def test_gain_margin_generic_and_batched_shapes():
    # den + K num = s³ + 3s² + 3s + 1 + K: Routh gives K_max = 8, crossing at ω = √3.
    gm = ctl.gain_margin(np.array([1.0]), np.array([1.0, 3.0, 3.0, 1.0]))
    np.testing.assert_allclose(gm.K_max, 8.0, rtol=1e-12, err_msg="Routh-Hurwitz K_max of (s+1)^3")
    np.testing.assert_allclose(gm.omega, np.sqrt(3.0), rtol=1e-12, err_msg="crossing frequency")
    p = ctl.ContactParams.from_impedance(
        np.geomspace(1e3, 1e4, 4)[:, None], np.geomspace(10, 80, 3), 0.3, 2.0, 4000.0, 40.0
    )
    assert ctl.kf_max(p).K_max.shape == (4, 3)
    assert ctl.root_locus(p[0], n=20).poles.shape == (3, 20, 6)


def test_step_info_on_first_order_response():
    t = np.linspace(0, 1, 100001)
    y = 2.0 * (1 - np.exp(-t / 0.1))
    info = ctl.step_info(t, y, final=2.0)
    np.testing.assert_allclose(info.settling_time, 0.1 * np.log(100), rtol=1e-6, err_msg="t_1% of a PT1")
    np.testing.assert_allclose(info.rise_time, 0.1 * np.log(9), rtol=1e-3, err_msg="10-90 % rise of a PT1")
    assert info.overshoot == 0.0


def test_plots_write_png(tmp_path):
    p = ctl.ContactParams.stack(list(ctl.thesis_contact_cases(2).values())[:2])
    f = ctl.plot_root_locus(ctl.root_locus(p, n=30), ["a", "b"], tmp_path / "rl.png")
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    f = ctl.plot_step_responses(np.arange(3.0), np.ones((2, 3)), ["a", "b"], tmp_path / "s.png", "t", "y")
    assert f.stat().st_size > 1000


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="overshoot"):
        ctl.pt2_from_spec(1.5, 0.1)
    with pytest.raises(ValueError, match="settling_time"):
        ctl.pt2_from_spec(0.05, -1.0)
    with pytest.raises(ValueError, match="proper"):
        ctl.gain_margin(np.ones(4), np.ones(3))
    with pytest.raises(ValueError, match="gains"):
        ctl.root_locus(ctl.thesis_contact_cases(2)["matched"], gains=np.array([-1.0, 2.0]))
    with pytest.raises(ValueError, match="labels"):
        loc = ctl.root_locus(ctl.ContactParams.stack(list(ctl.thesis_contact_cases(2).values())), n=10)
        ctl.plot_root_locus(loc, ["only one"], "/tmp/never.png")
