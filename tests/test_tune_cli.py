"""Tuning, stability map and the CLI commands of issue 6 (quick configs, CPU): outputs and their numbers."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cfw_learn import resolve_device
from envs import ContactEnvConfig
from envs._policy_eval import fixed_params_for
from envs._tuning import TuneConfig, cost, evaluate_params, stability_map, tune_impedance
from train._command import RunContext

PNG = b"\x89PNG\r\n\x1a\n"


def _ctx(tmp_path: Path, name: str) -> RunContext:
    out = tmp_path / name.replace(" ", "_")
    out.mkdir()
    return RunContext(device=resolve_device("cpu"), out=out, rerun=None, json=True, name=name)


def _tiny() -> TuneConfig:
    return dataclasses.replace(
        TuneConfig(quick=True), stiffnesses=(1e4, 1e6), cem_population=16, cem_iterations=1, map_points=4
    ).resolved()


@pytest.fixture(scope="module")
def tune_run(tmp_path_factory):
    from train._cmd_tune import tune

    ctx = _ctx(tmp_path_factory.mktemp("tune"), "tune impedance")
    return ctx, tune(_tiny(), ctx)


def test_tune_impedance_outputs_and_verdicts(tune_run):
    ctx, m = tune_run
    for f in m["files"]:
        assert (ctx.out / f).is_file(), f
        if f.endswith(".png"):
            assert (ctx.out / f).read_bytes()[:8] == PNG
    res = json.loads((ctx.out / "results.json").read_text())
    rows = res["tune"]["per_stiffness"]
    assert [r["env_stiffness"] for r in rows] == [1e4, 1e6]
    tc = _tiny()
    for r in rows:
        w, lm = r["metrics_worst_of_seeds"], r["loop_model"]
        # the verdict is recomputed from the reported numbers, not taken on trust
        ok = (not w["unstable"] and w["overshoot"] <= tc.spec_overshoot and w["settling_time"] <= tc.spec_settling
              and w["steady_state_error"] <= tc.spec_ss_error and w["contact_losses"] == 0
              and w["impact_dip"] >= tc.spec_dip and lm["stable"] and lm["gain_margin_db"] >= 6.0)  # fmt: skip
        assert r["meets_spec"] == ok and (r["fails"] == []) == ok
        # the gain margin is the stable k_p interval around the operating gain, in dB
        kp = r["params"]["kp"]
        gm = min(lm["kf_hi"] / kp, kp / lm["kf_lo"] if lm["kf_lo"] > 0 else np.inf)
        assert lm["gain_margin_db"] == pytest.approx(20 * np.log10(gm), rel=1e-9)
        assert lm["kf_lo"] <= kp < lm["kf_hi"] and r["params"]["mass"] >= tc.min_mass - 1e-12
        assert r["params"]["damping"] == pytest.approx(
            2 * r["params"]["damping_ratio"] * np.sqrt(r["params"]["stiffness"] * r["params"]["mass"])
        )
    # the grid's best cost never gets worse through CEM
    h = np.asarray(res["tune"]["history"])
    assert np.all(np.diff(h, axis=0) <= 1e-12)
    table = (ctx.out / "results.md").read_text()
    assert table.count("\n| 1e+0") == 4  # the engineer's table and the env's parameters
    smap = res["stability_map"]
    assert np.asarray(smap["simulated"]).shape == (4, 4)
    assert smap["agreement_stable_vs_unstable"] >= 0.9, smap


def test_reevaluating_the_best_parameters_reproduces_the_reported_metrics(tune_run):
    ctx, _ = tune_run
    res = json.loads((ctx.out / "results.json").read_text())
    row = res["tune"]["per_stiffness"][0]
    tc = _tiny()
    env_cfg = dataclasses.replace(tc.env, target_force=(20.0, 20.0), episode_seconds=tc.episode_seconds)
    R = tc.eval_seeds
    m = evaluate_params(env_cfg, np.tile(row["log10_params"], (R, 1)), np.full(R, 1e4), seed=tc.seed + 10**6)
    assert np.max(m["overshoot"]) == pytest.approx(row["metrics_worst_of_seeds"]["overshoot"], rel=1e-9, abs=1e-12)
    assert cost(m, tc).shape == (R,)


def test_stability_map_classes_follow_the_loop_model():
    tc = dataclasses.replace(TuneConfig(quick=True), map_points=5).resolved()
    smap = stability_map(tc, progress=False)
    sim, pred = np.asarray(smap["simulated"]), np.asarray(smap["predicted"])
    # stable/unstable agree cell by cell with the root locus of the sampled loop
    assert smap["agreement_stable_vs_unstable"] >= 0.95, (sim, pred)
    # §3.3: the stiffest and slowest robot corner is stable, the softest and fastest one is not
    assert sim[-1, -1] == 0 and sim[0, 0] == 2


def test_fixed_params_interpolate_in_log_stiffness():
    rows = [{"env_stiffness": 1e3, "log10_params": [2, 0, 0, 0, -6]},
            {"env_stiffness": 1e5, "log10_params": [4, 1, 2, 1, -4]}]  # fmt: skip
    p = fixed_params_for(rows, np.array([1e2, 1e4, 1e6]))
    np.testing.assert_allclose(p, [[2, 0, 0, 0, -6], [3, 0.5, 1, 0.5, -5], [4, 1, 2, 1, -4]])


def test_train_ppo_quick_with_evaluation(tmp_path, tune_run):
    from train._cmd_train import TrainPPOConfig, train_ppo

    ctx_t, _ = tune_run
    cfg = TrainPPOConfig(quick=True, evaluate=True, tune_results=str(ctx_t.out / "results.json"))
    cfg.validate()
    ctx = _ctx(tmp_path, "train ppo")
    m = train_ppo(cfg, ctx)
    assert m["timesteps"] >= 4096 and (ctx.out / "ppo_policy.zip").is_file()
    assert (ctx.out / "sb3" / "progress.csv").is_file() and (ctx.out / "learning_curve.png").is_file()
    ev = json.loads((ctx.out / "evaluation.json").read_text())
    assert [r["env_stiffness"] for r in ev["per_stiffness"]] == [2e3, 2e6]
    assert isinstance(ev["policy_matches_fixed"], bool)
    sched = json.loads((ctx.out / "schedule.json").read_text())["schedule"]  # residual policy (the default)
    assert len(sched) == 5 and all(len(r) == 6 for r in sched) and "mean_return_schedule" in ev
    assert (ctx.out / "evaluation.md").read_text().startswith("| K_e")
    # --model: evaluate the saved policy without training
    cfg2 = dataclasses.replace(cfg, model=str(ctx.out / "ppo_policy.zip"))
    m2 = train_ppo(cfg2, _ctx(tmp_path, "train ppo eval"))
    assert m2["evaluation"]["mean_return_policy"] == pytest.approx(ev["mean_return_policy"], rel=1e-9)


def test_bench_envs_quick(tmp_path):
    from train._cmd_bench import BenchEnvsConfig, bench_envs

    ctx = _ctx(tmp_path, "bench envs")
    m = bench_envs(BenchEnvsConfig(quick=True), ctx)
    names = [r["row"] for r in m["rows"]]
    assert names == ["analytic vector", "python loop", "mujoco vector", "mujoco C"]
    for r in m["rows"]:  # every row ran, and its rate is worlds × cycles over its own timed seconds
        assert "error" not in r, r
        assert r["env_steps_per_s"] == pytest.approx(r["worlds"] * 3 / r["seconds"], rel=1e-9)
    assert json.loads((ctx.out / "bench_envs.json").read_text())["rows"][0]["worlds"] == 64


def test_cli_subprocess_tune_quick_json(tmp_path):
    env = dict(os.environ, CFW_DEVICE="cpu")
    cmd = [sys.executable, "-m", "train.cli", "tune", "impedance", "--quick", "--json", "--out", str(tmp_path / "o"),
           "--set", "stiffnesses=[100000.0]", "--set", "cem_iterations=0", "--set", "map_points=2"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, cwd=Path(__file__).parents[1])
    assert p.returncode == 0, p.stderr[-2000:]
    m = json.loads(p.stdout)
    assert m["command"] == "tune impedance" and len(m["per_stiffness"]) == 1
    bad = subprocess.run(cmd[:5] + ["--set", "grid_points=0"], capture_output=True, text=True, env=env, timeout=120,
                         cwd=Path(__file__).parents[1])  # fmt: skip
    assert bad.returncode == 2 and "grid_points" in bad.stderr


def test_demo_step_writes_the_map(tmp_path):
    import envs

    r = envs.demo_step("cpu", tmp_path)
    assert (tmp_path / "tune_stability_map.png").read_bytes()[:8] == PNG
    assert len(r["per_stiffness"]) == 3 and r["map_agreement"] >= 0.8, r


def test_tune_config_rejects_bad_values():
    for k, v in (("stiffnesses", (0.0,)), ("cem_elite_frac", 1.5), ("map_time_ratio", (2.0, 1.0))):
        with pytest.raises(ValueError, match=k):
            dataclasses.replace(TuneConfig(), **{k: v}).validate()
    with pytest.raises(ValueError, match="log10 range"):
        evaluate_params(ContactEnvConfig(), np.array([[9.0, 0, 0, 0, -6]]), [1e4])


def test_tune_impedance_is_reproducible():
    tc = dataclasses.replace(_tiny(), stiffnesses=(1e5,), cem_iterations=1, grid_points=2)
    a, b = tune_impedance(tc, progress=False), tune_impedance(tc, progress=False)
    assert a["per_stiffness"][0]["log10_params"] == b["per_stiffness"][0]["log10_params"]
