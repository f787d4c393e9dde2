"""Smoke tests of ``cfw safety reproduce / scenarios / bench``, ``cfw reproduce table5.2`` (subprocess, CPU) and
of ``safety_demo_step``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CFW = shutil.which("cfw", path=str(Path(sys.executable).parent)) or "cfw"
ROOT = Path(__file__).resolve().parents[1]
# The checkout under test comes first (the console script may belong to another editable install).
ENV = {**os.environ, "CFW_DEVICE": "cpu", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def cfw(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CFW, *args], capture_output=True, text=True, env=ENV, timeout=600)


def test_reproduce_quick(tmp_path):
    out = tmp_path / "r"
    r = cfw("safety", "reproduce", "--quick", "--json", "--out", str(out), "--sd", "0.3")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in ("stop_distance_cm", "mean_cm", "std_cm", "min_cm", "per_speed", "thesis"):
        assert key in m, key
    assert len(m["stop_distance_cm"]) == 2 and m["min_cm"] >= 30.0 and m["separation_cm"] == pytest.approx(30.0)
    assert "thesis cm" in m["table"] and (out / "table52.txt").read_text().strip() == m["table"].strip()
    for name in ("config.yaml", "metrics.json", "safety.rrd", "table52.txt"):
        assert (out / name).is_file(), name
    from cfw_learn import viz

    ents = viz.read_recording(out / "safety.rrd")
    for e in (
        "/world/obstacle",
        "/runs/x1.0/robot/capsules",
        "/runs/x1.0/sensed_voxels",
        "/runs/x1.0/reserved",
        "/runs/x3.0/colliding",
    ):
        assert e in ents, (e, sorted(ents))


def test_reproduce_bad_argument_exit_2(tmp_path):
    r = cfw("safety", "reproduce", "--sd", "-1", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "separation_m = -1.0" in r.stderr, r.stderr


def test_scenarios_tiny(tmp_path):
    out = tmp_path / "s"
    r = cfw("safety", "scenarios", "--runs", "1", "--tcp-runs", "1", "--set", "kinds=[elbow]", "--set", "paths=[a1]",
            "--set", "no_zone_runs=0", "--set", "camera_width=64", "--set", "camera_height=48", "--json", "--out",
            str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["runs"] == 1 and m["below_sd_default"] == 0, m
    assert m["summary"]["tcp/elbow"]["below_sd"] == 1, m["summary"]
    res = json.loads((out / "scenarios.json").read_text())
    assert [r["variant"] for r in res["records"]] == ["robot", "tcp"]
    for name in ("config.yaml", "metrics.json", "scenarios.json", "scenarios.png", "scenarios.txt"):
        assert (out / name).is_file(), name


def test_reproduce_table52_experiment_quick(tmp_path):
    out = tmp_path / "e"
    r = cfw("reproduce", "table5.2", "--quick", "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    rows = {row["quantity"]: row for row in m["rows"]}
    worst = next(v for k, v in rows.items() if k.startswith("min stop distance, worst-case margin"))
    assert worst["ok"] is True and worst["ours"] >= 25.0, worst
    assert set(m) >= {"deterministic", "noise_mean_margin", "noise_worst_margin", "verdict"}, sorted(m)
    for name in ("table52.txt", "table52.png", "table52_runs.json", "report.md", "metrics.json"):
        assert (out / name).is_file(), name


def test_bench_tiny(tmp_path):
    out = tmp_path / "b"
    r = cfw("safety", "bench", "--cycles", "5", "--baseline-cycles", "2", "--size", "80", "--points", "20000",
            "--cases", "a,b,c", "--json", "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    a, c = m["cases"]["a_1x80x60_depth_cpu"], m["cases"]["c_20000_points_cpu"]
    for case in (a, c):
        assert case["warp"]["cycles"] == 5 and case["warp"]["p99_ms"] >= case["warp"]["p50_ms"] > 0
        for impl in ("numpy", "torch"):
            assert case[impl]["cycles"] == 2 and all(case[impl]["agree_with_warp"].values()), case[impl]
    assert m["cases"]["b_2x80x60_depth_gpu"] == {"skipped": "needs --device cuda"}
    assert (out / "bench.json").is_file() and "p99 ms" in (out / "bench.txt").read_text()


def test_demo_step(tmp_path):
    from safety_gpu import safety_demo_step

    m = safety_demo_step("cpu", tmp_path, tmp_path / "demo.rrd")
    assert len(m["stop_distance_cm"]) == 2 and m["never_below_separation"]
    assert (tmp_path / "safety_demo.json").is_file() and (tmp_path / "demo.rrd").is_file()
