"""The analytic plant and its sampled force loop against independent references.

* plant transfer function == servo PT2 × the adjusted model of controllers (Eq 3.35–3.37);
* env (6-DOF ComplianceController + plant) == the 1-DOF linear loop model;
* the simulated stability boundary == the root-locus K_f,max of the loop (within 5 %);
* root-locus K_f,max == an eigenvalue bisection of the closed-loop matrix;
* the §3.3 finding (robot stiffer / slower than the environment → less overshoot) in the env;
* the episode metrics == controllers.step_info; sensor noise and low-pass statistics.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.signal

import controllers as ctl
from envs import ContactEnvConfig, LoopCase, loop_poles, loop_step_response, sampled_kf_max
from envs._analytic_plant import contact_params, plant_state_space
from envs._tuning import evaluate_params


def _quiet(**kw) -> ContactEnvConfig:
    """No sensor noise and no path motion: the normal axis alone (deterministic, linear)."""
    cfg = dataclasses.replace(ContactEnvConfig(), path_speed=0.0, **kw)
    cfg.sensor.noise_std = 0.0
    return cfg


def _lp(case: LoopCase) -> list[float]:
    return [math.log10(case.stiffness), math.log10(case.damping_ratio), math.log10(case.mass),
            math.log10(case.kp), math.log10(case.kd)]  # fmt: skip


def test_plant_equals_servo_times_adjusted_model():
    cfg = ContactEnvConfig()
    K = np.array([1e3, 4e3, 1e5, 1e7])
    p = contact_params(cfg, K)
    ss = plant_state_space(p, cfg.servo.model())
    adj = ctl.adjusted_transfer_functions(p)["F_s"]
    w = np.geomspace(1.0, 2e4, 40)
    s = 1j * w
    for i in range(len(K)):
        num, den = scipy.signal.ss2tf(ss.A[i], ss.B[i], ss.C[i][2:3], ss.D[i][2:3])
        H = np.polyval(num[0], s) / np.polyval(den, s)
        servo = cfg.servo.omega**2 / (s**2 + 2 * cfg.servo.zeta * cfg.servo.omega * s + cfg.servo.omega**2)
        ref = -servo * adj(s[:, None])[:, i]  # adjusted model: F_s = K_s (X_e − X_r) < 0 when pressing
        np.testing.assert_allclose(H, ref, rtol=1e-7, err_msg=f"K_e = {K[i]}")


CASES = [
    LoopCase(1e5, 2.5e5, 1.0, 25.0, 1.0, 1e-6),
    LoopCase(1e4, 1e4, 0.7, 2.0, 1.0, 1e-4),
    LoopCase(1e7, 1e5, 10.0, 1e3, 1.0, 1e-6),
]


@pytest.mark.parametrize("preset", ["pt2", "A3"])
def test_env_trajectory_equals_linear_loop_model(preset):
    cfg = _quiet(episode_seconds=0.4)
    cfg.servo.preset = preset  # the PT2 (FOH of the interpolated command) and a Table 6.2 RSI loop (ZOH PD)
    m = evaluate_params(cfg, np.array([_lp(c) for c in CASES]), [c.env_stiffness for c in CASES], record=True)
    for i, c in enumerate(CASES):
        ref = loop_step_response(cfg, c, 20.0, cfg.max_steps)
        assert np.max(np.abs(ref)) < 40.0, (preset, c)  # a bounded response: agreement is not two divergences
        # The 6-DOF controller (forward dynamics with 1 g links) vs the 1-DOF model of its normal axis.
        np.testing.assert_allclose(m["force"][i], ref, rtol=0, atol=2e-3 * 20.0, err_msg=f"case {c}")


def test_root_locus_kf_max_equals_eigenvalue_bisection():
    cfg = ContactEnvConfig()
    km = sampled_kf_max(cfg, CASES)
    for c, k in zip(CASES, km, strict=True):
        lo, hi = 1e-6 * k, 10 * k
        assert (
            np.max(np.abs(loop_poles(cfg, c._replace(kp=lo)))) < 1 < np.max(np.abs(loop_poles(cfg, c._replace(kp=hi))))
        )
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            if np.max(np.abs(loop_poles(cfg, c._replace(kp=mid)))) < 1:
                lo = mid
            else:
                hi = mid
        np.testing.assert_allclose(k, lo, rtol=1e-8, err_msg=f"case {c}")


def test_simulated_stability_boundary_matches_root_locus_within_5_percent():
    cfg = _quiet(episode_seconds=2.0)
    cases = CASES + [LoopCase(1e3, 300.0, 1.0, 5.0, 1.0, 1e-6)]
    km = sampled_kf_max(cfg, cases)
    fac = np.array([0.95, 0.99, 1.01, 1.05])
    lp, K = [], []
    for c, k in zip(cases, km, strict=True):
        assert 0 < k < 1e2
        for f in fac:
            lp.append(_lp(c._replace(kp=f * k)))
            K.append(c.env_stiffness)
    m = evaluate_params(cfg, np.array(lp), np.array(K), record=True)
    unstable = (m["unstable"] | m["growing"]).reshape(len(cases), len(fac))
    dev_end = np.abs(m["force"][:, -50:] - 20.0).max(1).reshape(len(cases), len(fac))
    for j, c in enumerate(cases):
        # within 5 % (the bar) — in fact within 1 %: stable at 0.99 K_f,max, unstable at 1.01 K_f,max
        assert not unstable[j, 0] and unstable[j, 3], (c, km[j], unstable[j])
        assert dev_end[j, 0] < dev_end[j, 1] < dev_end[j, 2] < dev_end[j, 3], (c, dev_end[j])
        assert not unstable[j, 1] and unstable[j, 2], (c, km[j], unstable[j])


def _finding_cases(K_e=1e4, zeta=0.7, kp=1.0):
    tau_e = math.sqrt(2.0 / K_e)
    stiff = [LoopCase(K_e, r * K_e, zeta, r * K_e * tau_e**2, kp, 1e-6) for r in (0.5, 1.0, 2.0, 4.0)]
    slow = [LoopCase(K_e, K_e, zeta, K_e * (r * tau_e) ** 2, kp, 1e-6) for r in (0.5, 1.0, 2.0, 4.0)]
    return stiff, slow


def test_section_3_3_stiffer_or_slower_robot_overshoots_less():
    cfg = _quiet(episode_seconds=1.0)
    stiff, slow = _finding_cases()
    cases = stiff + slow
    m = evaluate_params(cfg, np.array([_lp(c) for c in cases]), [c.env_stiffness for c in cases], record=True)
    os_ = m["overshoot"]
    assert not m["unstable"].any()
    # robot stiffer than the environment → smaller overshoot (K_r/K_e = 0.5, 1, 2, 4)
    assert np.all(np.diff(os_[:4]) < 0), os_[:4]
    # robot slower than the environment → smaller overshoot (τ_r/τ_e = 0.5, 1, 2, 4)
    assert np.all(np.diff(os_[4:]) < 0), os_[4:]
    # … and a wider stable gain range around the operating gain (root locus of the same loop)
    km = sampled_kf_max(cfg, slow, at_kp=True)
    assert np.all(np.diff(km) > 0), km
    # fewer force oscillations: zero crossings of the error around the target
    err = m["force"] - 20.0
    crossings = (np.diff(np.sign(err), axis=1) != 0).sum(1)
    assert crossings[3] <= crossings[0] and crossings[7] <= crossings[4], crossings


def test_episode_metrics_match_step_info():
    cfg = _quiet(episode_seconds=0.8)
    c = CASES[1]
    m = evaluate_params(cfg, np.array([_lp(c)]), [c.env_stiffness], record=True)
    y = m["force"][0]
    t = (np.arange(len(y)) + 1) * cfg.cycle
    info = ctl.step_info(np.r_[0.0, t], np.r_[0.0, y], final=20.0, band=0.02)
    # overshoot: the env takes the peak over the 1 kHz sensor samples, step_info over the cycle samples
    assert m["overshoot"][0] >= float(info.overshoot) - 1e-12
    assert m["overshoot"][0] == pytest.approx(float(info.overshoot), abs=0.02)
    # settling: the env reports the end of the last cycle with a sample outside the band
    assert abs(m["settling_time"][0] - float(info.settling_time)) <= cfg.cycle + 1e-9
    ss = abs(y[int(0.8 * len(y)) :].mean() - 20.0)
    assert m["steady_state_error"][0] == pytest.approx(ss, abs=1e-9)


@pytest.mark.parametrize("lowpass", [False, True])
def test_sensor_noise_statistics(lowpass):
    cfg = dataclasses.replace(ContactEnvConfig(), path_speed=0.0, episode_seconds=0.4)
    cfg.sensor.noise_std, cfg.sensor.lowpass = 0.5, lowpass
    import torch

    from envs import ContactBatch

    b = ContactBatch(cfg, 256)
    # A robot that hardly reacts (k_p = 0.01, 10 t virtual mass): the true force stays ~0, so the
    # measured force is the sensor's own noise (and its low-pass) alone.
    b.pin(env_stiffness=np.full(256, 1e5), log_params=np.tile([2.0, 0.0, 4.0, -2.0, -6.0], (256, 1)))
    b.reset()
    errs = []
    for _ in range(60):
        b.step(torch.zeros(256, 5))
        errs.append((b.F_meas[:, 0] - b.F_samples[:, -1, 0]).numpy().copy())
    e = np.concatenate(errs[10:])
    if lowpass:
        # white noise through the Butterworth: std × sqrt(Σ h²) of its impulse response at 1 kHz
        bb, aa = ctl.ButterworthLowpass(90.0, 1000.0, 3).ba()
        h = scipy.signal.lfilter(bb, aa, np.r_[1.0, np.zeros(4000)])
        expected = 0.5 * math.sqrt(np.sum(h**2))
        assert np.std(e) == pytest.approx(expected, rel=0.05)
    else:
        assert np.std(e) == pytest.approx(0.5, rel=0.05)
        assert abs(np.mean(e)) < 0.02
