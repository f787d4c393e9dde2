"""``cfw knife make-dataset | pretrain | train | eval`` on tiny CPU configs: files and numbers."""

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
    r["ds"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "ds"), "--set", "seed=1")
    r["src"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "src"), "--set", "profile=train",
                    "--set", "fractions=[0.5,0.5,0.0]", "--set", "seed=2")  # fmt: skip
    r["ood"] = _run("knife", "make-dataset", "--quick", "--out", str(root / "ood"), "--set", "profile=ood_camera",
                    "--set", "split=ood", "--set", "seed=3")  # fmt: skip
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


def test_family_set_holds_many_knives(runs):
    ds = knife_net.load_dataset(runs["root"] / "src")
    L = np.asarray(ds.params["length_mm"], float)
    lo, hi = knife_net.stream_profile("train").family.length_mm
    assert len(set(L.tolist())) == 8 and lo <= L.min() and L.max() <= hi, "one knife per state, inside the family"
    assert ds.meta["generator"]["profile"] == "train" and ds.meta["generator"]["seed"] == 2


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


def test_eval_keys_match_a_numpy_reference(runs, tmp_path, capsys):
    root = runs["root"]
    m = _run("knife", "eval", "--checkpoint", str(root / "tr" / "best.pt"), "--data", str(root / "ds"),
             "--ood", str(root / "ood"), str(root / "src"), "--out", str(tmp_path / "ev"))  # fmt: skip
    for k in KEYS:
        assert k in m and k in m["ood_camera"] and k in m["train"], k
    assert m["ood_ratio"]["ood_camera"]["mae_dz_mm"] == pytest.approx(m["ood_camera"]["mae_dz_mm"] / m["mae_dz_mm"])
    assert "| ood_camera |" in capsys.readouterr().out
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
    assert (tmp_path / "ev" / "predictions_ood_camera.csv").is_file()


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


def test_make_dataset_json_stdout_stays_clean(tmp_path):
    """Warp's init banner must not reach ``--json`` stdout."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "train.cli", "knife", "make-dataset", "--quick", "--json", "--device",
                        "cpu", "--out", str(tmp_path / "ds")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["images"] == 16


def test_stream_recipe_quick_writes_sets_checkpoint_and_table(tmp_path):
    m = _run("knife", "train", "--stream", "--quick", "--out", str(tmp_path / "r"))
    assert set(m["ood_ratio"]) == {f"ood_{f}" for f in knife_net.OOD_FAMILIES}
    seeds = [knife_net.read_meta(tmp_path / "r" / "data" / n)["generator"]["seed"] for n in
             ["val", "test", *m["ood_ratio"]]]  # fmt: skip
    assert len(set(seeds + [0])) == len(seeds) + 1, "every set and the training stream have their own seed"
    ck = torch.load(tmp_path / "r" / "knife_estimator.pt", weights_only=True)
    assert ck["recipe"]["command"].startswith("cfw") and ck["model_state"]["features.0.0.weight"].dtype == torch.half
    assert m["checkpoint_mb"] < 5.0
    est = knife_net.KnifeEstimator.from_checkpoint(tmp_path / "r" / "knife_estimator.pt", device="cpu")
    ds = knife_net.load_dataset(tmp_path / "r" / "data" / "test")
    full, _ = knife_net.load_checkpoint(tmp_path / "r" / "train" / "best.pt")
    np.testing.assert_allclose(est(ds.read_rgb(0)), knife_net.predict(full, ds.subset([0]), "cpu")[0], atol=0.05)
