"""``cfw knife make-dataset | pretrain | train | eval | report | bench`` on tiny CPU configs: files and numbers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import knife_net
from train.cli import main

PNG = b"\x89PNG\r\n\x1a\n"
KEYS = ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg", "p95_dx_mm", "p95_dz_mm", "p95_dphi_deg", "r2", "pct_range")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _run(*argv: str) -> dict:
    out = Path(argv[argv.index("--out") + 1])
    assert main([*argv, "--device", "cpu"]) == 0
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("knife_cli")
    r = {"root": root}
    r["ds"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "ds"), "--set", "workers=1")
    r["src"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "src"), "--set", "source_knives=2",
                    "--set", "fractions=[0.5,0.5,0.0]", "--set", "workers=1")  # fmt: skip
    r["ood"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "ood"), "--set", "profile=ood",
                    "--set", "split=ood", "--set", "workers=1")  # fmt: skip
    r["pre"] = _run("knife", "pretrain", "--quick", "--data", str(root / "src"), "--out", str(root / "pre"),
                    "--set", "blur_sigma_px=0.5", "--set", "lcn_sigma_px=4")  # fmt: skip
    r["tr"] = _run("knife", "train", "--quick", "--data", str(root / "ds"), "--pretrained",
                   str(root / "pre" / "best.pt"), "--out", str(root / "tr"))  # fmt: skip
    return r


def test_make_dataset_writes_a_loadable_dataset_with_state_splits(runs):
    root = runs["root"]
    ds = knife_net.load_dataset(root / "ds")
    assert len(ds) == runs["ds"]["images"] == 16
    assert runs["ds"]["dataset_hash"] == knife_net.dataset_hash(root / "ds")
    splits_of_state: dict[int, set] = {}
    for s, sp in zip(ds.state_ids, ds.splits, strict=True):
        splits_of_state.setdefault(int(s), set()).add(sp)
    assert all(len(v) == 1 for v in splits_of_state.values()), "a deformation state spans two splits"
    lab = np.asarray(ds.labels)
    np.testing.assert_allclose(lab.min(0), list(runs["ds"]["label_min"].values()), rtol=1e-5, atol=1e-5)
    assert set(knife_net.load_dataset(root / "ood").splits) == {"ood"}
    assert (root / "ds" / "rgb").is_dir() and (root / "ds" / "config.yaml").is_file()


def test_source_set_scales_labels_to_the_nominal_knife(runs):
    ds = knife_net.load_dataset(runs["root"] / "src")
    p = ds.params
    L = np.asarray(p["knife_length_mm"], float)
    assert len(set(L.tolist())) == 2, "two sampled knives"
    np.testing.assert_allclose(np.asarray(ds.labels)[:, 0], np.asarray(p["dx_true_mm"], float) * 100.0 / L,
                               rtol=1e-4, atol=1e-4)  # fmt: skip


def test_pretrain_and_transfer_write_loadable_checkpoints(runs):
    root = runs["root"]
    model, ck = knife_net.load_checkpoint(root / "tr" / "best.pt")
    assert ck["dataset_hash"] == knife_net.dataset_hash(root / "ds")
    pre, _ = knife_net.load_checkpoint(root / "pre" / "best.pt")
    # The frozen recipe: backbone blocks before the last one are the pretrained ones, bit for bit.
    a, b = pre.state_dict(), model.state_dict()
    assert torch.equal(a["features.0.0.weight"], b["features.0.0.weight"])
    assert torch.equal(a["features.17.conv.0.0.weight"], b["features.17.conv.0.0.weight"])
    assert (root / "tr" / "loss.png").read_bytes()[:8] == PNG
    # The transfer keeps the pretrained network's input filtering (not the dataset's none) unless told otherwise.
    assert ck["preprocess"]["blur_sigma_px"] == 0.5 == pre.preprocess["blur_sigma_px"]
    assert ck["preprocess"]["lcn_sigma_px"] == 4 == pre.preprocess["lcn_sigma_px"]
    ds_pre = knife_net.read_meta(root / "ds")["preprocess"]
    assert ds_pre.get("blur_sigma_px", 0.0) == 0.0 and ds_pre.get("lcn_sigma_px", 0.0) == 0.0


def test_eval_keys_match_a_numpy_reference_and_report_writes_results(runs, tmp_path):
    root = runs["root"]
    m = _run("knife", "eval", "--checkpoint", str(root / "tr" / "best.pt"), "--data", str(root / "ds"),
             "--ood", str(root / "ood"), "--out", str(tmp_path / "ev"))  # fmt: skip
    for k in KEYS:
        assert k in m and k in m["ood"], k
    model, _ = knife_net.load_checkpoint(root / "tr" / "best.pt")
    ds = knife_net.load_dataset(root / "ds", split="test", preprocess=model.preprocess)
    pred = knife_net.predict(model, ds, "cpu")
    err = np.abs(pred - np.asarray(ds.labels))
    np.testing.assert_allclose([m["mae_dx_mm"], m["mae_dz_mm"], m["mae_dphi_deg"]], err.mean(0), rtol=1e-5)
    assert (tmp_path / "ev" / "pred_vs_true.png").read_bytes()[:8] == PNG
    with open(tmp_path / "ev" / "predictions.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["id"] for r in rows] == list(ds.ids)
    got = np.array([[float(r[f"pred_{k}"]) for k in ("dx_mm", "dz_mm", "dphi_deg")] for r in rows])
    np.testing.assert_allclose(got, pred, rtol=1e-5, atol=1e-5)  # 6 significant digits in the file
    assert (tmp_path / "ev" / "predictions_ood.csv").is_file()
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\n## Other\n\ntext\n")
    _run("knife", "report", "--set", f"eval={tmp_path / 'ev' / 'metrics.json'}", "--set", f"results_md={md}",
         "--out", str(tmp_path / "rep"))  # fmt: skip
    text = md.read_text()
    assert "## Knife shape estimator (issue 5)" in text and "## Other\n\ntext" in text
    assert f"| {m['mae_dx_mm']:.3f} |" in text


def test_study_runs_both_arms(runs, tmp_path):
    root = runs["root"]
    m = _run("knife", "train", "--quick", "--data", str(root / "ds"), "--pretrained", str(root / "pre" / "best.pt"),
             "--samples", "4", "8", "--out", str(tmp_path / "st"))  # fmt: skip
    assert sorted((r["n_samples"], r["method"]) for r in m["study"]) == [
        (4, "scratch"), (4, "transfer"), (8, "scratch"), (8, "transfer")]  # fmt: skip
    assert (tmp_path / "st" / "mae_vs_samples.png").read_bytes()[:8] == PNG


def test_bad_input_exits_2(tmp_path, capsys):
    assert main(["knife", "train", "--data", str(tmp_path / "missing"), "--device", "cpu"]) == 2
    assert "data" in capsys.readouterr().err


def test_make_dataset_json_stdout_stays_clean_with_worker_processes(tmp_path):
    """Spawned simulator workers must not print Warp's init banner into ``--json`` stdout."""
    import subprocess
    import sys

    cfw = Path(sys.executable).with_name("cfw")
    r = subprocess.run([str(cfw), "knife", "make-dataset", "--quick", "--json", "--device", "cpu", "--set", "workers=2",
                        "--out", str(tmp_path / "ds")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["images"] == 16
