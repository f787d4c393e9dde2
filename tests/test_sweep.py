"""``cfw sweep run``: Ray Tune + Optuna over a command's overrides, repeated over seeds, resumable.

References: each trial's own run folders (the command's config.yaml holds the proposed overrides, its metrics.json
the value the table reports); a second invocation on the same folder runs nothing again and reports the same table.
"""

from __future__ import annotations

import json

import pytest
import yaml

from train._sweep import SweepConfig, dig

SWEEP = {
    "command": "tune impedance",
    "args": ["--quick"],
    "fixed": {
        "stiffnesses": [1e4],
        "grid_points": 2,
        "cem_iterations": 1,
        "cem_population": 8,
        "cem_restarts": 1,
        "map_points": 2,
        "episode_seconds": 0.3,
        "eval_seeds": 1,
    },
    "space": {"cem_init_std": {"uniform": [0.1, 0.8]}, "env.sensor.noise_std": {"choice": [0.05, 0.2]}},
    "seeds": [0, 1],
    "metric": "per_stiffness.0.metrics.steady_state_error",  # finite at this tiny budget (settling may be inf)
    "mode": "min",
    "samples": 2,
    "max_concurrent": 2,
}


@pytest.mark.slow
def test_sweep_runs_resumes_and_reports_the_best(tmp_path):
    pytest.importorskip("ray", reason="Ray is the [scale] extra: pip install 'cfw-learn[scale]'")
    pytest.importorskip("optuna", reason="Optuna is the [scale] extra: pip install 'cfw-learn[scale]'")
    from train.cli import main

    f = tmp_path / "sweep.yaml"
    f.write_text(yaml.safe_dump(SWEEP))
    out = tmp_path / "out"
    assert main(["sweep", "run", str(f), "--out", str(out), "--device", "cpu", "--json"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["trials"] == 2 and res["failed"] == 0 and len(res["rows"]) == 2
    for row in res["rows"]:
        vals = []
        for s in (0, 1):
            run = out / "runs" / row["config_id"] / f"seed_{s}"
            cfg = yaml.safe_load((run / "config.yaml").read_text())
            assert cfg["seed"] == s and cfg["cem_init_std"] == row["overrides"]["cem_init_std"]
            assert cfg["env"]["sensor"]["noise_std"] == row["overrides"]["env.sensor.noise_std"]
            vals.append(dig(json.loads((run / "metrics.json").read_text()), SWEEP["metric"]))
        assert row["values"] == vals and row["objective"] == pytest.approx(sum(vals) / 2, rel=1e-12)
    best = min(res["rows"], key=lambda r: r["objective"])
    assert json.loads((out / "best.json").read_text()) == best == res["best"]
    best_cfg = yaml.safe_load((out / "best_config.yaml").read_text())
    assert best_cfg["cem_init_std"] == best["overrides"]["cem_init_std"]
    assert "| 1 |" in (out / "results.md").read_text()
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/seed_*/metrics.json")}
    assert len(stamps) == 4
    # resume: the same command on the same folder restores Tune's experiment and runs nothing again
    assert main(["sweep", "run", str(f), "--out", str(out), "--device", "cpu", "--json"]) == 0
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/seed_*/metrics.json")} == stamps
    assert json.loads((out / "results.json").read_text())["rows"] == res["rows"]


@pytest.mark.parametrize(
    "change, msg",
    [
        ({"command": "sweep run"}, "command = 'sweep run'"),
        ({"space": {}}, "space = {}"),
        ({"space": {"lr": {"uniform": [1.0, 0.5]}}}, r"space.lr.uniform = \[1.0, 0.5\]"),
        ({"space": {"lr": {"normal": [0, 1]}}}, "space.lr = "),
        ({"mode": "best"}, "mode = 'best'"),
        ({"args": ["--out", "x"]}, "args = "),
        ({"seeds": [1, 1]}, "seeds = "),
        ({"fixed": {"cem_init_std": 0.3}}, "fixed = "),
    ],
)
def test_bad_sweep_names_the_field(change, msg):
    with pytest.raises(ValueError, match=msg):
        SweepConfig.from_dict({**SWEEP, **change}).validate()


def test_dig_reads_dotted_paths_and_names_what_is_missing():
    m = {"a": [{"b": 2.5}], "c": "x"}
    assert dig(m, "a.0.b") == 2.5
    with pytest.raises(ValueError, match="no 'z'"):
        dig(m, "a.0.z")
    with pytest.raises(ValueError, match="expected a finite number"):
        dig(m, "c")
