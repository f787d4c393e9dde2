"""``cfw knife make-dataset | pretrain | train | eval | bench | report`` — the knife shape estimator (issue 5).

- ``make-dataset``: MuJoCo Warp knife simulator → RGB + depth + labels in the documented format (docs/DATASET.md);
  the target knife, an out-of-distribution set (``--set profile=ood``) or a broad pretraining source set
  (``--set source_knives=N``: N sampled knife geometries/stiffnesses/dot patterns).
- ``pretrain``: every layer on a source set. ``train``: the thesis's frozen recipe (last five layers) from a
  pretrained checkpoint (``--pretrained``), or from scratch; ``--samples 100 300 1000 3000`` runs the
  MAE-vs-target-samples study (transfer vs scratch) with a table and PNG.
- ``eval``: the issue's metric keys on a split (and optionally on an OOD set), predicted-vs-true PNGs, per-frame
  ``predictions.csv`` (joinable with the dataset's labels.csv and its generation parameters by id).
- ``bench``: runtime (CPU batch 1 with preprocessing; CUDA batch 1 and batched) and simulator throughput.
- ``report``: renders the results tables from those runs' ``metrics.json`` into ``docs/RESULTS.md``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import Config, atomic_write_json, atomic_write_text, check

from ._command import RunContext, command, upsert_results_md

log = logging.getLogger(__name__)

SECTION = "## Knife shape estimator (issue 5)"
NOMINAL_LENGTH_MM = 100.0


def _knife():
    import knife_net

    return knife_net


# ---------------------------------------------------------------------------------------------- make-dataset


@dataclasses.dataclass
class MakeDatasetConfig(Config):
    """Simulated knife dataset.

    Attributes:
        knife: the target knife (ignored for the geometry when ``source_knives > 0``).
        camera: the mount camera.
        source_knives: 0 = the target knife; N > 0 = a pretraining source set of N sampled knives. Source labels
            are scaled to the nominal 100 mm knife (``d·100/L``; angles unchanged) because every source camera is
            scaled with its knife, so equal images mean equal scaled labels; true values are extra columns.
        n_states: deformation states (per knife for a source set).
        frames_per_state: renders per state (fresh appearance, camera jitter, image noise each).
        profile: ``train`` (training randomization) or ``ood`` (unseen lighting, blur, 20 % of dots occluded).
        split: ``auto`` (by state, ``fractions`` train/val/test) or one split name for every frame.
        fractions: train/val/test fractions of the states for ``split=auto``.
        phi_max_deg: largest tip angle the sampled loads aim at (``knife_net.PHI_MAX_DEG``, 52°: the 100 mm blade
            then covers the issue's Δx 0–20 mm).
        seed: simulator, loads, appearance, splits.
        batch_worlds: worlds per simulator batch (0 = 64 on the CPU, 4096 on CUDA).
        workers: simulator processes on the CPU (0 = 2 on the CPU, 1 on CUDA).
        quick: tiny smoke profile.
    """

    knife: Any = None
    camera: Any = None
    source_knives: int = 0
    n_states: int = 1000
    frames_per_state: int = 4
    profile: str = "train"
    split: str = "auto"
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    phi_max_deg: float = dataclasses.field(default_factory=lambda: _knife().PHI_MAX_DEG)
    seed: int = 0
    batch_worlds: int = 0
    workers: int = 0
    quick: bool = False

    def __post_init__(self) -> None:
        kn = _knife()
        if self.knife is None or isinstance(self.knife, dict):
            self.knife = kn.KnifeParams.from_dict(self.knife or {})
        if self.camera is None or isinstance(self.camera, dict):
            self.camera = kn.CameraParams.from_dict(self.camera or {})

    def validate(self) -> None:
        super().validate()
        for k in ("n_states", "frames_per_state"):
            check(isinstance(getattr(self, k), int) and getattr(self, k) >= 1, k, getattr(self, k), "an int >= 1")
        for k in ("source_knives", "batch_worlds", "workers"):
            check(isinstance(getattr(self, k), int) and getattr(self, k) >= 0, k, getattr(self, k), "an int >= 0")
        check(self.profile in ("train", "ood"), "profile", self.profile, "'train' or 'ood'")
        check(self.split in ("auto", "train", "val", "test", "ood"), "split", self.split, "auto|train|val|test|ood")
        f = tuple(float(v) for v in self.fractions)
        check(
            len(f) == 3 and min(f) >= 0 and abs(sum(f) - 1) < 1e-9,
            "fractions",
            self.fractions,
            "3 fractions >= 0 summing to 1",
        )
        check(0 < self.phi_max_deg <= 80, "phi_max_deg", self.phi_max_deg, "a number in (0, 80]")


def _dataset_args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


@command("knife make-dataset", MakeDatasetConfig, add_arguments=_dataset_args)
def make_dataset(cfg: MakeDatasetConfig, ctx: RunContext) -> dict:
    """Generate the dataset into the out folder (``meta.json`` last, so an interrupted run is never loadable)."""
    from tqdm.auto import tqdm

    kn = _knife()
    cuda = ctx.device.is_cuda
    n_states, fps = (8, 2) if cfg.quick else (cfg.n_states, cfg.frames_per_state)
    bw = cfg.batch_worlds or (4096 if cuda else 64)
    workers = cfg.workers or (1 if cuda else 2)
    rng = np.random.default_rng(cfg.seed)
    if cfg.source_knives:
        knives = kn.sample_source_knives(2 if cfg.quick else cfg.source_knives, rng, cfg.camera)
    else:
        knives = [(cfg.knife, cfg.camera)]
    nominal = cfg.knife if not cfg.source_knives else dataclasses.replace(cfg.knife, length_mm=NOMINAL_LENGTH_MM)
    state_ids = np.arange(n_states * len(knives))
    splits = (
        kn.assign_splits(state_ids, dict(zip(("train", "val", "test"), cfg.fractions, strict=True)), cfg.seed)
        if cfg.split == "auto"
        else {int(s): cfg.split for s in state_ids}
    )
    generator = {**cfg.to_dict(), "label_scale": "nominal 100 mm knife" if cfg.source_knives else "mm"}
    meta = kn.sim_dataset_meta(nominal, cfg.camera, cfg.phi_max_deg, kn.PreprocessParams().input_size, generator)
    total = n_states * fps * len(knives)
    t0 = time.perf_counter()
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    with (
        kn.DatasetWriter(ctx.out, meta, workers=8) as w,
        tqdm(total=total, desc="knife images", disable=ctx.json) as bar,
    ):
        for k, (knife, cam) in enumerate(knives):
            scale = NOMINAL_LENGTH_MM / knife.length_mm if cfg.source_knives else 1.0
            gen = kn.generate(knife, cam, n_states=n_states, frames_per_state=fps, profile=cfg.profile,
                              seed=cfg.seed * 1000 + k, device=str(ctx.device), batch_worlds=bw, workers=workers,
                              phi_max_deg=cfg.phi_max_deg, state_offset=k * n_states)  # fmt: skip
            for batch in gen:
                labels = batch["labels"].copy()
                labels[:, :2] *= scale
                lo, hi = np.minimum(lo, labels.min(0)), np.maximum(hi, labels.max(0))
                for i in range(len(labels)):
                    params = {c: v[i] for c, v in batch["params"].items()}
                    if cfg.source_knives:
                        params.update(knife_length_mm=knife.length_mm, knife_width_mm=knife.width_mm,
                                      knife_thickness_mm=knife.thickness_mm, dot_pitch_mm=knife.dot_pitch_mm,
                                      dx_true_mm=batch["labels"][i, 0], dz_true_mm=batch["labels"][i, 1])  # fmt: skip
                    sid = int(batch["state_ids"][i])
                    w.add(batch["rgb"][i], batch["depth"][i], labels[i], state_id=sid, split=splits[sid], params=params)
                bar.update(len(labels))
    dt = time.perf_counter() - t0
    out = {
        "images": total,
        "knives": len(knives),
        "images_per_s_incl_writing": total / dt,
        "label_min": dict(zip(("dx_mm", "dz_mm", "dphi_deg"), lo.tolist(), strict=True)),
        "label_max": dict(zip(("dx_mm", "dz_mm", "dphi_deg"), hi.tolist(), strict=True)),
        "dataset_hash": kn.dataset_hash(ctx.out),
        "dataset": str(ctx.out),
    }
    log.info("dataset: %d images in %.1f s (%.0f/s)", total, dt, total / dt)
    return out


# ---------------------------------------------------------------------------------------------- training


@dataclasses.dataclass
class KnifeTrainConfig(Config):
    """A training run (``pretrain``/``train``).

    Attributes:
        data: dataset folder (its ``train`` and ``val`` splits are used; ``test`` for the study).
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

    def validate(self) -> None:
        super().validate()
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


# ---------------------------------------------------------------------------------------------- eval


@dataclasses.dataclass
class KnifeEvalConfig(Config):
    """Evaluate a checkpoint.

    Attributes:
        checkpoint: the knife checkpoint.
        data: dataset folder; ``split`` of it is evaluated.
        split: split name (``test``; ``all`` for every frame).
        ood: optional out-of-distribution dataset folder (every frame evaluated).
        batch_size: evaluation batch (0 = auto: 1024 on CUDA, 128 on the CPU).
    """

    checkpoint: str = ""
    data: str = ""
    split: str = "test"
    ood: str = ""
    batch_size: int = 0

    def validate(self) -> None:
        super().validate()
        check(Path(self.checkpoint).is_file(), "checkpoint", self.checkpoint, "an existing checkpoint file")
        check(Path(self.data, "meta.json").is_file(), "data", self.data, "a dataset folder")
        check(self.ood == "" or Path(self.ood, "meta.json").is_file(), "ood", self.ood, "a dataset folder or ''")
        check(isinstance(self.batch_size, int) and self.batch_size >= 0, "batch_size", self.batch_size,
              "an int >= 0 (0 = auto)")  # fmt: skip


def _eval_args(p) -> None:
    p.add_argument("--checkpoint", dest="cfg_checkpoint", default=None, metavar="CKPT", help="checkpoint")
    p.add_argument("--data", dest="cfg_data", default=None, metavar="DIR", help="dataset folder")
    p.add_argument("--ood", dest="cfg_ood", default=None, metavar="DIR", help="out-of-distribution dataset folder")


@command("knife eval", KnifeEvalConfig, add_arguments=_eval_args)
def eval_cmd(cfg: KnifeEvalConfig, ctx: RunContext) -> dict:
    """Metrics with the issue's keys; ``ood`` nested when an OOD set is given."""
    kn = _knife()
    model, ck = kn.load_checkpoint(cfg.checkpoint)
    out: dict[str, Any] = {"checkpoint": str(cfg.checkpoint), "dataset_hash_trained_on": ck.get("dataset_hash")}
    sets = [("", cfg.data, None if cfg.split == "all" else cfg.split)]
    if cfg.ood:
        sets.append(("ood", cfg.ood, None))
    for name, root, split in sets:
        ds = kn.load_dataset(root, split=split)
        pred = kn.predict(model, ds, str(ctx.device), batch_size=cfg.batch_size)
        m = kn.metrics_from_predictions(pred, ds.labels, model.label_ranges)
        suffix = "_" + name if name else ""
        kn.plot_pred_vs_true(pred, ds.labels, ctx.path(f"pred_vs_true{suffix}.png"),
                             title=f"{Path(root).name} ({split or 'all'})")  # fmt: skip
        atomic_write_text(ctx.path(f"predictions{suffix}.csv"), _predictions_csv(ds.ids, ds.labels, pred))
        m["dataset"] = str(root)
        if name:
            out[name] = m
        else:
            out.update(m)
    if cfg.ood:
        out["ood_ratio"] = {k: out["ood"][k] / out[k] for k in ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg")}
    return out


def _predictions_csv(ids, labels: np.ndarray, pred: np.ndarray) -> str:
    """Per-frame truth and prediction, joinable with the dataset's labels.csv (and its generation parameters) by id."""
    rows = ["id,dx_mm,dz_mm,dphi_deg,pred_dx_mm,pred_dz_mm,pred_dphi_deg"]
    rows += [f"{i}," + ",".join(f"{v:.6g}" for v in (*t, *p)) for i, t, p in zip(ids, labels, pred, strict=True)]
    return "\n".join(rows) + "\n"


# ---------------------------------------------------------------------------------------------- report


@dataclasses.dataclass
class KnifeReportConfig(Config):
    """Render the issue-5 results from finished runs.

    Attributes:
        eval: ``metrics.json`` of a ``cfw knife eval`` run (with ``--ood``).
        study: ``study.json`` of a ``cfw knife train --samples …`` run.
        bench: JSON of ``cfw knife bench`` runs (CPU and/or GPU).
        results_md: markdown file whose issue-5 section is updated.
        note: one line about where the runs were made (machine, card).
    """

    eval: str = ""
    study: str = ""
    bench: tuple[str, ...] = ()
    results_md: str = "docs/RESULTS.md"
    note: str = ""


THESIS = {"mae_dx_mm": 0.61, "mae_dz_mm": 0.93, "mae_dphi_deg": 1.88}
GOALS = {"mae_dx_mm": 0.30, "mae_dz_mm": 0.45, "mae_dphi_deg": 0.9}


def eval_table(m: dict) -> str:
    """Markdown: in-distribution and OOD metrics against the issue's bars and the thesis."""
    keys = (("mae_dx_mm", "p95_dx_mm", "dx_mm", "Δx (mm)"), ("mae_dz_mm", "p95_dz_mm", "dz_mm", "Δz (mm)"),
            ("mae_dphi_deg", "p95_dphi_deg", "dphi_deg", "Δφ (°)"))  # fmt: skip
    lines = [
        "| variable | MAE test | p95 test | R² | % of range | goal | MAE OOD | OOD/ID | thesis (real data) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mae, p95, short, label in keys:
        ood = m.get("ood", {})
        r2 = m["r2"][short] if isinstance(m.get("r2"), dict) else m.get("r2")
        pct = m["pct_range"][short] if isinstance(m.get("pct_range"), dict) else m.get("pct_range")
        o = f"{ood[mae]:.3f}" if ood else "—"
        ratio = f"{ood[mae] / m[mae]:.2f}" if ood else "—"
        r2, pct = ("—" if r2 is None else f"{r2:.4f}"), ("—" if pct is None else f"{pct:.2f} %")
        lines.append(f"| {label} | {m[mae]:.3f} | {m[p95]:.3f} | {r2} | {pct} | ≤ {GOALS[mae]} | {o} | "
                     f"{ratio} | {THESIS[mae]} |")  # fmt: skip
    n_ood = m.get("ood", {}).get("n", 0)
    return "\n".join(lines) + f"\n\nTest frames: {m.get('n')}; OOD frames: {n_ood}.\n"


@command("knife report", KnifeReportConfig)
def report(cfg: KnifeReportConfig, ctx: RunContext) -> dict:
    """Upsert one block per available input."""
    done = []
    head = f"{cfg.note}\n\n" if cfg.note else ""
    if cfg.eval:
        m = json.loads(Path(cfg.eval).read_text())
        text = f"### Accuracy (held-out synthetic test set and OOD set)\n\n{head}Produced by `cfw knife eval` " \
               f"({Path(cfg.eval).parent.name}).\n\n" + eval_table(m)  # fmt: skip
        upsert_results_md(cfg.results_md, SECTION, "issue5:eval", text)
        done.append("eval")
    if cfg.study:
        rows = json.loads(Path(cfg.study).read_text())["rows"]
        text = (
            "### MAE vs number of target samples (transfer vs from scratch)\n\n"
            + head
            + "Produced by `cfw knife train --samples …`; plot `mae_vs_samples.png` in that run.\n\n"
            + study_table(rows)
        )
        upsert_results_md(cfg.results_md, SECTION, "issue5:study", text)
        done.append("study")
    if cfg.bench:
        parts = [bench_table(json.loads(Path(b).read_text())) for b in cfg.bench]
        text = (
            "### Runtime and simulator throughput\n\n" + head + "Produced by `cfw knife bench`.\n\n" + "\n".join(parts)
        )
        upsert_results_md(cfg.results_md, SECTION, "issue5:bench", text)
        done.append("bench")
    return {"updated": done, "results_md": cfg.results_md}


def bench_table(b: dict) -> str:
    """Markdown rows of one ``cfw knife bench`` result."""
    lines = [f"Device: {b.get('device_name', '?')}", "", "| row | value | goal |", "|---|---|---|"]
    for r in b.get("summary", []):
        lines.append(f"| {r['row']} | {r['value']} | {r.get('goal', '')} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- bench


@dataclasses.dataclass
class KnifeBenchConfig(Config):
    """Runtime (and simulator) benchmark, side by side in one process (``benchmarks/knife.py``).

    Attributes:
        checkpoint: knife checkpoint to time (empty = the default model with random weights).
        sim: also measure simulator + renderer throughput (``knife_net.sim_throughput``).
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
