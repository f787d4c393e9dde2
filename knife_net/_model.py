"""The knife-shape network of thesis §6.3.2: MobileNetV2 backbone + four feed-forward layers → (Δx, Δz, Δφ).

``KnifeNet`` maps an ImageNet-normalized image batch ``(B, 3, S, S)`` to ``(B, 3)`` labels in the normalized
``[0, 1]`` space of :class:`LabelScaler` (ranges travel in the checkpoint). The thesis trains only the "last five
layers": the four added layers and the last backbone layer (``features[-1]``, the 1×1 conv to 1280 channels with
its BatchNorm and ReLU6). Frozen parameters get ``requires_grad=False`` and the BatchNorm layers inside the frozen
part stay in eval mode while the model trains, so their running statistics never move.

Checkpoints (``save_checkpoint`` / ``load_checkpoint``) are ``torch.save`` dicts, written atomically::

    {"format": "cfw-knife-checkpoint", "version": 1, "model_state": ..., "model": ModelConfig dict,
     "preprocess": ..., "label_ranges": ..., "train_config": ..., "dataset_hash": ..., "epoch": ...,
     "metrics": ..., "knife": ..., "camera": ...}
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import torch
import torchvision
from torch import nn

from cfw_learn import Config, atomic_write_bytes, check

log = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "KnifeNet",
    "LABEL_KEYS",
    "LabelScaler",
    "ModelConfig",
    "build_model",
    "checkpoint_model_config",
    "compact_checkpoint",
    "imagenet_weights_path",
    "load_checkpoint",
    "load_weights",
    "pretrained_checkpoint",
    "save_checkpoint",
    "trainable_blocks",
]

CHECKPOINT_FORMAT = "cfw-knife-checkpoint"
CHECKPOINT_VERSION = 1
LABEL_KEYS = ("dx_mm", "dz_mm", "dphi_deg")


# ----------------------------------------------------------------------------------------------- labels


class LabelScaler:
    """Per-variable min-max scaling of ``(…, 3)`` labels ``(dx_mm, dz_mm, dphi_deg)`` to ``[0, 1]``.

    Args:
        ranges: ``{"dx_mm": [lo, hi], "dz_mm": [lo, hi], "dphi_deg": [lo, hi]}`` with finite ``lo < hi``.
    """

    def __init__(self, ranges: Mapping[str, Sequence[float]]):
        lo, hi = [], []
        for k in LABEL_KEYS:
            if k not in ranges:
                raise ValueError(f"label_ranges: missing {k!r}; expected keys {list(LABEL_KEYS)}, got {sorted(ranges)}")
            r = ranges[k]
            ok = isinstance(r, Sequence) and len(r) == 2 and all(np.isfinite(float(v)) for v in r)
            if not ok or float(r[0]) >= float(r[1]):
                raise ValueError(f"label_ranges[{k!r}] = {r!r}: expected [lo, hi] with finite lo < hi")
            lo.append(float(r[0]))
            hi.append(float(r[1]))
        self.lo = np.array(lo)
        self.hi = np.array(hi)

    @property
    def span(self) -> np.ndarray:
        """``hi - lo`` per variable."""
        return self.hi - self.lo

    def to_dict(self) -> dict[str, list[float]]:
        """The ranges as a JSON-ready dict."""
        return {k: [float(a), float(b)] for k, a, b in zip(LABEL_KEYS, self.lo, self.hi, strict=True)}

    def _consts(self, x):
        if isinstance(x, torch.Tensor):
            kw = {"dtype": x.dtype if x.is_floating_point() else torch.float32, "device": x.device}
            return torch.as_tensor(self.lo, **kw), torch.as_tensor(self.span, **kw)
        return self.lo, self.span

    def normalize(self, x):
        """Physical labels (mm, deg) → ``[0, 1]`` space (NumPy arrays or tensors, last axis of size 3)."""
        lo, span = self._consts(x)
        return (x - lo) / span

    def denormalize(self, y):
        """``[0, 1]`` space → physical labels (mm, deg)."""
        lo, span = self._consts(y)
        return y * span + lo


# ----------------------------------------------------------------------------------------------- model


@dataclasses.dataclass
class ModelConfig(Config):
    """Architecture and trainable set.

    Attributes:
        width_mult: MobileNetV2 width multiplier (ImageNet weights exist for 1.0 only).
        head: hidden sizes of the added feed-forward layers; with the 3-output linear layer these make the
            "four feed-forward layers" of the thesis (default 1280→512→256→64→3).
        trainable: ``"last5"`` (thesis: the four added layers + the last backbone layer), ``"head"`` (added layers
            only), ``"all"``, or an int N ≥ 0 = the added layers + the last N blocks of ``features``.
        dropout: dropout probability in front of every head layer (0 = none).
    """

    width_mult: float = 1.0
    head: tuple[int, ...] = (512, 256, 64)
    trainable: str | int = "last5"
    dropout: float = 0.0

    def validate(self) -> None:
        super().validate()
        check(0.1 <= float(self.width_mult) <= 2.0, "model.width_mult", self.width_mult, "a number in [0.1, 2]")
        check(
            all(isinstance(h, int) and h > 0 for h in self.head),
            "model.head",
            self.head,
            "a tuple of positive ints (hidden layer sizes)",
        )
        check(0.0 <= float(self.dropout) < 1.0, "model.dropout", self.dropout, "a probability in [0, 1)")
        trainable_blocks(self.trainable, n_blocks=19)


def trainable_blocks(trainable: str | int, n_blocks: int) -> int:
    """Number of trailing ``features`` blocks that train for a ``trainable`` setting (``n_blocks`` = all)."""
    if isinstance(trainable, bool):
        raise ValueError(f"model.trainable = {trainable!r}: expected 'last5', 'head', 'all' or an int >= 0")
    if isinstance(trainable, str) and trainable.strip().isdigit():
        trainable = int(trainable)
    if isinstance(trainable, int):
        check(0 <= trainable <= n_blocks, "model.trainable", trainable, f"an int in [0, {n_blocks}]")
        return trainable
    named = {"last5": 1, "head": 0, "all": n_blocks}
    if trainable not in named:
        raise ValueError(f"model.trainable = {trainable!r}: expected 'last5', 'head', 'all' or an int >= 0")
    return named[trainable]


class KnifeNet(nn.Module):
    """MobileNetV2 ``features`` → global average pool → feed-forward head → 3 normalized labels.

    Attributes:
        features: torchvision's MobileNetV2 feature extractor (state-dict keys ``features.*`` match torchvision).
        head: ``nn.Sequential`` of the added layers (ReLU hidden, linear 3-output).
        cfg: the :class:`ModelConfig`.
        label_ranges: the label ranges the outputs are normalized with (set by training / ``load_checkpoint``).
        preprocess: the preprocessing dict the model was trained with (set by training / ``load_checkpoint``).
    """

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        cfg.validate()
        self.cfg = cfg
        backbone = torchvision.models.mobilenet_v2(weights=None, width_mult=float(cfg.width_mult))
        self.features = backbone.features
        layers: list[nn.Module] = []
        sizes = [backbone.last_channel, *cfg.head]
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            if cfg.dropout > 0:
                layers.append(nn.Dropout(cfg.dropout))
            layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        if cfg.dropout > 0:
            layers.append(nn.Dropout(cfg.dropout))
        layers.append(nn.Linear(sizes[-1], 3))
        self.head = nn.Sequential(*layers)
        with torch.no_grad():  # start in the middle of the normalized label range
            self.head[-1].bias.fill_(0.5)
        self.label_ranges: dict[str, list[float]] | None = None
        self.preprocess: dict[str, Any] | None = None
        self._frozen_bn: list[nn.Module] = []
        self.set_trainable(cfg.trainable)

    def forward(self, x: torch.Tensor, start: int = 0) -> torch.Tensor:
        """``(B, 3, S, S)`` normalized images → ``(B, 3)`` labels in ``[0, 1]`` space.

        With ``start > 0``, ``x`` is the output of ``features[start - 1]`` (what training caches for a frozen
        prefix, :attr:`frozen_blocks`) and only ``features[start:]`` and the head run.
        """
        f = self.features(x) if start == 0 else self.features[start:](x)  # no per-call slice on the runtime path
        f = torch.flatten(nn.functional.adaptive_avg_pool2d(f, 1), 1)
        return self.head(f)

    @property
    def frozen_blocks(self) -> int:
        """Number of leading ``features`` blocks that do not train (0 with ``trainable="all"``)."""
        return len(self.features) - trainable_blocks(self.cfg.trainable, len(self.features))

    def set_trainable(self, trainable: str | int) -> None:
        """Freeze everything but the head and the last N backbone blocks (see :class:`ModelConfig`)."""
        n = trainable_blocks(trainable, len(self.features))
        self.cfg = dataclasses.replace(self.cfg, trainable=trainable)
        first_trainable = len(self.features) - n
        self._frozen_bn = []
        for i, block in enumerate(self.features):
            frozen = i < first_trainable
            for p in block.parameters():
                p.requires_grad_(not frozen)
            if frozen:
                self._frozen_bn += [m for m in block.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        for p in self.head.parameters():
            p.requires_grad_(True)
        self.train(self.training)

    def train(self, mode: bool = True) -> KnifeNet:
        """Like ``nn.Module.train`` but BatchNorm layers of the frozen part always stay in eval mode."""
        super().train(mode)
        for m in self._frozen_bn:
            m.eval()
        return self

    def parameter_counts(self) -> dict[str, int]:
        """``{"total": …, "trainable": …}`` parameter counts."""
        total = sum(p.numel() for p in self.parameters())
        return {"total": total, "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad)}


# ----------------------------------------------------------------------------------------------- weights


def imagenet_weights_path() -> tuple[Path, str]:
    """Where torchvision's default MobileNetV2 ImageNet file lives in the local hub cache, and its URL."""
    w = torchvision.models.MobileNet_V2_Weights.DEFAULT
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(w.url).path).name, w.url


def _find_imagenet_file() -> Path:
    path, url = imagenet_weights_path()
    candidates = [path] + [
        Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(w.url).path).name
        for w in torchvision.models.MobileNet_V2_Weights
    ]
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"MobileNetV2 ImageNet weights not found: expected the file {str(path)!r} (torch hub cache, "
        f"torch.hub.get_dir() = {torch.hub.get_dir()!r}). These machines cannot download it: fetch {url} "
        f"elsewhere and place it at that path (or set TORCH_HOME, or pass --weights PATH to a state-dict file, "
        f"or --weights none to train from scratch)."
    )


def _torch_load(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"weights file {str(path)!r} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        raise ValueError(f"weights file {str(path)!r} could not be read as a torch state dict: {e}") from e


def _load_part(model: KnifeNet, state: Mapping[str, torch.Tensor], prefix: str, source: str) -> int:
    part = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    module = model.features if prefix == "features." else model.head
    if not part:
        raise ValueError(
            f"{source}: holds no {prefix}* tensors (keys start with {sorted({k.split('.')[0] for k in state})})"
        )
    try:
        module.load_state_dict(part, strict=True)
    except RuntimeError as e:
        raise ValueError(
            f"{source}: {prefix}* tensors do not fit this model (width_mult={model.cfg.width_mult}, "
            f"head={model.cfg.head}): {e}"
        ) from e
    return len(part)


def load_weights(model: KnifeNet, weights: str | os.PathLike, include_head: bool = True) -> KnifeNet:
    """Load backbone (and head) weights into ``model`` in place.

    Args:
        model: the network.
        weights: ``"none"`` (keep the random init), ``"imagenet"`` (torchvision's file from the local torch hub
            cache) or a path to a torchvision MobileNetV2 state dict, a state dict of a ``KnifeNet``, or a
            knife checkpoint (transfer: backbone, and the head when ``include_head`` and the shapes fit).
        include_head: also load ``head.*`` from a KnifeNet state dict / checkpoint.

    Raises:
        FileNotFoundError: the file is missing (for ``"imagenet"``: the message names the exact path and URL).
        ValueError: the file's tensors do not fit the model, or ``"imagenet"`` with ``width_mult != 1``.
    """
    if str(weights) == "none":
        return model
    if str(weights) == "imagenet":
        if float(model.cfg.width_mult) != 1.0:
            raise ValueError(f"weights='imagenet' needs model.width_mult = 1.0, got {model.cfg.width_mult}")
        path = _find_imagenet_file()
    else:
        path = Path(weights)
    obj = _torch_load(path)
    source = f"weights file {str(path)!r}"
    if isinstance(obj, dict) and obj.get("format") == CHECKPOINT_FORMAT:
        obj = obj["model_state"]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{source}: expected a state dict (name → tensor) or a {CHECKPOINT_FORMAT!r} checkpoint")
    n = _load_part(model, obj, "features.", source)
    if include_head and any(k.startswith("head.") for k in obj):
        n += _load_part(model, obj, "head.", source)
    log.info("loaded %d tensors from %s", n, path)
    return model


def build_model(
    cfg: ModelConfig | None = None,
    weights: str | os.PathLike = "none",
    include_head: bool = True,
    channels_last: bool = False,
) -> KnifeNet:
    """A :class:`KnifeNet` with ``weights`` loaded (see :func:`load_weights`) and the trainable set applied."""
    model = load_weights(KnifeNet(cfg), weights, include_head=include_head)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model


# ----------------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(
    path: str | os.PathLike,
    model: KnifeNet,
    *,
    preprocess: Mapping[str, Any] | Config,
    label_ranges: Mapping[str, Sequence[float]],
    train_config: Mapping[str, Any] | Config | None = None,
    dataset_hash: str = "",
    epoch: int = 0,
    metrics: Mapping[str, Any] | None = None,
    knife: Mapping[str, Any] | None = None,
    camera: Mapping[str, Any] | None = None,
    train_source: Mapping[str, Any] | None = None,
) -> Path:
    """Write a knife checkpoint atomically (tmp file + ``os.replace``); tensors are stored contiguous on the CPU."""
    as_dict = lambda c: c.to_dict() if isinstance(c, Config) else dict(c or {})  # noqa: E731
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_state": state,
        "model": model.cfg.to_dict(),
        "preprocess": as_dict(preprocess),
        "label_ranges": LabelScaler(label_ranges).to_dict(),
        "train_config": as_dict(train_config),
        "dataset_hash": str(dataset_hash),
        "epoch": int(epoch),
        "metrics": _plain_json(dict(metrics or {})),
        "knife": _plain_json(dict(knife or {})),
        "camera": _plain_json(dict(camera or {})),
        "train_source": _plain_json(dict(train_source or {})),
    }
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    return atomic_write_bytes(path, buf.getvalue())


def _plain_json(x: Any) -> Any:
    """Plain Python containers/scalars only (so ``torch.load(weights_only=True)`` can read the checkpoint)."""
    if isinstance(x, Mapping):
        return {str(k): _plain_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain_json(v) for v in x]
    if hasattr(x, "tolist"):
        return _plain_json(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[KnifeNet, dict]:
    """Read a knife checkpoint → ``(model in eval mode, checkpoint dict)``.

    ``model.label_ranges`` and ``model.preprocess`` are set from the checkpoint.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a knife checkpoint, or an unsupported version (both named in the message).
    """
    ckpt = _read_checkpoint(path, map_location)
    model = KnifeNet(ModelConfig.from_dict(ckpt["model"], where=str(path)))
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["model_state"].items()}
    model.load_state_dict(state, strict=True)
    model.label_ranges = LabelScaler(ckpt["label_ranges"]).to_dict()
    model.preprocess = dict(ckpt.get("preprocess") or {})
    model.to(map_location).eval()
    return model, ckpt


def checkpoint_model_config(path: str | os.PathLike) -> ModelConfig:
    """The architecture (:class:`ModelConfig`) stored in a knife checkpoint (same errors as :func:`load_checkpoint`)."""
    return ModelConfig.from_dict(_read_checkpoint(path, "cpu")["model"], where=str(path))


def _read_checkpoint(path: str | os.PathLike, map_location: str | torch.device) -> dict:
    """The checkpoint dict, its format and version checked."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {str(path)!r}: format {got!r}, expected {CHECKPOINT_FORMAT!r}")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"checkpoint {str(path)!r}: version {ckpt.get('version')!r}, this code reads version {CHECKPOINT_VERSION}"
        )
    return ckpt


PRETRAINED_FILE = "knife_estimator.pt"


def pretrained_checkpoint() -> Path:
    """Path of the checkpoint shipped inside the package (``knife_net/data/knife_estimator.pt``).

    Its ``recipe`` entry holds the command that produced it, its ``metrics`` the evaluation, ``dataset_hash`` the
    training stream's hash and ``eval_sets`` the hashes of the sets it was evaluated on.

    Raises:
        FileNotFoundError: this installation ships no checkpoint.
    """
    p = Path(__file__).with_name("data") / PRETRAINED_FILE
    if not p.is_file():
        raise FileNotFoundError(f"no shipped knife checkpoint at {str(p)!r}: train one with `cfw knife train --stream`")
    return p


def compact_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
    """Copy a checkpoint with its floating-point weights stored as float16 (half the size; loaded as float32).

    BatchNorm statistics stay float32. ``extra`` entries (e.g. ``recipe``, ``eval_sets``) are added.
    """
    ckpt = _read_checkpoint(src, "cpu")
    state = {}
    for k, v in ckpt["model_state"].items():
        keep = not v.is_floating_point() or k.endswith(("running_mean", "running_var"))
        state[k] = v if keep else v.half()
    ckpt["model_state"] = state
    ckpt.update(_plain_json(dict(extra or {})))
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    return atomic_write_bytes(dst, buf.getvalue())
