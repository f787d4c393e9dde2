"""``cfw knife make-dataset | pretrain | train | eval | bench`` — the knife shape estimator.

- ``make-dataset``: a seeded set of a stream profile (target knife, knife family, one per OOD factor family) in the
  documented format (docs/DATASET.md), rendered by ``knife_net.KnifeStream``.
- ``train --stream``: the one-command recipe (``knife_net.run_stream_recipe``): seeded val/test/OOD sets, training
  from scratch on fresh device-rendered frames, evaluation per OOD family, the compact ``knife_estimator.pt``.
- ``pretrain`` / ``train --data``: the file path (every layer, or the thesis's frozen last five layers from a
  pretrained checkpoint); ``--samples 100 300 1000 3000`` runs the transfer-vs-scratch study.
- ``eval``: the metric keys on a split and per OOD set, predicted-vs-true PNGs, ``predictions.csv``, the MAE table.
- ``bench``: runtime (CPU batch 1 with preprocessing; CUDA batch 1 and batched) and the streamed generator's throughput.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import Config, atomic_write_json, atomic_write_text, check

from ._command import RunContext, command

log = logging.getLogger(__name__)


def _knife():
    import knife_net

    return knife_net


# ---------------------------------------------------------------------------------------------- training


@dataclasses.dataclass
class KnifeTrainConfig(Config):
    """A training run (``pretrain``/``train``).

    Attributes:
        data: dataset folder (its ``train`` and ``val`` splits are used; ``test`` for the study).
        stream: run the streamed recipe instead (``knife_net.run_stream_recipe``: seeded val/test/OOD sets on disk,
            training from scratch on fresh device-rendered frames, evaluation per OOD family, ``knife_estimator.pt``).
        recipe: the streamed recipe's settings (``knife_net.StreamRecipe``; ``--set recipe.train.epochs=…``).
        pretrained: knife checkpoint to transfer from (``train`` only; empty = ``train.weights``).
        samples: the MAE-vs-target-samples study: for each n, a transfer run and a from-scratch run on n
            training frames (empty = one run on all frames).
        study_steps: optimizer steps per study run (epochs follow from n and the batch size).
        input_size: network input side in pixels (0 = the ``pretrained`` checkpoint's, else the dataset's
            ``preprocess.input_size``).
        blur_sigma_px: fixed Gaussian low-pass of the network input in input pixels (``PreprocessParams.
            blur_sigma_px``; negative, the default = the ``pretrained`` checkpoint's, else the dataset's). Stored in
            the checkpoint, so the runtime and ``cfw knife eval`` filter the same way.
        lcn_sigma_px: local contrast normalization window of the network input (``PreprocessParams.lcn_sigma_px``,
            0 = off; negative, the default = the ``pretrained`` checkpoint's, else the dataset's). Stored in the
            checkpoint like ``blur_sigma_px``.
        train: the training config (knife_net.TrainConfig).
        quick: tiny smoke profile (2 epochs, 64 px input).
    """

    data: str = ""
    stream: bool = False
    recipe: Any = None
    pretrained: str = ""
    samples: tuple[int, ...] = ()
    study_steps: int = 600
    input_size: int = 0
    blur_sigma_px: float = -1.0
    lcn_sigma_px: float = -1.0
    train: Any = None
    quick: bool = False

    def __post_init__(self) -> None:
        if self.train is None or isinstance(self.train, dict):
            self.train = _knife().TrainConfig.from_dict(self.train or {})
        if self.recipe is None or isinstance(self.recipe, dict):
            self.recipe = _knife().StreamRecipe.from_dict(self.recipe or {})

    def validate(self) -> None:
        super().validate()
        if self.stream:
            check(not self.data, "data", self.data, "no dataset with --stream (the recipe renders its own)")
            return
        check(bool(self.data) and Path(self.data, "meta.json").is_file(), "data", self.data, "a dataset folder")
        check(self.pretrained == "" or Path(self.pretrained).is_file(), "pretrained", self.pretrained, "a checkpoint")
        check(all(int(n) >= 1 for n in self.samples), "samples", self.samples, "ints >= 1")
        check(self.study_steps >= 1, "study_steps", self.study_steps, "an int >= 1")
        check(self.input_size == 0 or 32 <= self.input_size <= 1024, "input_size", self.input_size, "0 or 32..1024")
        check(math.isfinite(self.blur_sigma_px) and self.blur_sigma_px <= 16, "blur_sigma_px", self.blur_sigma_px,
              "a number <= 16 (input pixels; negative = the dataset's)")  # fmt: skip
        check(math.isfinite(self.lcn_sigma_px) and self.lcn_sigma_px <= 256, "lcn_sigma_px", self.lcn_sigma_px,
              "a number <= 256 (input pixels, 0 = off; negative = the dataset's)")  # fmt: skip


def _train_args(p) -> None:
    p.add_argument("--data", dest="cfg_data", default=None, metavar="DIR", help="dataset folder")
    p.add_argument(
        "--stream",
        dest="cfg_stream",
        action="store_const",
        const=True,
        default=None,
        help="the streamed recipe: train on fresh device-rendered frames (knife_net.run_stream_recipe)",
    )
    p.add_argument("--pretrained", dest="cfg_pretrained", default=None, metavar="CKPT", help="transfer from CKPT")
    p.add_argument("--samples", dest="cfg_samples", type=int, nargs="+", default=None, help="MAE-vs-samples study")
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _train_cfg(cfg: KnifeTrainConfig, ctx: RunContext):
    t = dataclasses.replace(cfg.train, device=str(ctx.device))
    if cfg.quick:
        t = dataclasses.replace(t, epochs=2, batch_size=16, eval_batch_size=64, num_workers=2)
    return t


# PreprocessParams fields that KnifeTrainConfig overrides (negative = keep) and a transfer takes from its checkpoint.
_INPUT_FILTERS = ("blur_sigma_px", "lcn_sigma_px")


def _load(cfg: KnifeTrainConfig, *splits: str) -> tuple:
    """The dataset's ``splits``, validated and read once (labels, PNG headers) and then divided by split."""
    kn = _knife()
    pre = None
    over: dict[str, Any] = {}
    if cfg.pretrained:  # a transfer keeps the pretrained network's input filtering (the crop stays the data's)
        ck_pre = kn.load_checkpoint(cfg.pretrained)[1].get("preprocess") or {}
        over.update({k: ck_pre[k] for k in ("input_size", *_INPUT_FILTERS) if k in ck_pre})
    size = 64 if cfg.quick else cfg.input_size
    if size:
        over["input_size"] = size
    over.update({k: getattr(cfg, k) for k in _INPUT_FILTERS if getattr(cfg, k) >= 0})
    if over:
        pre = kn.PreprocessParams.from_dict({**kn.read_meta(cfg.data).get("preprocess", {}), **over})
    ds = kn.load_dataset(cfg.data, preprocess=pre)
    names = np.asarray(ds.splits)
    out = []
    for split in splits:
        idx = np.flatnonzero(names == split)
        if not len(idx):
            raise kn.DatasetError(f"dataset {cfg.data!r}: split [{split!r}] has no rows "
                                  f"(splits present: {sorted(set(ds.splits))})")  # fmt: skip
        out.append(ds.subset(idx))
    return tuple(out)


@command("knife pretrain", KnifeTrainConfig, add_arguments=_train_args)
def pretrain(cfg: KnifeTrainConfig, ctx: RunContext) -> dict:
    """Pretrain; writes best.pt/last.pt, config, metrics, loss curve."""
    kn = _knife()
    tr, va = _load(cfg, "train", "val")
    res = kn.pretrain(_train_cfg(cfg, ctx), tr, va, ctx.out, progress=not ctx.json)
    return {"checkpoint": str(ctx.out / "best.pt"), **_scalars(res)}


def _scalars(d: dict) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float, str, bool)) or k in ("val", "best")}


def _study_run(cfg: KnifeTrainConfig, tcfg, n: int, arm: str, tr, va, out: Path) -> dict:
    kn = _knife()
    bs = max(8, min(tcfg.batch_size, n // 2))
    epochs = max(2, math.ceil(cfg.study_steps / max(1, n // bs)))
    if cfg.quick:
        epochs = 2
    t = dataclasses.replace(tcfg, max_train_samples=n, batch_size=bs, epochs=epochs, eval_every=max(1, epochs // 4))
    if arm == "transfer":
        kn.transfer(t, cfg.pretrained, tr, va, out, progress=False)
    else:  # the same architecture as the transfer arm (the pretrained checkpoint's), every layer trained
        arch = kn.checkpoint_model_config(cfg.pretrained)
        t = dataclasses.replace(t, weights="none", model=dataclasses.replace(arch, trainable="all"))
        kn.train(t, tr, va, out, progress=False)
    return {"n_samples": n, "method": arm, "epochs": epochs, "batch_size": bs}


@command("knife train", KnifeTrainConfig, add_arguments=_train_args)
def train_cmd(cfg: KnifeTrainConfig, ctx: RunContext) -> dict:
    """One training run, or the transfer-vs-scratch study over ``samples``."""
    from tqdm.auto import tqdm

    kn = _knife()
    if cfg.stream:
        return _stream_recipe(cfg, ctx)
    tcfg = _train_cfg(cfg, ctx)
    if not cfg.samples:
        tr, va = _load(cfg, "train", "val")
        if cfg.pretrained:
            res = kn.transfer(tcfg, cfg.pretrained, tr, va, ctx.out, progress=not ctx.json)
        else:
            res = kn.train(tcfg, tr, va, ctx.out, progress=not ctx.json)
        return {"checkpoint": str(ctx.out / "best.pt"), **_scalars(res)}
    check(bool(cfg.pretrained), "pretrained", cfg.pretrained, "a pretrained checkpoint for the study's transfer arm")
    tr, va, te = _load(cfg, "train", "val", "test")
    rows = []
    arms = [(n, a) for n in cfg.samples for a in ("transfer", "scratch")]
    for n, arm in tqdm(arms, desc="study", disable=ctx.json):
        run_dir = ctx.out / f"{arm}_{n}"
        row = _study_run(cfg, tcfg, int(n), arm, tr, va, run_dir)
        model, _ = kn.load_checkpoint(run_dir / "best.pt")
        row.update(kn.evaluate(model, te, str(ctx.device)))
        rows.append(row)
        log.info("study %s n=%d: MAE %.3f mm / %.3f mm / %.3f deg", arm, n, row["mae_dx_mm"], row["mae_dz_mm"],
                 row["mae_dphi_deg"])  # fmt: skip
        atomic_write_json(ctx.out / "study.json", {"rows": rows})
    kn.plot_mae_vs_samples(rows, ctx.out / "mae_vs_samples.png")
    table = study_table(rows)
    atomic_write_text(ctx.out / "study.md", table)
    return {"study": rows, "table_md": table, "png": str(ctx.out / "mae_vs_samples.png")}


def _stream_recipe(cfg: KnifeTrainConfig, ctx: RunContext) -> dict:
    import shlex
    import sys

    kn = _knife()
    r = cfg.recipe
    if cfg.quick:
        tiny = kn.PreprocessParams(input_size=64, blur_sigma_px=1.0)
        t = dataclasses.replace(r.train, epochs=2, steps_per_epoch=2, batch_size=16)
        r = dataclasses.replace(r, batch=16, val_states=8, test_states=8, ood_states=4, preprocess=tiny, train=t)
    command_line = "cfw " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "cfw knife train"
    res = kn.run_stream_recipe(r, ctx.out, ctx.device, progress=not ctx.json, command=command_line)
    (sys.stderr if ctx.json else sys.stdout).write(res["table_md"])
    return res


def study_table(rows: list[dict]) -> str:
    """Markdown: MAE per variable vs target samples, transfer vs scratch."""
    lines = [
        "| target frames | method | MAE Δx (mm) | MAE Δz (mm) | MAE Δφ (°) | epochs |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["n_samples"], r["method"])):
        lines.append(f"| {r['n_samples']} | {r['method']} | {r['mae_dx_mm']:.3f} | {r['mae_dz_mm']:.3f} | "
                     f"{r['mae_dphi_deg']:.3f} | {r['epochs']} |")  # fmt: skip
    return "\n".join(lines) + "\n"
