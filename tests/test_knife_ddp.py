"""Data-parallel knife training under torchrun (gloo on the CPU): two ranks step like one process on the global batch.

The reference is the single-process run of the same config (the path without torch.distributed). The weight
comparison runs in float64: in float32 one AdamW step turns summation-order noise into ±lr updates on gradient
components that are zero in exact arithmetic (BatchNorm biases feeding another BatchNorm), so two single-process runs
that only permute the rows of the batch already differ by 2·lr there; in float64 that noise is ~1e-17 and the
ranks must agree to 1e-6.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_knife_dataset import write_toy

from knife_net import ModelConfig, build_model
from knife_net._ddp import DistInfo, rank_seed
from knife_net._train import seed_everything

ROOT = Path(__file__).resolve().parents[1]
ONE_STEP = ROOT / "tests" / "ddp_one_step.py"
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp") / "ds"
    write_toy(root, n_states=12, frames=2, fractions={"train": 0.75, "val": 0.25})
    return root


def _run(cmd: list[str], timeout: float = 240) -> None:
    r = subprocess.run(cmd, env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-4000:]}"


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path / "last.pt", weights_only=False)["model_state"]


def test_torchrun_two_ranks_equal_one_process_after_one_step(toy, tmp_path):
    _run([sys.executable, str(ONE_STEP), str(toy), str(tmp_path / "one"), "float64", "1"])
    _run([*TORCHRUN, str(ONE_STEP), str(toy), str(tmp_path / "ddp"), "float64", "1"])
    one, ddp = _state(tmp_path / "one"), _state(tmp_path / "ddp")
    assert set(one) == set(ddp)
    floats = [k for k, v in one.items() if torch.is_tensor(v) and v.is_floating_point()]
    worst = max(floats, key=lambda k: float((one[k].double() - ddp[k].double()).abs().max()))
    msg = f"rank-0 weights after one step differ from one process's most at {worst}"
    torch.testing.assert_close(ddp[worst].double(), one[worst].double(), atol=1e-6, rtol=0, msg=msg)
    # not vacuous: the step moved the weights (AdamW's first step moves each by about lr = 1e-3)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        seed_everything(3)
        init = build_model(ModelConfig(width_mult=0.35, head=(32, 16), trainable="all"), "none").state_dict()
    finally:
        torch.set_default_dtype(default)
    moved = max(float((one[k].double() - init[k].double()).abs().max()) for k in floats if k.endswith("weight"))
    assert moved > 5e-4, f"one step moved the weights by at most {moved:g}: expected about lr = 1e-3"


def test_cfw_knife_train_under_torchrun_writes_once_on_rank_0(toy, tmp_path):
    out = tmp_path / "run"
    keys = ("epochs=1", "batch_size=8", "steps_per_epoch=2", "model.width_mult=0.35", "warmup_epochs=0")
    sets = [a for k in (*keys, "num_workers=1") for a in ("--set", f"train.{k}")]
    _run([*TORCHRUN, "-m", "train.cli", "knife", "train", "--data", str(toy), "--out", str(out), "--device", "cpu",
          "--json", *sets])  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    assert m["world_size"] == 2 and m["command"] == "knife train"
    assert m["val"]["n"] > 0, "rank 0 evaluated the validation set"
    assert {"best.pt", "last.pt", "config.yaml", "loss.png"} <= {p.name for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")], "no partial files left"


def test_cfw_under_torchrun_needs_out(monkeypatch, capsys, toy):
    from train.cli import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert main(["knife", "train", "--data", str(toy), "--device", "cpu"]) == 2
    assert "WORLD_SIZE=2" in capsys.readouterr().err


def test_rank_seeds_are_disjoint_and_rank_0_keeps_the_seed():
    assert rank_seed(7, DistInfo()) == 7
    seeds = {rank_seed(s, DistInfo(rank=r, world=4)) for s in range(100) for r in range(4)}
    assert len(seeds) == 400
