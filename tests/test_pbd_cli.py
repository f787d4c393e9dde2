"""``cfw pbd calibrate-pen | box | localize``, ``cfw safety calibrate-sensor`` and their registered experiments
(Tables 4.2–4.5, sketch-box, localization, Table 5.1) in their quick profiles."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cfw_learn import pbd, resolve_device
from train import _cmd_pbd as cp
from train import _cmd_sensor as cs
from train._command import RunContext
from train._declared import declared
from train.cli import main
from train.experiments import EXPERIMENTS, load


def _ctx(tmp_path: Path, name: str) -> RunContext:
    out = tmp_path / name.replace(" ", "_")
    out.mkdir()
    return RunContext(device=resolve_device("cpu"), out=out, rerun=None, json=False, name=name)


def _rows(metrics: dict) -> dict:
    return {r["quantity"]: r for r in metrics["rows"]}


def test_commands_and_experiments_declared():
    table = declared()
    assert {"pbd calibrate-pen", "pbd box", "pbd localize", "safety calibrate-sensor"} <= set(table)
    names = {"table4.2", "table4.3", "table4.4", "table4.5", "sketch-box", "localization", "table5.1"}
    assert names <= set(EXPERIMENTS) and all(f"reproduce {n}" in table for n in names)
    for n in names:
        assert "quick" in load(n).CONFIG.__dataclass_fields__


def test_calibrate_pen_quick_runs_tables_42_to_45(tmp_path):
    ctx = _ctx(tmp_path, "pbd calibrate-pen")
    cfg = cp.PenConfig(quick=True)
    cfg.validate()
    m = cp.calibrate_pen(cfg, ctx)
    assert all(m[t]["verdict"] == "pass" for t in ("table4.2", "table4.3", "table4.4", "table4.5")), m
    assert m["table4.2"]["pivot_noise_free_rms_mm"] <= 1e-3
    # uncalibrated, the tip-axis error is the mount error itself (the pen's construction)
    np.testing.assert_allclose(m["table4.3"]["orientation"]["before"]["mean"], cfg.mount_error_deg, atol=1e-6)
    assert m["table4.3"]["orientation"]["after"]["max"] <= 1e-3
    assert m["table4.4"]["orientation"]["after"]["rms"] <= 1.5
    assert m["table4.5"]["line_pen"]["phase2"]["rms"] < m["table4.5"]["line_pen"]["phase1"]["rms"]
    assert _rows(m["table4.2"])["noise-free residual RMS"]["thesis"] == 1.6788e-4
    text = ctx.path("tables.md").read_text()
    assert all(f"## table4.{k}" in text for k in (2, 3, 4, 5)) and "0.0001679" in text
    saved = json.loads(ctx.path("pen_calibration.json").read_text())
    np.testing.assert_allclose(np.asarray(saved["T_I_P_point_pen"])[:3, 2], np.asarray(saved["truth_T_I_P"])[:3, 2],
                               atol=0.03, err_msg="calibrated tip axis (mocap noise) vs truth")  # fmt: skip


def test_calibrate_pen_recording(tmp_path):
    T_IP = pbd.point_pen()
    pos, z = pbd.hole_tool()
    rec = pbd.simulate_holes(T_IP, pos, z, 4, seed=0)
    path = tmp_path / "rec.npz"
    np.savez(path, pivot=pbd.simulate_pivot(T_IP, 50, seed=1), holes=rec.T_0_I, z_ref=rec.z_ref)
    m = cp.calibrate_pen(cp.PenConfig(recording=str(path)), _ctx(tmp_path, "rec"))
    np.testing.assert_allclose(np.asarray(m["T_I_P"])[:3, 2], T_IP[:3, 2], atol=1e-6, err_msg="axis from recording")
    np.testing.assert_allclose(np.asarray(m["T_I_P"])[:3, 3], T_IP[:3, 3], atol=1e-9, err_msg="tip from recording")
    assert m["condition"] < 20


def test_box_quick(tmp_path):
    ctx = _ctx(tmp_path, "pbd box")
    m = cp.box(cp.BoxConfig(quick=True), ctx)
    scene = pbd.load_scene(ctx.path("scene.json"))
    assert len(scene.boxes) == 1 and m["sketch-box"]["verdict"] == "pass"
    assert m["sketch-box"]["exact_errors"]["centre_mm"] < 1e-6
    mv = json.loads(ctx.path("moveit_collision_objects.json").read_text())
    np.testing.assert_allclose(mv[0]["primitives"][0]["dimensions"], 1.1 * np.array([0.3, 0.5, 0.4]), atol=1e-12)
    m2 = cp.box(cp.BoxConfig(quick=True, name="b2", scene=str(ctx.path("scene.json"))), _ctx(tmp_path, "b2"))
    assert m2["n_boxes"] == 2


def test_localize_quick(tmp_path):
    m = cp.localize(cp.LocalizeConfig(quick=True, methods=("multistart",)), _ctx(tmp_path, "pbd localize"))
    r = m["localization"]["kr10_base/multistart"]
    assert r["translation_mm"]["max"] <= 2.0 and r["rotation_deg"]["max"] <= 0.5
    assert r["per_trial"]["accepted"] == [True] and r["wrong_accepted"] == 0
    assert m["localization"]["verdict"] == "pass"


def test_localize_scan_file(tmp_path):
    solid = pbd.mould_solid()
    T_true = pbd.random_pose(3)
    scan, _ = pbd.simulate_scribbles(solid, T_true, 12, region=lambda p: p[:, 2] > 0.003, outlier_fraction=0.02, seed=4)
    np.save(tmp_path / "scan.npy", scan)
    cfg = cp.LocalizeConfig(scan=str(tmp_path / "scan.npy"), objects=("mould",), methods=("multistart",))
    cfg.validate()
    ctx = _ctx(tmp_path, "pbd localize scan")
    m = cp.localize(cfg, ctx)
    t, a = pbd.transform_error(np.asarray(m["T_scan_object"]), T_true)
    assert t <= 2e-3 and a <= 0.5 and m["accepted"], (t, a, m["fitness"], m["penetration"])
    assert json.loads(ctx.path("pose.json").read_text())["path"] == "multistart+torch-icp"


def test_calibrate_sensor_quick(tmp_path):
    ctx = _ctx(tmp_path, "safety calibrate-sensor")
    m = cs.calibrate_sensor(cs.SensorConfig(quick=True, methods=("multistart",)), ctx)
    r = m["camera0/multistart"]
    assert r["translation_mm"] <= 10.0 and r["rotation_deg"] <= 0.5 and m["verdict"] == "pass"
    assert "Robot detection" in ctx.path("tables.md").read_text()
    assert set(json.loads(ctx.path("sensor_extrinsics.json").read_text())) == {"camera0/multistart"}


def test_reproduce_table42_quick_writes_report(tmp_path, capsys):
    assert main(["reproduce", "table4.2", "--quick", "--device", "cpu", "--out", str(tmp_path / "r")]) == 0
    report = (tmp_path / "r" / "report.md").read_text()
    assert "§4.2.1, Table 4.2" in report and "Verdict: **pass**" in report
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["verdict"] == "pass"


def test_configs_reject_bad_values():
    with pytest.raises(ValueError, match="methods"):
        cp.LocalizeConfig(methods=("icp",)).validate()
    with pytest.raises(ValueError, match="n_cameras"):
        cs.SensorConfig(n_cameras=5).validate()
    with pytest.raises(ValueError, match="safety_scale"):
        cp.BoxConfig(safety_scale=0.5).validate()
    with pytest.raises(ValueError, match="line_positions"):
        cp.PenConfig(line_positions=12).validate()
    with pytest.raises(ValueError, match="outlier_fraction"):
        cp.PenConfig(outlier_fraction=0.6).validate()
    with pytest.raises(ValueError, match="hole_play_deg"):
        cp.PenConfig(hole_play_deg=-1.0).validate()


def test_cfw_pbd_box_subprocess(tmp_path):
    exe = shutil.which("cfw", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the cfw console script is not installed in this environment")
    env = {**os.environ, "CFW_DEVICE": "cpu"}
    r = subprocess.run([exe, "pbd", "box", "--quick", "--out", str(tmp_path / "b"), "--json"], capture_output=True,
                       text=True, env=env, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["command"] == "pbd box"
    bad = subprocess.run([exe, "pbd", "box", "--set", "p3=[1.2, -0.3, 0.4]", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert bad.returncode == 2 and "collinear" in bad.stderr
