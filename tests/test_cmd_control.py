"""Smoke runs of ``cfw control stability | servo | dmp`` (quick configs): in-process and as a subprocess."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import controllers as ctl
from cfw_learn import resolve_device
from train import _cmd_control as cc
from train import _cmd_control_drill as cd
from train._command import RunContext

PNG = b"\x89PNG\r\n\x1a\n"


def _ctx(tmp_path: Path, name: str) -> RunContext:
    out = tmp_path / name.replace(" ", "_")
    out.mkdir()
    return RunContext(device=resolve_device("cpu"), out=out, rerun=None, json=False, name=name)


def test_control_stability_quick_in_process(tmp_path):
    cfg = cc.StabilityConfig(quick=True)
    cfg.validate()
    ctx = _ctx(tmp_path, "control stability")
    m = cc.stability(cfg, ctx)
    for f in m["files"]:
        assert (ctx.out / f).is_file(), f
        if f.endswith(".png"):
            assert (ctx.out / f).read_bytes()[:8] == PNG
    kf = json.loads((ctx.out / "kf_max.json").read_text())
    assert set(kf) == {f"{n}springs/{c}" for n in (2, 4) for c in ("matched", "stiffer", "softer", "slower", "faster")}
    for n in (2, 4):
        direct = ctl.kf_max(ctl.thesis_contact_cases(n)["matched"]).K_max
        np.testing.assert_allclose(kf[f"{n}springs/matched"], direct, rtol=1e-12, err_msg="JSON K_f,max vs kf_max")
        assert m["claims"][f"{n}springs"] == {"stiffer_gt_matched_gt_softer": True, "slower_gt_matched_gt_faster": True}
    assert m["claims"]["sensor_stiffer_moves_dominant_pair_left_and_up"] is True
    assert m["grid"]["frac_increasing_with_K_r"] == 1.0 and m["grid"]["frac_decreasing_with_omega_r"] == 1.0


def test_control_servo_quick_in_process(tmp_path):
    ctx = _ctx(tmp_path, "control servo")
    m = cd.servo(cd.ServoConfig(quick=True), ctx)
    assert all((ctx.out / f).read_bytes()[:8] == PNG for f in m["files"])
    for joint, r in m["joints"].items():
        assert r["rel_error"]["K"] < 0.02 and r["rel_error"]["2zeta/omega_n"] < 0.02, joint
        target = ctl.JOINT_SETTLING_TARGETS[joint]
        assert abs(r["design"]["t_1pct_s"] / target - 1) <= 0.05 and r["design"]["overshoot"] <= 0.05, joint
    tip = m["tip_max_lateral_um"]
    assert tip["A3_slowed_1ms"] > 10 * tip["equal"] and tip["A5_slowed_1ms"] > 10 * tip["equal"]


def test_control_dmp_quick_in_process(tmp_path):
    ctx = _ctx(tmp_path, "control dmp")
    m = cd.dmp(cd.DMPConfig(quick=True), ctx)
    assert (ctx.out / "dmp_drilling.png").read_bytes()[:8] == PNG
    for name, r in m["targets"].items():
        assert r["final_rel_error"] < 0.005, name


def test_configs_reject_bad_values():
    with pytest.raises(ValueError, match="stiffness_ratio"):
        cc.StabilityConfig(stiffness_ratio=0.5).validate()
    with pytest.raises(ValueError, match="noise"):
        cd.ServoConfig(noise=0.0).validate()
    with pytest.raises(ValueError, match="targets_mm"):
        cd.DMPConfig(targets_mm=(-1.0,)).validate()


def test_cfw_control_stability_subprocess(tmp_path):
    exe = shutil.which("cfw", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the cfw console script is not installed in this environment")
    out = tmp_path / "stab"
    env = {**os.environ, "CFW_DEVICE": "cpu"}
    r = subprocess.run(
        [exe, "control", "stability", "--set", "quick=true", "--set", "n_springs=[2]", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    metrics = json.loads(r.stdout)
    assert metrics["command"] == "control stability" and metrics["device"] == "cpu"
    assert json.loads((out / "metrics.json").read_text()) == metrics
    assert (out / "config.yaml").is_file() and (out / "kf_max.json").is_file()
    assert metrics["claims"]["2springs"]["stiffer_gt_matched_gt_softer"] is True
    bad = subprocess.run(
        [exe, "control", "stability", "--set", "grid=1", "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert bad.returncode == 2 and "grid" in bad.stderr


def test_experiment_sampled_stability_quick(tmp_path):
    """``cfw reproduce fig3.11-sampled --quick``: the claims table, the 11× servo effect, the map and loci."""
    from train.experiments import load

    mod = load("fig3.11-sampled")
    cfg = mod.CONFIG(quick=True)
    cfg.validate()
    ctx = _ctx(tmp_path, "reproduce fig3.11-sampled")
    res = mod.run(cfg, ctx)
    assert res.verdict == "pass"
    for f in res.artifacts:
        assert (ctx.out / f).read_bytes()[:8] == PNG, f
    kf = res.metrics["kf_max"]
    cont, zoh = kf["2 springs / continuous (thesis)"], kf["2 springs / 3-mass, sampled (ZOH)"]
    assert cont["stiffer_wider"] == cont["slower_wider"] == "holds", cont  # the thesis's claims in its own model
    assert zoh["stiffer_wider"] == "reversed", zoh  # sampling reverses "stiffer is more stable"
    p = ctl.thesis_contact_cases(2)["matched"]
    np.testing.assert_allclose(cont["matched"], ctl.kf_max(p).K_max, rtol=1e-12)
    assert 1.5 < cont["matched"] / zoh["matched"] < 2.0
    ke = res.metrics["ke_max"]["demo"]
    b, T = mod.DEMO_GAINS["damping"], cfg.cycle
    assert 0.95 < ke["lag-free"] / (2 * b / T) < 1.15, ke  # the cycle limit ≈ 2b/T
    assert 9.0 < ke["lag-free"] / ke["thesis-like PT2"] < 13.0, ke  # ≈ 11× lower with thesis-like servos
    m = res.metrics["map"]
    assert np.all(np.diff(np.asarray(m["demo"]), axis=1) > 0), "K_e,max grows with servo bandwidth"
