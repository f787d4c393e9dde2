"""Virtual-pen calibration (Eq 4.4–4.8) on simulated recordings: acceptance bars of issue 7 and references."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.optimize

import cfw_learn as cl
from cfw_learn import pbd


@pytest.fixture(scope="module")
def pen():
    return pbd.point_pen(mount_error_deg=30.0)


def test_tip_pose_eq43_and_point_eq49(pen):
    T = pbd.simulate_pivot(pen, 5, seed=0)
    P = pbd.tip_poses(T, pen)
    np.testing.assert_allclose(P, np.einsum("nij,jk->nik", T, pen), atol=1e-15, err_msg="T_0^P = T_0^I T_I^P")
    p7 = pbd.tip_points(T, pen)
    np.testing.assert_allclose(p7[:, :3], P[:, :3, 3], atol=1e-15, err_msg="Eq 4.9 position")
    np.testing.assert_allclose(cl.pose7_to_matrix(p7), P, atol=1e-12, err_msg="Eq 4.9 quaternion xyzw")
    np.testing.assert_allclose(P[:, :3, 3], np.broadcast_to([0.4, 0.1, 0.0], (5, 3)), atol=1e-12, err_msg="fixed tip")


def test_pivot_noise_free_table42(pen):
    """Acceptance: noise-free pivot RMS <= 1e-3 mm (thesis 1.7e-4 mm), Nelder-Mead from no prior and from lstsq."""
    T = pbd.simulate_pivot(pen, 120, seed=1)
    ref = scipy.optimize.least_squares(
        lambda x: (T[:, :3, :3] @ x[:3] + T[:, :3, 3] - x[3:]).ravel(), np.zeros(6), xtol=1e-15, ftol=1e-15
    ).x
    for init in ("zero", "lstsq"):
        r = pbd.pivot_calibration(T, init=init)
        assert r.stats_mm["rms"] <= 1e-3, (init, r.stats_mm)
        np.testing.assert_allclose(r.p_I, pen[:3, 3], atol=1e-9, err_msg=f"tip vs truth, init={init}")
        np.testing.assert_allclose(r.p_0, [0.4, 0.1, 0.0], atol=1e-9, err_msg="pivot point")
    np.testing.assert_allclose(r.p_I_lstsq, ref[:3], atol=1e-10, err_msg="closed form vs scipy least_squares")
    np.testing.assert_allclose(r.T_I_P[:3, :3], np.eye(3), err_msg="pivot calibration keeps identity rotation")


def test_pivot_noisy_with_outliers_rejects_them(pen):
    noise = pbd.MocapNoise(1.5e-4, 0.25, outlier_fraction=0.08, outlier_pos_m=0.05)
    rng = np.random.default_rng(3)
    T_true = pbd.simulate_pivot(pen, 200, slip_m=1e-4, seed=rng)
    T, out = pbd.perturb_poses(T_true, noise, seed=rng)
    r = pbd.pivot_calibration(T)
    assert out.sum() > 5
    assert not (r.inliers & out).any(), "every gross outlier (5 cm jump) is rejected"
    assert np.linalg.norm(r.p_I - pen[:3, 3]) < 0.5e-3
    naive = pbd.pivot_calibration(T, method="lstsq", outlier_k=None)
    assert np.linalg.norm(naive.p_I - pen[:3, 3]) > np.linalg.norm(r.p_I - pen[:3, 3])


def _normal_matrix_condition(T: np.ndarray) -> float:
    """Reference: cond of ``[R_i  −I]`` from the eigenvalues of its normal matrix, assembled by sums."""
    R, n = T[:, :3, :3], len(T)
    S = R.sum(axis=0)
    M = np.block([[n * np.eye(3), -S.T], [-S, n * np.eye(3)]])
    ev = np.linalg.eigvalsh(M)
    return float(np.sqrt(ev[-1] / ev[0]))


@pytest.mark.parametrize("seed", range(3))
def test_pivot_narrow_cone_warns_with_condition(pen, seed):
    """A ±3° tilt cone with mocap-like noise leaves the tip millimetres off: it must warn and say how badly."""
    T = pbd.simulate_pivot(pen, 200, cone_deg=(3.0, 3.0), slip_m=1e-4, noise=pbd.MocapNoise.mocap_like(), seed=seed)
    with pytest.warns(UserWarning, match="poorly conditioned: condition number"):
        r = pbd.pivot_calibration(T)
    np.testing.assert_allclose(r.condition, _normal_matrix_condition(T[r.inliers]), rtol=1e-9, err_msg="condition")
    assert r.condition > 40
    assert np.linalg.norm(r.p_I - pen[:3, 3]) > 2e-3, "the error the warning is about"


@pytest.mark.parametrize("seed", range(3))
def test_pivot_wide_cone_no_warning(pen, seed):
    T = pbd.simulate_pivot(pen, 200, cone_deg=(30.0, 30.0), slip_m=1e-4, noise=pbd.MocapNoise.mocap_like(), seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = pbd.pivot_calibration(T)
    np.testing.assert_allclose(r.condition, _normal_matrix_condition(T[r.inliers]), rtol=1e-9, err_msg="condition")
    assert r.condition < 6
    assert np.linalg.norm(r.p_I - pen[:3, 3]) < 0.5e-3


def test_pivot_condition_threshold_and_line_pen_phase1(pen):
    T = pbd.simulate_pivot(pen, 100, cone_deg=(3.0, 3.0), spin_deg=10.0, seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ph1 = pbd.line_pen_phase1(T, T)  # poorly conditioned by construction; phase 2 corrects it: no warning
        pbd.pivot_calibration(T, max_condition=None)
    assert ph1[0].condition > 40
    with pytest.warns(UserWarning, match="poorly conditioned"):
        pbd.line_pen_phase1(T, T, max_condition=20.0)
    with pytest.raises(ValueError, match="max_condition = 0.5"):
        pbd.pivot_calibration(T, max_condition=0.5)


@pytest.mark.parametrize("what", ["none", "one_axis"])
def test_pivot_degenerate_raises(pen, what):
    T = pbd.simulate_pivot(pen, 50, seed=2)
    if what == "none":
        T = np.repeat(T[:1], 50, axis=0)
    else:  # spin about the pen axis only
        T = pbd.simulate_pivot(pen, 50, cone_deg=(1e-9, 1e-9), spin_deg=180.0, seed=2)
    with pytest.raises(ValueError, match=r"T_0_I: degenerate pivot data"):
        pbd.pivot_calibration(T)


def test_pivot_bad_input():
    with pytest.raises(ValueError, match="T_0_I must have shape"):
        pbd.pivot_calibration(np.zeros((10, 3, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        pbd.pivot_calibration(np.eye(4)[None].repeat(2, 0))
    bad = np.eye(4)[None].repeat(5, 0)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pbd.pivot_calibration(bad)
    with pytest.raises(ValueError, match="method"):
        pbd.pivot_calibration(pbd.simulate_pivot(pbd.point_pen(), 10, seed=0), method="bfgs")


def test_orientation_noise_free_table43(pen):
    """Acceptance: a 30° mounting error is removed to <= 1e-3° noise-free."""
    piv = pbd.pivot_calibration(pbd.simulate_pivot(pen, 80, seed=4))
    pos, z = pbd.hole_tool()
    rec = pbd.simulate_holes(pen, pos, z, 10, seed=5)
    o = pbd.orientation_calibration(rec.T_0_I, rec.z_ref, piv.T_I_P)
    np.testing.assert_allclose(o.stats["before"]["rms"], 30.0, atol=1e-6, err_msg="uncalibrated error = mount")
    assert o.stats["after"]["max"] <= 1e-3, o.stats["after"]
    np.testing.assert_allclose(o.T_I_P[:3, 2], pen[:3, 2], atol=1e-7, err_msg="tip axis vs truth")
    np.testing.assert_allclose(o.T_I_P[:3, 2], o.z_closed_form, atol=1e-7, err_msg="NM vs closed-form axis")
    np.testing.assert_allclose(o.T_I_P[:3, 3], piv.p_I, err_msg="translation kept")


def test_orientation_mocap_noise_table44(pen):
    """Acceptance: <= 1.5° RMS with mocap-like noise (thesis Table 4.4: 1.22°)."""
    noise = pbd.MocapNoise.mocap_like()
    rng = np.random.default_rng(6)
    piv = pbd.pivot_calibration(pbd.simulate_pivot(pen, 200, slip_m=1e-4, noise=noise, seed=rng))
    pos, z = pbd.hole_tool()
    rec = pbd.simulate_holes(pen, pos, z, 30, play_deg=0.5, noise=noise, seed=rng)
    o = pbd.orientation_calibration(rec.T_0_I, rec.z_ref, piv.T_I_P)
    assert o.stats["before"]["rms"] > 28.0
    assert o.stats["after"]["rms"] <= 1.5, o.stats["after"]
    ang = np.degrees(np.arccos(np.clip(o.T_I_P[:3, 2] @ o.z_closed_form, -1, 1)))
    assert ang < 0.01, f"NM axis {ang}° from the closed-form optimum"


def test_orientation_bad_input(pen):
    pos, z = pbd.hole_tool()
    rec = pbd.simulate_holes(pen, pos, z, 3, seed=0)
    with pytest.raises(ValueError, match="z_ref must have shape"):
        pbd.orientation_calibration(rec.T_0_I, z[:2], pen)
    with pytest.raises(ValueError, match="z_ref contains a zero vector"):
        pbd.orientation_calibration(rec.T_0_I, np.zeros_like(z), pen)
    with pytest.raises(ValueError, match="distinct inclinations"):
        pbd.orientation_calibration(rec.T_0_I, np.broadcast_to(z[0], z.shape), pen)
    with pytest.raises(ValueError, match=r"\(r, N, 4, 4\)"):
        pbd.orientation_calibration(rec.T_0_I[0], z, pen)


def _line_setup(noise, seed, lines=4, samples=10):
    rng = np.random.default_rng(seed)
    T1, T2 = pbd.line_pen()
    kw = {"cone_deg": (20.0, 3.0), "spin_deg": 10.0, "slip_m": 1e-4 if noise else 0.0, "noise": noise}
    ph1 = pbd.line_pen_phase1(pbd.simulate_pivot(T1, 100, seed=rng, **kw), pbd.simulate_pivot(T2, 100, seed=rng, **kw))
    tool = pbd.line_tool(n_lines=lines)
    rec = pbd.simulate_line_tool(T1, T2, tool, 9, samples, play_m=5e-5 if noise else 0.0, noise=noise, seed=rng)
    return T1, T2, ph1, tool, rec


def test_line_pen_two_phase_table45():
    """Acceptance: phase 2 brings the direction error from its phase-1 value to <= 0.8° RMS (thesis 16.3 -> 0.74)."""
    T1, T2, ph1, tool, rec = _line_setup(pbd.MocapNoise.mocap_like(), 7)
    r = pbd.line_pen_calibration(rec, ph1[0].p_I, ph1[1].p_I, line_dirs=tool.directions)
    assert r.stats["phase1"]["rms"] > 1.0, "the phase-1 error this test starts from"
    assert r.stats["phase2"]["rms"] <= 0.8, r.stats
    assert r.cost_phase2 < r.cost_phase1
    np.testing.assert_allclose(r.stats["lstsq"]["rms"], r.stats["phase2"]["rms"], atol=0.05, err_msg="NM vs linear")


def test_line_pen_noise_free_recovers_direction():
    T1, T2, ph1, tool, rec = _line_setup(None, 8, lines=3, samples=4)
    r = pbd.line_pen_calibration(rec, ph1[0].p_I + [1e-3, -1e-3, 0], ph1[1].p_I, line_dirs=tool.directions)
    assert r.stats["phase2"]["max"] <= 1e-3, r.stats["phase2"]
    d_true = (T2[:3, 3] - T1[:3, 3]) / np.linalg.norm(T2[:3, 3] - T1[:3, 3])
    d_lin = (r.p2_lstsq - r.p1_lstsq) / np.linalg.norm(r.p2_lstsq - r.p1_lstsq)
    np.testing.assert_allclose(d_lin, d_true, atol=1e-6, err_msg="linear cross-check direction, noise-free")


def test_line_pen_bad_input():
    T1, T2, ph1, tool, rec = _line_setup(None, 9, lines=1, samples=2)
    with pytest.raises(ValueError, match="offset"):
        pbd.line_pen_calibration(rec, ph1[0].p_I, ph1[1].p_I, offset=9)
    with pytest.raises(ValueError, match="coincide"):
        pbd.line_pen_calibration(rec, ph1[0].p_I, ph1[0].p_I)
    with pytest.raises(ValueError, match="line_dirs"):
        pbd.line_pen_calibration(rec, ph1[0].p_I, ph1[1].p_I, line_dirs=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="T_line must have shape"):
        pbd.line_pen_calibration(rec[0, 0], ph1[0].p_I, ph1[1].p_I)


def test_mocap_noise_validation():
    with pytest.raises(ValueError, match="outlier_fraction"):
        pbd.MocapNoise(outlier_fraction=0.6)
    with pytest.raises(ValueError, match="pos_std_m"):
        pbd.MocapNoise(pos_std_m=-1.0)
    T = pbd.simulate_pivot(pbd.point_pen(), 2000, seed=0)
    Tn, _ = pbd.perturb_poses(T, pbd.MocapNoise(1e-3, 0.0), seed=1)
    np.testing.assert_allclose((Tn - T)[:, :3, 3].std(), 1e-3, rtol=0.05, err_msg="position noise sigma")
