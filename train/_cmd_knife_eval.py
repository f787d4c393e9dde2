"""``cfw knife eval | bench`` — the estimator's metrics on a split and per OOD set, and its runtime.

The file-based commands and their shared helpers are in :mod:`train._cmd_knife`.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import Config, atomic_write_text, check

from ._cmd_knife import _knife
from ._command import RunContext, command

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- eval


@dataclasses.dataclass
class KnifeEvalConfig(Config):
    """Evaluate a checkpoint.

    Attributes:
        checkpoint: the knife checkpoint, or ``pretrained`` (the one shipped with the package).
        data: dataset folder; ``split`` of it is evaluated.
        split: split name (``test``; ``all`` for every frame).
        ood: out-of-distribution dataset folders (every frame of each; named by their profile, e.g. ``ood_camera``).
        batch_size: evaluation batch (0 = auto: 1024 on CUDA, 128 on the CPU).
    """

    checkpoint: str = ""
    data: str = ""
    split: str = "test"
    ood: tuple[str, ...] = ()
    batch_size: int = 0

    def validate(self) -> None:
        super().validate()
        ok = self.checkpoint == "pretrained" or Path(self.checkpoint).is_file()
        check(ok, "checkpoint", self.checkpoint, "an existing checkpoint file or 'pretrained'")
        check(Path(self.data, "meta.json").is_file(), "data", self.data, "a dataset folder")
        for d in self.ood:
            check(Path(d, "meta.json").is_file(), "ood", d, "dataset folders")
        check(isinstance(self.batch_size, int) and self.batch_size >= 0, "batch_size", self.batch_size,
              "an int >= 0 (0 = auto)")  # fmt: skip


def _eval_args(p) -> None:
    p.add_argument("--checkpoint", dest="cfg_checkpoint", default=None, metavar="CKPT",
                   help="checkpoint file, or 'pretrained' (the shipped one)")  # fmt: skip
    p.add_argument("--data", dest="cfg_data", default=None, metavar="DIR", help="dataset folder")
    p.add_argument("--ood", dest="cfg_ood", nargs="+", default=None, metavar="DIR",
                   help="out-of-distribution dataset folders (one per factor family)")  # fmt: skip


@command("knife eval", KnifeEvalConfig, add_arguments=_eval_args)
def eval_cmd(cfg: KnifeEvalConfig, ctx: RunContext) -> dict:
    """Metrics with the issue's keys; one nested entry per OOD set, ``ood_ratio`` per family; prints the table."""
    import sys

    kn = _knife()
    ckpt = str(kn.pretrained_checkpoint()) if cfg.checkpoint == "pretrained" else cfg.checkpoint
    model, ck = kn.load_checkpoint(ckpt)
    split = None if cfg.split == "all" else cfg.split
    ds = kn.load_dataset(cfg.data, split=split)
    src = {"generator": ck.get("train_source") or {}}
    out: dict[str, Any] = {"checkpoint": ckpt, "dataset_hash_trained_on": ck.get("dataset_hash")}
    sets = [("test", ds)] + [(_set_name(d), kn.load_dataset(d)) for d in cfg.ood]
    for name, d in sets:
        if kn.shared_states(src, d.meta) or (name != "test" and kn.shared_states(ds.meta, d.meta)):
            log.warning("%s (%s) repeats deformation states of the training run or of the test set: its errors are "
                        "not held-out errors (make sets with distinct seeds)", name, d.root)  # fmt: skip
        pred = kn.predict(model, d, str(ctx.device), batch_size=cfg.batch_size)
        m = kn.metrics_from_predictions(pred, d.labels, model.label_ranges)
        m["dataset"] = str(d.root)
        suffix = "" if name == "test" else "_" + name
        kn.plot_pred_vs_true(pred, d.labels, ctx.path(f"pred_vs_true{suffix}.png"), title=f"{name} ({d.root.name})")
        atomic_write_text(ctx.path(f"predictions{suffix}.csv"), _predictions_csv(d.ids, d.labels, pred))
        if name == "test":
            out.update(m)
            out["test"] = m
        else:
            out[name] = m
    keys = ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg")
    out["ood_ratio"] = {n: {k: out[n][k] / out[k] for k in keys} for n, _ in sets[1:]}
    table = kn.mae_table(out)
    atomic_write_text(ctx.path("mae_table.md"), table)
    (sys.stderr if ctx.json else sys.stdout).write(table)
    return out


def _set_name(root: str) -> str:
    gen = _knife().read_meta(root).get("generator") or {}
    return str(gen.get("profile") or Path(root).name)


def _predictions_csv(ids, labels: np.ndarray, pred: np.ndarray) -> str:
    """Per-frame truth and prediction, joinable with the dataset's labels.csv (and its generation parameters) by id."""
    rows = ["id,dx_mm,dz_mm,dphi_deg,pred_dx_mm,pred_dz_mm,pred_dphi_deg"]
    rows += [f"{i}," + ",".join(f"{v:.6g}" for v in (*t, *p)) for i, t, p in zip(ids, labels, pred, strict=True)]
    return "\n".join(rows) + "\n"


# ---------------------------------------------------------------------------------------------- bench


@dataclasses.dataclass
class KnifeBenchConfig(Config):
    """Runtime (and simulator) benchmark, side by side in one process (``benchmarks/knife.py``).

    Attributes:
        checkpoint: knife checkpoint to time (empty = the default model with random weights).
        sim: also measure the streamed generator's throughput (``knife_net.stream_throughput``).
        cpu: include the CPU rows (the CUDA rows run whenever the device is CUDA).
        quick: smoke run (30 calls, small batches).
    """

    checkpoint: str = ""
    sim: bool = True
    cpu: bool = True
    quick: bool = False


def _bench_args(p) -> None:
    p.add_argument("--checkpoint", dest="cfg_checkpoint", default=None, metavar="CKPT", help="checkpoint")
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _bench_module():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "knife.py"
    if not path.is_file():
        raise ValueError(f"benchmarks/knife.py not found at {path}: run cfw knife bench from a source checkout")
    spec = importlib.util.spec_from_file_location("cfw_bench_knife", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@command("knife bench", KnifeBenchConfig, add_arguments=_bench_args)
def bench(cfg: KnifeBenchConfig, ctx: RunContext) -> dict:
    """Run ``benchmarks/knife.py`` with this command's device and out folder."""
    argv = ["--device", str(ctx.device), "--out", str(ctx.path("bench_knife.json"))]
    argv += ["--checkpoint", cfg.checkpoint] if cfg.checkpoint else []
    argv += ["--sim"] if cfg.sim else []
    argv += ["--skip-cpu"] if not cfg.cpu else []
    argv += ["--quick"] if cfg.quick else []
    return _bench_module().run(argv)
