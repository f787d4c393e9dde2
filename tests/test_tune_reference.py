"""Tuning in the identifiable parameters, checked against an independent re-simulation (tests/reference_loop.py).

* the tuned winners at two stiffnesses outside the default list meet the spec, pass the loop-model check with
  a 6 dB gain margin, and the independent simulation (RK4 of the loop written from the physics, its own
  one-cycle map) agrees: same metrics, stable over the whole ``k_p × [1/2, 2]`` range;
* the loop-model check is not vacuous: a set near its ``K_f,max`` is rejected, and the reference confirms that
  doubling its gain destabilizes it;
* the impact dip (force falling back after the impact) is measured as the reference measures it;
* the small-mass regime: at the same ``(b, M, T_d)`` a 20 g virtual mass departs from the 1-DOF loop (the
  virtual model's 1 g links) where 1 kg agrees — why the search keeps ``m >= min_mass``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import reference_loop as ref

from envs import ContactEnvConfig, LoopCase, loop_step_response
from envs._loop_model import gain_margins
from envs._params import from_identifiable, identifiable_params
from envs._tuning import TuneConfig, _verify, evaluate_params, spec_failures, tune_impedance


def _quiet(**kw) -> ContactEnvConfig:
    cfg = dataclasses.replace(ContactEnvConfig(), path_speed=0.0, **kw)
    cfg.sensor.noise_std = 0.0
    return cfg


def _rows_of(cfg: ContactEnvConfig, K, lp) -> list[dict]:
    p = 10.0 ** np.atleast_2d(lp)
    return [{"env_stiffness": float(k), "params": {"damping": 2 * r[1] * math.sqrt(r[0] * r[2]), "mass": r[2],
             "kp": r[3], "kd": r[4]}} for k, r in zip(np.atleast_1d(K), p, strict=True)]  # fmt: skip


@pytest.fixture(scope="module")
def tuned():
    tc = dataclasses.replace(
        TuneConfig(), stiffnesses=(2e3, 5e6), cem_population=96, cem_iterations=4, cem_restarts=2, eval_seeds=2,
        finalists=2,
    )  # fmt: skip
    return tc, tune_impedance(tc, progress=False)


def test_winners_meet_the_spec_and_agree_with_the_independent_simulation(tuned):
    tc, res = tuned
    rows = res["per_stiffness"]
    env = tc.env.to_dict()
    refs = ref.check_rows(rows, env, tc.target_force, tc.episode_seconds, res["spec"])
    for row, rf in zip(rows, refs, strict=True):
        K = row["env_stiffness"]
        assert row["meets_spec"], (K, row["fails"])
        lm = row["loop_model"]
        assert lm["stable"] and lm["gain_margin_db"] >= 6.0, (K, lm)
        assert row["params"]["mass"] >= tc.min_mass - 1e-12, row["params"]
        # the independent simulation: stable over k_p × [1/2, 2], the spec met, the metrics reproduced
        assert ref.agree(row, rf) == [], (K, ref.agree(row, rf), rf)
        assert rf["meets_spec"] and rf["margin_ok"], (K, rf)
        # its spectral radius at the operating gain equals the lifted loop model's ρ (an independent check of both)
        assert 0.0 < rf["spectral_radius"][2] < 1.0
    # the reported identifiable parameters are those of the five the env ran
    for row in rows:
        b, M, Td = 10.0 ** identifiable_params(np.array([row["log10_params"]]))[0]
        np.testing.assert_allclose([b, M, Td], [row["identifiable"][k] for k in ("damping", "eff_mass", "deriv_time")],
                                   rtol=1e-9)  # fmt: skip
        Kc = row["contact_loop"]["stiffness"]
        assert row["contact_loop"]["zeta"] == pytest.approx(b / (2 * math.sqrt(Kc * M)), rel=1e-9)


def test_the_loop_check_rejects_a_set_without_margin_and_the_reference_agrees():
    cfg = ContactEnvConfig()
    tc = TuneConfig()
    lp, _ = from_identifiable(np.log10([[600.0, 3.0, 1e-6]]), cfg.bounds)
    case = LoopCase(1e4, *(10.0 ** lp[0, :4]), 10.0 ** lp[0, 4])
    kf_hi = gain_margins(cfg, [case])["kf_hi"][0]
    near = lp.copy()
    near[0, 3] = math.log10(0.8 * kf_hi)  # k_p at 0.8 K_f,max: stable, ~2 dB of margin
    gm, why = _verify(cfg, tc, 1e4, near[0])
    assert gm["stable"] and gm["gain_margin_db"] == pytest.approx(20 * math.log10(1 / 0.8), abs=1e-6)
    assert why and "gain margin" in why[0]
    _, why_ok = _verify(cfg, tc, 1e4, lp[0])
    assert why_ok == [] and kf_hi > 2.0 * 10.0 ** lp[0, 3]
    r = _rows_of(cfg, [1e4], near)[0]["params"]
    loop = ref.Loop(ref.Plant.from_env(cfg.to_dict()), [1e4], [r["damping"]], [r["mass"]], [r["kp"]], [r["kd"]])
    assert loop.spectral_radius(1.0)[0] < 1.0 < loop.spectral_radius(1.3)[0]


def test_impact_dip_is_measured_as_the_reference_measures_it():
    cfg = _quiet(episode_seconds=0.6)
    # a light set on a soft plate: the force falls back to ~9 % of the target after the impact (stable)
    lp, _ = from_identifiable(np.log10([[100.0, 1.0, 1e-6], [110.0, 1.8, 2.7e-3]]), cfg.bounds)
    K = np.array([1e3, 1e3])
    m = evaluate_params(cfg, lp, K)
    loop = ref.Loop(ref.Plant.from_env(cfg.to_dict()), K, *np.array(
        [[r["params"][k] for k in ("damping", "mass", "kp", "kd")] for r in _rows_of(cfg, K, lp)]).T)  # fmt: skip
    rm = ref.metrics(loop.step_response(20.0, cfg.max_steps), 20.0, cfg.cycle)
    np.testing.assert_allclose(m["impact_dip"], rm["impact_dip"], atol=2e-3, err_msg="impact dip")
    assert m["impact_dip"][0] < 0.25 < m["impact_dip"][1], m["impact_dip"]
    tc = TuneConfig()
    assert any("impact dip" in f for f in spec_failures(m, 0, tc))
    assert not any("impact dip" in f for f in spec_failures(m, 1, tc))


def test_small_mass_regime_departs_from_the_loop_and_the_search_never_goes_there():
    cfg = _quiet(episode_seconds=0.6)
    b, M = 108.0, 1.51
    rows = []
    for m in (1.0, 0.02):  # the same b and M = m / k_p: one loop, two virtual masses
        rows.append([math.log10((b / 2) ** 2 / m), 0.0, math.log10(m), math.log10(m / M), -6.0])
    lp = np.array(rows)
    np.testing.assert_allclose(identifiable_params(lp)[:, :2], [[math.log10(b), math.log10(M)]] * 2, atol=1e-12)
    f = evaluate_params(cfg, lp, np.full(2, 1e3), record=True)["force"]
    y = loop_step_response(cfg, LoopCase(1e3, *(10.0 ** lp[0, :4]), 1e-6), 20.0, cfg.max_steps)
    dev = np.abs(f - y).max(1) / 20.0
    assert dev[0] < 2e-3 and dev[1] > 1e-2, dev  # 1 kg: the 1-DOF loop; 20 g: the 1 g links matter
    # the search maps every point onto m >= min_mass, and refuses a min_mass near the parasitic masses
    tc = TuneConfig()
    axes = [np.linspace(*getattr(tc, k), 7) for k in ("search_damping", "search_eff_mass", "search_deriv_time")]
    x = np.stack(np.meshgrid(*axes), -1).reshape(-1, 3)
    lp_all, _ = from_identifiable(x, cfg.bounds, tc.min_mass)
    assert lp_all[:, 2].min() >= math.log10(tc.min_mass) - 1e-12
    with pytest.raises(ValueError, match="min_mass"):
        dataclasses.replace(tc, min_mass=0.05).validate()


def test_identifiable_round_trip_and_invariance():
    cfg = _quiet(episode_seconds=0.4)
    x = np.array([[2.5, 0.3, -2.5], [3.8, 1.4, -6.0], [5.1, 2.8, -6.0]])
    lp, exact = from_identifiable(x, cfg.bounds)
    assert exact.all()
    np.testing.assert_allclose(identifiable_params(lp), x, atol=1e-12)
    # a second member of each class (m ×3, k_p ×3, K_r ÷3, k_d ×3): the same force trajectory in the env
    lp2 = lp + np.array([-math.log10(3), 0.0, math.log10(3), math.log10(3), math.log10(3)])
    np.testing.assert_allclose(identifiable_params(lp2), x, atol=1e-12)
    K = np.array([3e3, 1e5, 3e6])
    f = evaluate_params(cfg, np.concatenate([lp, lp2]), np.concatenate([K, K]), record=True)["force"]
    assert np.abs(f).max() < 40.0 and np.abs(f[:, -1] - 20.0).max() < 1.0  # stable sets that reach the target
    np.testing.assert_allclose(f[:3], f[3:], rtol=0, atol=2e-3 * 20.0, err_msg="one loop, two parameter sets")
    # points the bounds cannot represent are flagged
    _, ex = from_identifiable(np.array([[0.0, -3.0, -2.0]]), cfg.bounds)
    assert not ex[0]
    with pytest.raises(ValueError, match="ident"):
        from_identifiable(np.array([[1.0, np.nan, -3.0]]), cfg.bounds)
