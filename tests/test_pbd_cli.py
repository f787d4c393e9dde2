"""Smoke runs of ``cfw pbd calibrate-pen | box | localize`` and ``cfw safety calibrate-sensor`` (quick configs)."""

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
from train._command import REGISTRY, RunContext


def _ctx(tmp_path: Path, name: str) -> RunContext:
    out = tmp_path / name.replace(" ", "_")
    out.mkdir()
    return RunContext(device=resolve_device("cpu"), out=out, rerun=None, json=False, name=name)


def test_commands_registered():
    assert {"pbd calibrate-pen", "pbd box", "pbd localize", "safety calibrate-sensor"} <= set(REGISTRY)


def test_calibrate_pen_quick(tmp_path):
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\n## Other section\n\nkept\n")
    cfg = cp.PenConfig(quick=True, results_md=str(md))
    cfg.validate()
    m = cp.calibrate_pen(cfg, _ctx(tmp_path, "pbd calibrate-pen"))
    assert m["pivot_noise_free_rms_mm"] <= 1e-3
    assert m["orientation_noise_free"]["after"]["max"] <= 1e-3
    assert m["orientation_noisy"]["after"]["rms"] <= 1.5
    assert m["line_pen"]["phase2"]["rms"] < m["line_pen"]["phase1"]["rms"]
    text = md.read_text()
    assert "## Other section\n\nkept" in text and cp.SECTION in text and "Table 4.5" in text
    cp.calibrate_pen(cfg, _ctx(tmp_path, "again"))  # the block is replaced, not duplicated
    assert md.read_text().count("<!-- issue7:pen begin -->") == 1


def test_calibrate_pen_recording(tmp_path):
    T_IP = pbd.point_pen()
    pos, z = pbd.hole_tool()
    rec = pbd.simulate_holes(T_IP, pos, z, 4, seed=0)
    path = tmp_path / "rec.npz"
    np.savez(path, pivot=pbd.simulate_pivot(T_IP, 50, seed=1), holes=rec.T_0_I, z_ref=rec.z_ref)
    m = cp.calibrate_pen(cp.PenConfig(recording=str(path)), _ctx(tmp_path, "rec"))
    np.testing.assert_allclose(np.asarray(m["T_I_P"])[:3, 2], T_IP[:3, 2], atol=1e-6, err_msg="axis from recording")
    np.testing.assert_allclose(np.asarray(m["T_I_P"])[:3, 3], T_IP[:3, 3], atol=1e-9, err_msg="tip from recording")


def test_box_quick(tmp_path):
    ctx = _ctx(tmp_path, "pbd box")
    m = cp.box(cp.BoxConfig(quick=True), ctx)
    scene = pbd.load_scene(ctx.path("scene.json"))
    assert len(scene.boxes) == 1 and m["exact_errors"][0] < 1e-9
    mv = json.loads(ctx.path("moveit_collision_objects.json").read_text())
    np.testing.assert_allclose(mv[0]["primitives"][0]["dimensions"], 1.1 * np.array([0.3, 0.5, 0.4]), atol=1e-12)
    m2 = cp.box(cp.BoxConfig(quick=True, name="b2", scene=str(ctx.path("scene.json"))), _ctx(tmp_path, "b2"))
    assert m2["n_boxes"] == 2


def test_localize_quick(tmp_path):
    m = cp.localize(cp.LocalizeConfig(quick=True, methods=("multistart",)), _ctx(tmp_path, "pbd localize"))
    r = m["kr10_base/multistart"]
    assert r["translation_mm"]["max"] <= 2.0 and r["rotation_deg"]["max"] <= 0.5


def test_calibrate_sensor_quick(tmp_path):
    ctx = _ctx(tmp_path, "safety calibrate-sensor")
    m = cp.calibrate_sensor(cp.SensorConfig(quick=True, methods=("multistart",)), ctx)
    r = m["camera0/multistart"]
    assert r["translation_mm"] <= 10.0 and r["rotation_deg"] <= 0.5
    assert "Robot detection" in ctx.path("tables.md").read_text()


def test_configs_reject_bad_values():
    with pytest.raises(ValueError, match="methods"):
        cp.LocalizeConfig(methods=("icp",)).validate()
    with pytest.raises(ValueError, match="n_cameras"):
        cp.SensorConfig(n_cameras=5).validate()
    with pytest.raises(ValueError, match="safety_scale"):
        cp.BoxConfig(safety_scale=0.5).validate()
    with pytest.raises(ValueError, match="line_positions"):
        cp.PenConfig(line_positions=12).validate()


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
