"""``cfw knife make-dataset`` — a seeded simulated RGB-D set of a stream profile (see :mod:`train._cmd_knife`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from cfw_learn import Config, check

from ._cmd_knife import _knife
from ._command import RunContext, command

# ---------------------------------------------------------------------------------------------- make-dataset


@dataclasses.dataclass
class MakeDatasetConfig(Config):
    """A simulated knife dataset from a stream profile (``knife_net.stream_profile``).

    Attributes:
        profile: ``target`` (the target knife, training scene), ``train`` (the knife family), ``ood_camera``,
            ``ood_geometry``, ``ood_background``, ``ood_photometric`` (ranges the training never sees) or ``none``.
        knife: the target knife of single-knife profiles.
        camera: the mount camera (default: the cropped 128 × 84 view of the 640 × 480 D435 frame).
        n_states: deformation states.
        frames_per_state: renders per state (scene, camera mount error and sensor redrawn).
        split: ``auto`` (by state, ``fractions`` train/val/test) or one split name for every frame.
        fractions: train/val/test fractions of the states for ``split=auto``.
        seed: the stream's seed — use a different one for every set (and for the training stream).
        batch_worlds: worlds per simulator batch (0 = 4096 on CUDA, 32 on the CPU).
        quick: tiny smoke profile (8 states × 2 frames).
    """

    profile: str = "target"
    knife: Any = None
    camera: Any = None
    n_states: int = 1000
    frames_per_state: int = 2
    split: str = "auto"
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    seed: int = 0
    batch_worlds: int = 0
    quick: bool = False

    def __post_init__(self) -> None:
        kn = _knife()
        if self.knife is None or isinstance(self.knife, dict):
            self.knife = kn.KnifeParams.from_dict(self.knife or {})
        if self.camera is None or isinstance(self.camera, dict):
            self.camera = kn.CameraParams.from_dict(self.camera or {})

    def validate(self) -> None:
        super().validate()
        kn = _knife()
        for k in ("n_states", "frames_per_state"):
            check(isinstance(getattr(self, k), int) and getattr(self, k) >= 1, k, getattr(self, k), "an int >= 1")
        check(isinstance(self.batch_worlds, int) and self.batch_worlds >= 0, "batch_worlds", self.batch_worlds, ">= 0")
        check(self.profile in kn.STREAM_PROFILES, "profile", self.profile, f"one of {kn.STREAM_PROFILES}")
        check(self.split in ("auto", "train", "val", "test", "ood"), "split", self.split, "auto|train|val|test|ood")
        f = tuple(float(v) for v in self.fractions)
        check(len(f) == 3 and min(f) >= 0 and abs(sum(f) - 1) < 1e-9, "fractions", self.fractions,
              "3 fractions >= 0 summing to 1")  # fmt: skip
        check(isinstance(self.seed, int) and self.seed >= 0, "seed", self.seed, "an int >= 0")


def _dataset_args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


@command("knife make-dataset", MakeDatasetConfig, add_arguments=_dataset_args)
def make_dataset(cfg: MakeDatasetConfig, ctx: RunContext) -> dict:
    """Render the set into the out folder (``meta.json`` last, so an interrupted run is never loadable)."""
    kn = _knife()
    n_states, fps = (8, 2) if cfg.quick else (cfg.n_states, cfg.frames_per_state)
    split = dict(zip(("train", "val", "test"), cfg.fractions, strict=True)) if cfg.split == "auto" else cfg.split
    return kn.write_stream_dataset(ctx.out, cfg.profile, n_states=n_states, frames_per_state=fps, seed=cfg.seed,
                                   split=split, device=ctx.device, batch=cfg.batch_worlds, camera=cfg.camera,
                                   knife=cfg.knife, progress=not ctx.json)  # fmt: skip
