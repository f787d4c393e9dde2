"""The one-command knife recipe: seeded sets on disk, training on the device stream, evaluation per OOD family.

:func:`run_stream_recipe` is what ``cfw knife train --stream`` runs and what produced the shipped checkpoint:

1. writes the fixed sets with :func:`knife_net.write_stream_dataset`, each from its own seed (none shares a state
   with the training stream or with another set): ``val`` and ``test`` of the target knife (profile ``target``) and
   one out-of-distribution set per factor family (``ood_camera``, ``ood_geometry``, ``ood_background``,
   ``ood_photometric``);
2. trains from scratch on fresh frames of the ``train`` profile (the knife family, every scene and sensor range),
   rendered, randomized and preprocessed on the device (:class:`knife_net.KnifeStream`), validating on ``val``;
3. evaluates the best checkpoint on ``test`` (in distribution) and on every OOD set, with MAE per family and the
   OOD/ID ratios, and writes a float16 copy of it with the recipe and the set hashes (``knife_estimator.pt``, the
   file :func:`knife_net.pretrained_checkpoint` ships).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any

from cfw_learn import Config, atomic_write_json, atomic_write_text, check, resolve_device

from ._dataset import load_dataset, read_meta
from ._model import ModelConfig, compact_checkpoint, load_checkpoint
from ._preprocess import PreprocessParams
from ._stream import KnifeStream
from ._stream_profiles import OOD_FAMILIES, STREAM_PROFILES
from ._streamdata import shared_states, write_stream_dataset
from ._train import TrainConfig, metrics_from_predictions, plot_pred_vs_true, predict, train

log = logging.getLogger(__name__)

__all__ = ["StreamRecipe", "evaluate_sets", "mae_table", "run_stream_recipe"]

_KEYS = ("mae_dx_mm", "mae_dz_mm", "mae_dphi_deg")
GOALS = {"mae_dx_mm": 0.25, "mae_dz_mm": 0.40, "mae_dphi_deg": 0.60}
"""In-distribution MAE bars of the recipe (and of every per-family OOD/ID ratio: ≤ 1.5)."""


def _default_train() -> TrainConfig:
    return TrainConfig(
        epochs=60,
        time_budget_s=600.0,
        batch_size=256,
        lr=2e-3,
        warmup_epochs=1.0,
        weight_decay=1e-4,
        steps_per_epoch=1000,
        model=ModelConfig(trainable="all", head=(128, 64, 32)),
        weights="none",
        eval_every=1,
    )


@dataclasses.dataclass
class StreamRecipe(Config):
    """Settings of :func:`run_stream_recipe`.

    Attributes:
        profile: the training stream's profile.
        test_profile: the in-distribution sets' profile (the target knife).
        ood: the OOD families evaluated (``ood_<family>`` profiles).
        seed: the training stream's seed; ``val`` uses ``seed + 1``, ``test`` ``seed + 2``, the OOD family ``i``
            ``seed + 10 + i``.
        batch: worlds per stream batch (0: 4096 on CUDA, 32 on the CPU).
        frames_per_state: renders per settled state, training stream and sets.
        val_states, test_states, ood_states: deformation states of each set (``frames_per_state`` frames each).
        preprocess: the network input (crop, size, LCN, low-pass) of training, the sets and the runtime.
        train: the training run (``steps_per_epoch`` fresh batches per epoch).
    """

    profile: str = "train"
    test_profile: str = "target"
    ood: tuple[str, ...] = OOD_FAMILIES
    seed: int = 0
    batch: int = 0
    frames_per_state: int = 2
    val_states: int = 600
    test_states: int = 3000
    ood_states: int = 1000
    preprocess: PreprocessParams = dataclasses.field(
        default_factory=lambda: PreprocessParams(input_size=128, blur_sigma_px=3.5, lcn_sigma_px=8.0)
    )
    train: TrainConfig = dataclasses.field(default_factory=_default_train)

    def validate(self) -> None:
        super().validate()
        check(self.profile in STREAM_PROFILES, "profile", self.profile, f"one of {STREAM_PROFILES}")
        check(self.test_profile in STREAM_PROFILES, "test_profile", self.test_profile, f"one of {STREAM_PROFILES}")
        check(all(f in OOD_FAMILIES for f in self.ood), "ood", self.ood, f"families among {OOD_FAMILIES}")
        for k in ("val_states", "test_states", "ood_states", "frames_per_state"):
            check(isinstance(getattr(self, k), int) and getattr(self, k) >= 1, k, getattr(self, k), "an int >= 1")
        check(isinstance(self.batch, int) and self.batch >= 0, "batch", self.batch, "an int >= 0 (0 = auto)")
        check(self.train.steps_per_epoch >= 1, "train.steps_per_epoch", self.train.steps_per_epoch, ">= 1")


def _sets(r: StreamRecipe) -> dict[str, tuple[str, int, int]]:
    """Set name → (profile, seed, states)."""
    out = {"val": (r.test_profile, r.seed + 1, r.val_states), "test": (r.test_profile, r.seed + 2, r.test_states)}
    for i, fam in enumerate(r.ood):
        out[f"ood_{fam}"] = (f"ood_{fam}", r.seed + 10 + i, r.ood_states)
    return out


def evaluate_sets(
    checkpoint: str | os.PathLike,
    test: str | os.PathLike,
    ood: dict[str, str | os.PathLike],
    device: str | None,
    out: Path | None = None,
) -> dict[str, Any]:
    """Metrics of a checkpoint on the test set and on each OOD set (by family), with OOD/ID ratios per label.

    Warns when a set repeats deformation states of the checkpoint's training stream or of the test set.
    """
    model, ck = load_checkpoint(checkpoint)
    src = ck.get("train_source") or {}
    res: dict[str, Any] = {"checkpoint": str(checkpoint), "trained_on": ck.get("dataset_hash")}
    test_meta = read_meta(test)
    for name, root in [("test", test), *ood.items()]:
        meta = read_meta(root)
        if shared_states({"generator": src}, meta) or (name != "test" and shared_states(test_meta, meta)):
            log.warning(
                "set %s (%s) shares deformation states with the training stream or the test set: its "
                "errors are not held-out errors (use distinct seeds)",
                name,
                root,
            )
        ds = load_dataset(root)
        pred = predict(model, ds, device)
        m = metrics_from_predictions(pred, ds.labels, model.label_ranges)
        m["dataset"], m["profile"] = str(root), (meta.get("generator") or {}).get("profile")
        res[name] = m
        if out is not None:
            plot_pred_vs_true(pred, ds.labels, out / f"pred_vs_true_{name}.png", title=f"{name} ({Path(root).name})")
    res["ood_ratio"] = {
        n: {k: res[n][k] / res["test"][k] for k in _KEYS}
        for n in res
        if n.startswith("ood") and isinstance(res[n], dict)
    }
    return res


def mae_table(res: dict[str, Any]) -> str:
    """Markdown: MAE per set (test, then each OOD family) with the OOD/ID ratios."""
    lines = [
        "| set | MAE Δx (mm) | MAE Δz (mm) | MAE Δφ (°) | OOD/ID Δx | OOD/ID Δz | OOD/ID Δφ | frames |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ["test", *res.get("ood_ratio", {})]:
        m = res[name]
        r = res.get("ood_ratio", {}).get(name)
        ratio = " | ".join(f"{r[k]:.2f}" for k in _KEYS) if r else "— | — | —"
        lines.append(
            f"| {name} | {m['mae_dx_mm']:.3f} | {m['mae_dz_mm']:.3f} | {m['mae_dphi_deg']:.3f} | {ratio} | {m['n']} |"
        )
    return "\n".join(lines) + "\n"


def run_stream_recipe(
    recipe: StreamRecipe,
    out: str | os.PathLike,
    device: str | None = None,
    progress: bool = True,
    command: str = "",
) -> dict[str, Any]:
    """Run the recipe (module docstring) into ``out``; returns the metrics (also ``out/metrics_recipe.json``)."""
    recipe.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(device)
    t0 = time.perf_counter()
    sets: dict[str, Path] = {}
    data_s: dict[str, float] = {}
    for name, (prof, seed, n) in _sets(recipe).items():
        ts = time.perf_counter()
        root = out / "data" / name
        if not (root / "meta.json").is_file():
            split = "ood" if name.startswith("ood") else name
            write_stream_dataset(
                root,
                prof,
                n_states=n,
                frames_per_state=recipe.frames_per_state,
                seed=seed,
                split=split,
                device=dev,
                batch=recipe.batch,
                input_size=recipe.preprocess.input_size,
                progress=progress,
            )
        sets[name] = root
        data_s[name] = time.perf_counter() - ts
    log.info("sets written in %.1f s: %s", sum(data_s.values()), {k: round(v, 1) for k, v in data_s.items()})
    stream = KnifeStream(
        recipe.profile,
        batch=recipe.batch or (4096 if dev.is_cuda else 32),
        frames_per_state=recipe.frames_per_state,
        device=dev,
        seed=recipe.seed,
        preprocess=recipe.preprocess,
    )
    val = load_dataset(sets["val"], preprocess=recipe.preprocess)
    tcfg = dataclasses.replace(recipe.train, device=str(dev))
    tr = train(tcfg, None, val, out / "train", progress=progress, stream=stream)
    best = Path(tr["best_checkpoint"])
    ood = {k: v for k, v in sets.items() if k.startswith("ood")}
    ev = evaluate_sets(best, sets["test"], ood, str(dev), out)
    hashes = {k: read_meta(v).get("generator", {}).get("seed") for k, v in sets.items()}
    from ._dataset import dataset_hash

    eval_sets = {k: {"seed": hashes[k], "hash": dataset_hash(v)} for k, v in sets.items()}
    compact = compact_checkpoint(
        best,
        out / "knife_estimator.pt",
        extra={
            "recipe": {"command": command, "config": recipe.to_dict()},
            "eval_sets": eval_sets,
            "eval": {k: ev[k] for k in ev if k == "test" or k.startswith("ood")},
        },
    )
    seconds = time.perf_counter() - t0
    table = mae_table(ev)
    atomic_write_text(out / "mae_table.md", table)
    res = {
        "seconds_total": seconds,
        "seconds_data": sum(data_s.values()),
        "seconds_train": tr["seconds"],
        "train_images_per_s": tr["train_images_per_s"],
        "stream_generation_s": tr["stream_generation_s"],
        "train_images": tr["train_samples"],
        "best_epoch": tr["best_epoch"],
        "val": tr["val"],
        **ev,
        "checkpoint": str(compact),
        "checkpoint_mb": compact.stat().st_size / 2**20,
        "device": str(dev),
        "goals": GOALS,
        "table_md": table,
        "meets": {
            "id_mae": all(ev["test"][k] <= v for k, v in GOALS.items()),
            "ood_ratio": all(r <= 1.5 for fam in ev["ood_ratio"].values() for r in fam.values()),
            "minutes": seconds / 60 <= 15,
        },
    }
    atomic_write_json(out / "metrics_recipe.json", res)
    return res
