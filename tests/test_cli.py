"""The installed ``cfw`` console script: info, demo, common flags, errors (subprocess, CPU)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

CFW = shutil.which("cfw", path=str(Path(sys.executable).parent)) or "cfw"
ENV = {**os.environ, "CFW_DEVICE": "cpu"}


def cfw(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([CFW, *args], capture_output=True, text=True, env=ENV, cwd=cwd, timeout=600)


def test_info_json(tmp_path):
    r = cfw("info", "--json", "--out", str(tmp_path / "info"))
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["devices"]["resolved"] == "cpu"
    assert info["packages"]["warp-lang"] and info["packages"]["mujoco"]
    assert "warp" in info["warp_kernel_cache"]
    assert json.loads((tmp_path / "info" / "metrics.json").read_text()) == info


def test_demo_json_writes_outputs(tmp_path):
    out = tmp_path / "demo"
    r = cfw(
        "demo", "--json", "--out", str(out), "--set", "batch=256", "--set", "trajectory_steps=10",
        "--set", "contact_seconds=1.5",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["batch"] == 256 and m["device"] == "cpu"
    assert m["warp_vs_torch"]["frames_max_abs"] < 1e-6
    assert m["warp_vs_mujoco"]["tcp_pos_max_abs_m"] < 1e-9
    # compliance step: force control against 1e3/1e4/1e5 N/m springs, 20 N target (bars: issue 3 tests)
    assert [w["env_stiffness"] for w in m["compliance"]["worlds"]] == [1e3, 1e4, 1e5]
    assert m["compliance"]["worlds"][1]["final_force_error"] < 0.5 and m["compliance"]["faults"] == 0
    # knife step: the shipped estimator (or, without one, a tiny one trained on the spot) on fresh renders
    k = m["knife"]
    assert (
        k["test"]["n"] == k["frames"] == 96
        and np.isfinite([k["test"][c] for c in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg")]).all()
    )
    for name in (
        "config.yaml",
        "metrics.json",
        "demo.rrd",
        "kr10.xml",
        "kr10.urdf",
        "contact_force.png",
        "knife_pred_vs_true.png",
        "knife_frames.png",
        "knife_demo.json",
    ):
        assert (out / name).is_file(), name
    assert yaml.safe_load((out / "config.yaml").read_text())["batch"] == 256
    from cfw_learn import viz

    entities = viz.read_recording(out / "demo.rrd")
    assert any(e.startswith("/world/kr10") or e.startswith("world/kr10") for e in entities), sorted(entities)


def test_default_out_and_human_output(tmp_path):
    r = cfw("info", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    runs = list((tmp_path / "runs" / "info").iterdir())
    assert len(runs) == 1 and (runs[0] / "metrics.json").is_file()
    assert f"outputs in {runs[0].resolve()}" in r.stdout


def test_config_file_and_rerun_flag(tmp_path):
    (tmp_path / "c.yaml").write_text(
        "batch: 8\ntrajectory_steps: 3\nmujoco_checks: 2\ncontact_seconds: 0\nknife: false\n"
    )
    rrd = tmp_path / "x.rrd"
    r = cfw(
        "demo",
        "--config",
        str(tmp_path / "c.yaml"),
        "--rerun",
        str(rrd),
        "--out",
        str(tmp_path / "o"),
        "--json",
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["batch"] == 8 and rrd.is_file()


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["demo", "--set", "batch=0"], "batch = 0: expected an integer >= 1"),
        (["demo", "--set", "tool=hammer"], "tool = 'hammer'"),
        (["demo", "--device", "cuda"], "device 'cuda'"),
        (["info", "--set", "nope=1"], "unknown key 'nope'"),
    ],
)
def test_bad_input_exit_2(tmp_path, args, match):
    if "cuda" in args:
        from cfw_learn import cuda_device_count

        if cuda_device_count():
            pytest.skip("machine has a GPU")
    r = cfw(*args, "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and match in r.stderr, r.stderr


def test_groups_listed_and_empty_group_exit_2():
    r = cfw("--help")
    for g in ("safety", "knife", "tune", "train", "control", "plaster", "bench", "reproduce", "demo", "info"):
        assert g in r.stdout
    assert cfw("plaster").returncode == 2


ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "torch", "warp", "scipy", "mujoco", "cfw_learn", "safety_gpu", "knife_net", "envs", "controllers")


def test_help_is_fast_silent_and_imports_no_command():
    """`cfw --help` and `cfw <group>` read the declared table only: no command module, no torch/Warp, no warning."""
    cmd = [sys.executable, "-m", "train.cli", "--help"]
    subprocess.run(cmd, capture_output=True, cwd=ROOT, timeout=60)  # warm the file cache
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=60)
    wall = time.perf_counter() - t0
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert wall <= 3.0, f"cfw --help took {wall:.2f} s (bound 3 s on a loaded CI runner; 1.5 s is the goal)"
    for g in ("safety", "knife", "pbd", "reproduce", "demo", "info"):
        assert g in r.stdout
    probe = (
        "import sys\nfrom train.cli import main\n"
        "for argv in (['--help'], ['safety'], ['reproduce', '--help']):\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
    assert "calibrate-sensor" in r.stderr and "table4.2" in r.stdout, "group listings come from the table"


def test_declared_table_matches_registry_and_every_command_parses():
    """Each declared command is registered by its module (and nothing else is registered); each one's parser builds."""
    import pkgutil

    import train
    from train._command import REGISTRY
    from train._declared import declared
    from train.cli import build_parser

    for m in pkgutil.iter_modules(train.__path__):
        if m.name.startswith("_cmd_"):
            __import__(f"train.{m.name}")
    table = declared()
    assert set(REGISTRY) == set(table)
    for name, (module, text) in table.items():
        assert REGISTRY[name].run.__module__ == f"train.{module}" and REGISTRY[name].help == text
        positional = {"sweep run": ["sweep.yaml"]}.get(name, [])  # commands with a required positional argument
        args = build_parser(name).parse_args([*name.split(), *positional, "--device", "cpu", "--out", "x"])
        assert args._cmd.name == name and args.device == "cpu"


def test_registration_errors():
    from cfw_learn import Config
    from train._command import command

    with pytest.raises(TypeError, match="help string lives in train._declared.COMMANDS"):
        command("pbd box", "a help string", Config)
    with pytest.raises(ValueError, match="is not declared"):
        command("pbd nothing", Config)
    with pytest.raises(ValueError, match="declared in train._cmd_pbd"):
        command("pbd box", Config)(lambda cfg, ctx: {})
    r = subprocess.run(
        [sys.executable, "-m", "train.cli", "pbd", "nothing"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert r.returncode == 2 and "invalid choice: 'nothing'" in r.stderr


@pytest.mark.slow
def test_reproduce_all_quick_runs_every_experiment_and_writes_one_report(tmp_path):
    """``cfw reproduce all --quick``: every registered experiment runs, none fails a bar, one report holds them all."""
    from train.cli import main
    from train.experiments import EXPERIMENTS

    out = tmp_path / "all"
    assert main(["reproduce", "all", "--quick", "--device", "cpu", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["experiments"]) == set(EXPERIMENTS)
    failed = {k: v for k, v in m["experiments"].items() if v["verdict"] == "fail"}
    assert not failed, f"quick profiles failing a bar: {failed}"
    report = (out / "report.md").read_text()
    assert all(f"## {name} — " in report for name in EXPERIMENTS)
