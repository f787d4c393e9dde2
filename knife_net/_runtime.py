"""Runtime knife-shape estimator: RGB image(s) in, ``(Δx mm, Δz mm, Δφ deg)`` out (thesis §6.3.2).

:class:`KnifeEstimator` wraps a trained :class:`~knife_net._model.KnifeNet` for inference:

- preprocessing is :func:`knife_net.preprocess_image` with the checkpoint's :class:`PreprocessParams`
  (the one implementation shared with training), run with OpenCV at one thread and written straight into a
  reusable host buffer; on CUDA by default the frames cross to the GPU as they are and
  :class:`knife_net.DevicePreprocess` (OpenCV's arithmetic in torch, checked against it) runs the same
  preprocessing inside the CUDA graph (``device_preprocess``);
- the model runs in eval mode under ``torch.inference_mode`` with channels-last activations and
  BatchNorm folded into the preceding convolution (``fuse_bn``);
- on CUDA the host buffer is pinned, the input is copied into a static device tensor and the forward pass
  (layout change, optional half precision, denormalization to mm/deg) is captured in one CUDA graph per
  batch size used (captured on the first call of that size after a warm-up; eager fallback when capture
  fails);
- on the CPU the default backend is OpenCV's DNN module (``backend="opencv"``): the same network, exported to
  ONNX in memory (torch's TorchScript-based exporter, which needs the ``onnx`` package) and run by
  ``cv2.dnn``, which fuses the layers itself and ran MobileNetV2 at 128 px about 2× faster than torch on a
  2-core AVX2 CPU, same outputs within 1e-5 (float32). ``backend="torch"`` runs torch instead, optionally
  traced and frozen with TorchScript (``jit``), which lets oneDNN prepack the convolution weights.

The estimator only needs the RGB image (no depth). It keeps per-instance buffers and is not thread-safe:
use one estimator per thread.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import importlib.util
import io
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
from torch import nn

from cfw_learn import Device, atomic_write_bytes, resolve_device

from ._model import LABEL_KEYS, LabelScaler, load_checkpoint
from ._preprocess import PreprocessParams, preprocess_image
from ._preprocess_device import DevicePreprocess

__all__ = ["KnifeEstimate", "KnifeEstimator", "fold_batchnorm", "load_torchscript_meta"]

log = logging.getLogger(__name__)

_PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


class KnifeEstimate(NamedTuple):
    """One estimate of the knife's tip displacement relative to the mount.

    Attributes:
        dx_mm: axial shortening ``L - x_tip`` in mm.
        dz_mm: tip deflection toward the camera side in mm.
        dphi_deg: tip tangent angle in degrees.
    """

    dx_mm: float
    dz_mm: float
    dphi_deg: float


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every ``Conv2d → BatchNorm2d`` pair inside ``nn.Sequential`` containers (in place, eval only).

    The BatchNorm is replaced by ``nn.Identity`` and its affine transform moved into the convolution's
    weight and bias (``torch.nn.utils.fusion.fuse_conv_bn_eval``). Works for torchvision's MobileNetV2
    (``Conv2dNormActivation`` and ``InvertedResidual`` are Sequentials) and any model built the same way.

    Args:
        module: a model in eval mode.

    Returns:
        ``module`` (modified in place).
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    if module.training:
        raise ValueError("fold_batchnorm: the module must be in eval mode (call .eval() first)")
    for seq in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for a, b in zip(names[:-1], names[1:], strict=True):
            conv, bn = seq._modules[a], seq._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
                seq._modules[a] = fuse_conv_bn_eval(conv, bn)
                seq._modules[b] = nn.Identity()
    return module


class _Denormalized(nn.Module):
    """``model`` followed by the affine map of the label scaler: normalized labels → mm / deg."""

    def __init__(
        self, model: nn.Module, lo: torch.Tensor, span: torch.Tensor, dtype: torch.dtype, channels_last: bool = True
    ) -> None:
        super().__init__()
        self.model = model
        self.dtype = dtype
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.register_buffer("lo", lo.to(torch.float32))
        self.register_buffer("span", span.to(torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(dtype=self.dtype, memory_format=self.memory_format)
        y = self.model(x).to(torch.float32)
        return y * self.span + self.lo


class _GraphEntry(NamedTuple):
    graph: torch.cuda.CUDAGraph | None  # None: this batch size runs eagerly (capture failed)
    x: torch.Tensor  # static input on the device: (b, 3, S, S) float32 NCHW, or (b, H, W, 3) uint8 frames
    y: torch.Tensor  # static output, (b, 3) float32 on the device


def _graph_name(key: tuple[int, ...]) -> str:
    return f"batch size {key[0]}" + (f" of {key[1]}×{key[2]} frames" if len(key) == 3 else "")


def _chunks(batch: Any, n_max: int, by_shape: bool = False) -> list[tuple[int, int]]:
    """``[i0, i1)`` ranges of at most ``n_max`` items; with ``by_shape`` also cut where the image shape changes."""
    out, i0 = [], 0
    for i in range(1, len(batch) + 1):
        cut = i == len(batch) or i - i0 == n_max or (by_shape and batch[i].shape != batch[i0].shape)
        if cut:
            out.append((i0, i))
            i0 = i
    return out


class KnifeEstimator:
    """Image(s) → ``(Δx mm, Δz mm, Δφ deg)`` with a trained knife model.

    Build it with :meth:`from_checkpoint`. ``est(img)`` takes one RGB uint8 ``(H, W, 3)`` image and returns a
    float64 ``(3,)`` array; a ``(B, H, W, 3)`` array or a list of images returns ``(B, 3)``.
    :meth:`estimate` returns a :class:`KnifeEstimate`; :meth:`predict_preprocessed` /
    :meth:`predict_tensor` skip the (CPU, OpenCV) preprocessing.

    Args:
        model: a ``KnifeNet`` (normalized image batch → normalized labels); a private copy is kept.
        preprocess: the preprocessing the model was trained with.
        label_ranges: ``{"dx_mm": [lo, hi], "dz_mm": [...], "dphi_deg": [...]}`` from the checkpoint.
        device: ``"auto" | "cpu" | "cuda" | "cuda:N"`` or a resolved :class:`cfw_learn.Device`.
        batch_size_max: largest batch run at once (bigger inputs are split; sizes the host buffer).
        cuda_graph: capture the CUDA forward pass in a graph per batch size (CUDA only).
        channels_last: run convolutions in channels-last memory format.
        threads: ``torch.set_num_threads(threads)`` and ``cv2.setNumThreads(threads)`` (process-wide); ``None``
            leaves them.
        precision: ``"fp32"``, ``"bf16"`` or ``"fp16"`` weights and activations (outputs are float32 → float64).
        fuse_bn: fold BatchNorm into the preceding convolution.
        jit: trace and freeze the CPU model with TorchScript (``None``: on for torch on the CPU, off for CUDA).
        backend: ``"auto"`` (OpenCV DNN on the CPU, torch on CUDA), ``"opencv"`` (CPU only, fp32) or ``"torch"``.
        device_preprocess: preprocess frames with :class:`~knife_net.DevicePreprocess` on the model's device
            (torch backend; ``None``: on for CUDA, off on the CPU, where OpenCV is faster). On CUDA the uint8
            frame is copied to the GPU and preprocessing + network run as one CUDA graph per (batch, frame size).
    """

    def __init__(
        self,
        model: nn.Module,
        preprocess: PreprocessParams,
        label_ranges: dict[str, Any],
        *,
        device: str | Device = "auto",
        batch_size_max: int = 4096,
        cuda_graph: bool = True,
        channels_last: bool = True,
        threads: int | None = None,
        precision: str = "fp32",
        fuse_bn: bool = True,
        jit: bool | None = None,
        backend: str = "auto",
        device_preprocess: bool | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(preprocess, PreprocessParams):
            raise ValueError(f"preprocess: expected a PreprocessParams, got {type(preprocess).__name__}")
        preprocess.validate()
        if not (isinstance(batch_size_max, int) and batch_size_max >= 1):
            raise ValueError(f"batch_size_max={batch_size_max!r}: expected an int >= 1")
        if precision not in _PRECISIONS:
            raise ValueError(f"precision={precision!r}: expected one of {sorted(_PRECISIONS)}")
        if threads is not None:
            if not (isinstance(threads, int) and threads >= 1):
                raise ValueError(f"threads={threads!r}: expected an int >= 1 or None")
            torch.set_num_threads(threads)
            cv2.setNumThreads(threads)  # preprocessing, and the OpenCV DNN backend
            log.info("KnifeEstimator: torch.set_num_threads(%d), cv2.setNumThreads(%d)", threads, threads)
        self.device = resolve_device(device)
        if backend not in _BACKENDS:
            raise ValueError(f"backend={backend!r}: expected one of {list(_BACKENDS)}")
        if backend == "auto":
            backend = "torch" if self.device.is_cuda else "opencv"
        if backend == "opencv":
            for bad, why in (
                (self.device.is_cuda, f"device={self.device} (the OpenCV backend runs on the CPU)"),
                (precision != "fp32", f"precision={precision!r} (the OpenCV backend runs fp32)"),
                (bool(jit), "jit=True (TorchScript is the torch backend's)"),
            ):
                if bad:
                    raise ValueError(f"backend='opencv' with {why}: use backend='torch'")
        self.backend = backend
        if device_preprocess is None:
            device_preprocess = self.device.is_cuda and backend == "torch"
        if device_preprocess and backend != "torch":
            raise ValueError(f"device_preprocess=True needs backend='torch', got backend={backend!r}")
        self.device_preprocess = bool(device_preprocess)
        self._device_pre: dict[tuple[int, int], DevicePreprocess] = {}
        self._frame_pre: dict[tuple[int, int], PreprocessParams] = {}
        self.preprocess = preprocess
        scaler = LabelScaler(label_ranges)  # validates: ValueError naming a bad range
        self.label_ranges = scaler.to_dict()
        self.batch_size_max = batch_size_max
        self.channels_last = bool(channels_last)
        self.precision = precision
        self.cuda_graph = bool(cuda_graph) and self.device.is_cuda
        self.meta = dict(meta or {})
        s = preprocess.input_size
        self.input_shape = (3, s, s)

        net = copy.deepcopy(model).float().eval()
        for p in net.parameters():
            p.requires_grad_(False)
        if fuse_bn:
            fold_batchnorm(net)
        dtype = _PRECISIONS[precision]
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        net = net.to(device=self.device.torch, dtype=dtype, memory_format=fmt)
        core = _Denormalized(net, torch.from_numpy(scaler.lo), torch.from_numpy(scaler.span), dtype, self.channels_last)
        core = core.to(self.device.torch).eval()
        self._core = core
        self._fn: nn.Module = core
        self._cvnet: Any = None
        if backend == "opencv":
            self._cvnet = _opencv_net(_onnx_bytes(core, self.input_shape))
        elif (not self.device.is_cuda) if jit is None else bool(jit):
            self._fn = _freeze(core, torch.zeros((1, *self.input_shape), device=self.device.torch))

        self._staging: dict[tuple[Any, ...], torch.Tensor] = {}  # host buffers (pinned on CUDA), grown on demand
        self._graphs: dict[tuple[int, ...], _GraphEntry] = {}  # (b,) or (b, H, W) → graph
        self._pool = None

    # ------------------------------------------------------------------ frames of any size
    def preprocess_for(self, height: int, width: int) -> PreprocessParams:
        """The preprocessing of a ``height × width`` frame of the camera the model was trained for.

        The checkpoint's ROI is a region of the camera's image; it is kept as fractions of the camera's *reference*
        frame (``camera.ref_width × ref_height``, e.g. the 640 × 480 D435 frame), whose ``camera.crop`` the training
        renders showed. A frame with the reference aspect ratio (at any resolution) is taken as the full frame and
        cropped to that region; a frame with the aspect ratio of the training renders is taken as the crop itself.
        Without camera metadata (an old checkpoint) every frame is treated as the training render.

        Raises:
            ValueError: the frame has neither aspect ratio.
        """
        key = (int(height), int(width))
        pre = self._frame_pre.get(key)
        if pre is not None:
            return pre
        cam = self.meta.get("camera") or {}
        cam = cam.get("params", cam) if isinstance(cam, dict) else {}
        pre = self.preprocess
        if cam.get("crop") is not None and cam.get("width") and cam.get("ref_width"):
            cx0, cy0, cx1, cy1 = (float(v) for v in cam["crop"])
            rw, rh = float(cam["ref_width"]), float(cam["ref_height"])
            trained = float(cam["width"]) / float(cam["height"])
            full = rw / rh
            aspect = width / height
            near = lambda a, b: abs(a / b - 1.0) < 0.01  # noqa: E731
            x0, y0, x1, y1 = (float(v) for v in pre.roi)
            if near(aspect, trained):
                pass
            elif near(aspect, full):
                sx, sy = cx1 - cx0, cy1 - cy0
                roi = (cx0 + x0 * sx, cy0 + y0 * sy, cx0 + x1 * sx, cy0 + y1 * sy)
                pre = dataclasses.replace(pre, roi=tuple(round(v, 9) for v in roi))
            else:
                raise ValueError(
                    f"frame {width}x{height}: expected the aspect ratio of the camera's full frame "
                    f"({int(rw)}x{int(rh)}: {full:.4f}) or of the training renders ({cam['width']}x{cam['height']}: "
                    f"{trained:.4f}), got {aspect:.4f}"
                )
        self._frame_pre[key] = pre
        return pre

    # ------------------------------------------------------------------ construction
    @classmethod
    def pretrained(cls, device: str | Device = "auto", **kwargs: Any) -> KnifeEstimator:
        """The estimator shipped with the package (:func:`knife_net.pretrained_checkpoint`), on ``device``."""
        from ._model import pretrained_checkpoint

        return cls.from_checkpoint(pretrained_checkpoint(), device=device, **kwargs)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        device: str | Device = "auto",
        batch_size_max: int = 4096,
        cuda_graph: bool = True,
        channels_last: bool = True,
        threads: int | None = None,
        **kwargs: Any,
    ) -> KnifeEstimator:
        """Load a ``cfw-knife-checkpoint`` written by ``knife_net.save_checkpoint``.

        Args:
            path: checkpoint file.
            device: ``"auto" | "cpu" | "cuda" | "cuda:N"``.
            batch_size_max: largest batch run at once.
            cuda_graph: capture CUDA graphs per batch size (CUDA only).
            channels_last: channels-last convolutions.
            threads: torch and OpenCV CPU threads (process-wide), ``None`` leaves them.
            **kwargs: ``precision``, ``fuse_bn``, ``jit``, ``backend`` (see the class).

        Returns:
            The estimator.

        Raises:
            ValueError: the file is missing or is not a knife checkpoint of a supported version, or it lacks
                the ``preprocess`` / ``label_ranges`` entries.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"checkpoint {str(path)!r} does not exist")
        try:
            model, ckpt = load_checkpoint(path, map_location="cpu")
        except ValueError:
            raise
        except Exception as e:  # noqa: BLE001 - unreadable file (not a torch pickle, truncated): name it
            raise ValueError(f"checkpoint {str(path)!r} is not a readable cfw-knife-checkpoint: {e}") from e
        for key in ("preprocess", "label_ranges"):
            if not isinstance(ckpt.get(key), dict):
                raise ValueError(f"checkpoint {str(path)!r}: missing or malformed {key!r} entry")
        pre = PreprocessParams.from_dict(ckpt["preprocess"], where="checkpoint.preprocess")
        meta = {k: ckpt.get(k) for k in ("dataset_hash", "epoch", "metrics", "knife", "camera", "model")}
        meta["path"] = str(path)
        return cls(
            model,
            pre,
            ckpt["label_ranges"],
            device=device,
            batch_size_max=batch_size_max,
            cuda_graph=cuda_graph,
            channels_last=channels_last,
            threads=threads,
            meta=meta,
            **kwargs,
        )

    # ------------------------------------------------------------------ inference
    def __call__(self, images: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """Same as :meth:`predict`."""
        return self.predict(images)

    def predict(self, images: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """RGB uint8 image(s) → float64 ``(3,)`` for one ``(H, W, 3)`` image, ``(B, 3)`` for a batch.

        Columns are ``(dx_mm, dz_mm, dphi_deg)``.

        Raises:
            ValueError: an image is not a uint8 ``(H, W, 3)`` array, or the batch is empty.
        """
        batch, single = _as_image_batch(images)
        out = np.empty((len(batch), 3), dtype=np.float64)
        for i0, i1 in _chunks(batch, self.batch_size_max, by_shape=self.device_preprocess):
            chunk, b = batch[i0:i1], i1 - i0
            if self.device_preprocess:
                frame = chunk[0].shape[:2]
                self.preprocess_for(*frame)  # reject a frame of an unknown aspect ratio before staging
                host = self._stage("frames", b, (*frame, 3), torch.uint8)
                hn = host.numpy()
                for j, img in enumerate(chunk):
                    hn[j] = img
            else:
                frame = None
                host = self._stage("input", b, self.input_shape, torch.float32)
                hn = host.numpy()
                with _opencv_single_thread():
                    for j, img in enumerate(chunk):
                        preprocess_image(img, self.preprocess_for(*img.shape[:2]), hn[j])
            out[i0:i1] = self._run_host(host, frame)
        return out[0] if single else out

    def estimate(self, image: np.ndarray) -> KnifeEstimate:
        """One RGB uint8 ``(H, W, 3)`` image → :class:`KnifeEstimate`."""
        if not isinstance(image, np.ndarray) or image.ndim != 3:
            raise ValueError(f"image: expected one uint8 (H, W, 3) array, got {_describe(image)}")
        dx, dz, dphi = self.predict(image)
        return KnifeEstimate(float(dx), float(dz), float(dphi))

    def predict_preprocessed(self, x: np.ndarray) -> np.ndarray:
        """Preprocessed float32 ``(B, 3, S, S)`` (or ``(3, S, S)``) host array → float64 ``(B, 3)`` (or ``(3,)``)."""
        if not isinstance(x, np.ndarray) or x.dtype != np.float32:
            raise ValueError(f"x: expected a float32 numpy array of shape (B, {', '.join(map(str, self.input_shape))})"
                             f", got {_describe(x)}")  # fmt: skip
        single = x.ndim == 3
        xb = x[None] if single else x
        self._check_input_shape(tuple(xb.shape))
        out = np.empty((len(xb), 3), dtype=np.float64)
        for i0, i1 in _chunks(xb, self.batch_size_max):
            host = self._stage("input", i1 - i0, self.input_shape, torch.float32)
            host.numpy()[:] = xb[i0:i1]
            out[i0:i1] = self._run_host(host, None)
        return out[0] if single else out

    def predict_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """Preprocessed float32 ``(B, 3, S, S)`` tensor on the estimator's device → float32 ``(B, 3)`` there.

        No host round trip: for throughput with input already on the device. The result of a CUDA graph
        replay is a view of a static buffer that the graphs share memory with: it is valid until the next call
        of this estimator; clone it to keep it. ``B`` must be ``<= batch_size_max``.
        """
        if not isinstance(x, torch.Tensor) or x.dtype != torch.float32 or x.device != self.device.torch:
            got = f"{type(x).__name__} {getattr(x, 'dtype', '')} on {getattr(x, 'device', '')}"
            raise ValueError(f"x: expected a float32 tensor on {self.device.torch}, got {got}")
        self._check_input_shape(tuple(x.shape))
        if len(x) > self.batch_size_max:
            raise ValueError(f"x: batch {len(x)} > batch_size_max={self.batch_size_max}")
        if self._cvnet is not None:
            return torch.from_numpy(self._cv_forward(x.contiguous().numpy()))
        with torch.inference_mode():
            if self.cuda_graph:
                entry = self._graph(len(x), None)
                if entry.graph is not None:
                    entry.x.copy_(x)
                    entry.graph.replay()
                    return entry.y
            return self._fn(x)

    def forward_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames ``(B, H, W, 3)`` (RGB) on the estimator's device → float32 estimates ``(B, 3)`` there.

        The device path (torch backend): :class:`DevicePreprocess` and the network, with no CUDA graph of its own
        and no host synchronization, so a caller can capture it inside its own graph (the plastering loop does).
        On the CPU with the OpenCV backend the frames go through the OpenCV path (:meth:`predict`).
        """
        if not isinstance(frames, torch.Tensor) or frames.dtype != torch.uint8 or frames.ndim != 4:
            raise ValueError(f"frames: expected a uint8 (B, H, W, 3) tensor, got {_describe(frames)}")
        if frames.device != self.device.torch or frames.shape[-1] != 3:
            raise ValueError(f"frames: expected (B, H, W, 3) on {self.device.torch}, got {_describe(frames)}")
        if self._cvnet is not None or not self.device_preprocess:
            return torch.from_numpy(self.predict(frames.cpu().numpy())).float().to(self.device.torch)
        with torch.no_grad():
            return self._forward(frames, (int(frames.shape[1]), int(frames.shape[2]))).float()

    def _check_input_shape(self, shape: tuple[int, ...]) -> None:
        if len(shape) != 4 or shape[1:] != self.input_shape or shape[0] < 1:
            raise ValueError(f"x: expected shape (B >= 1, {', '.join(map(str, self.input_shape))}), got {shape}")

    def _stage(self, kind: str, b: int, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """The first ``b`` rows of a reusable host buffer ``(n, *shape)``, pinned on CUDA, grown ×2 up to the cap."""
        key = (kind, *shape)
        buf = self._staging.get(key)
        if buf is None or len(buf) < b:
            n = min(self.batch_size_max, max(b, 2 * (0 if buf is None else len(buf))))
            buf = torch.empty((n, *shape), dtype=dtype, pin_memory=self.device.is_cuda)
            self._staging[key] = buf
        return buf[:b]

    def _forward(self, x: torch.Tensor, frame: tuple[int, int] | None) -> torch.Tensor:
        """The network on a device batch: preprocessed float32, or uint8 frames of size ``frame`` (preprocessed)."""
        if frame is not None:
            pre = self._device_pre.get(frame)
            if pre is None:
                pre = DevicePreprocess(self.preprocess_for(*frame), *frame).to(self.device.torch)
                self._device_pre[frame] = pre
            x = pre(x)
        return self._fn(x)

    def _run_host(self, host: torch.Tensor, frame: tuple[int, int] | None) -> np.ndarray:
        """Run a staged host batch (see :meth:`_forward`); returns float64 ``(b, 3)``."""
        b = len(host)
        if self._cvnet is not None:
            return self._cv_forward(host.numpy()).astype(np.float64)
        with torch.inference_mode():
            if not self.device.is_cuda:
                return self._forward(host, frame).double().numpy()
            entry = self._graph(b, frame) if self.cuda_graph else None
            if entry is not None and entry.graph is not None:
                entry.x.copy_(host, non_blocking=True)
                entry.graph.replay()
                y = entry.y
            else:  # eager: no graphs, or capture failed for this batch size
                y = self._forward(host.to(self.device.torch, non_blocking=True), frame)
            out = self._stage("output", b, (3,), torch.float32)
            out.copy_(y, non_blocking=True)
            torch.cuda.current_stream(self.device.torch).synchronize()
            return out.numpy().astype(np.float64)

    def _cv_forward(self, x: np.ndarray) -> np.ndarray:
        """OpenCV DNN forward of a float32 ``(b, 3, S, S)`` array → float32 ``(b, 3)`` mm/deg."""
        self._cvnet.setInput(x)
        return self._cvnet.forward().reshape(len(x), 3)

    def _graph(self, b: int, frame: tuple[int, int] | None) -> _GraphEntry:
        """The CUDA graph of ``b`` frames of size ``frame`` (``None``: of preprocessed input).

        Warm-up and capture on first use; an eager entry if capture fails.
        """
        key = (b,) if frame is None else (b, *frame)
        entry = self._graphs.get(key)
        if entry is not None:
            return entry
        dev = self.device.torch
        if frame is None:
            x = torch.zeros((b, *self.input_shape), dtype=torch.float32, device=dev)
        else:
            x = torch.zeros((b, *frame, 3), dtype=torch.uint8, device=dev)
        side = torch.cuda.Stream(dev)
        side.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.stream(side):
            for _ in range(3):  # warm-up: cuDNN algorithm selection, allocator, lazy init — outside the capture
                y = self._forward(x, frame)
        torch.cuda.current_stream(dev).wait_stream(side)
        torch.cuda.synchronize(dev)
        try:
            if self._pool is None:
                self._pool = torch.cuda.graph_pool_handle()
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph, pool=self._pool):
                y = self._forward(x, frame)
            graph.replay()
            torch.cuda.synchronize(dev)
            entry = _GraphEntry(graph, x, y)
            log.info("KnifeEstimator: captured a CUDA graph for %s", _graph_name(key))
        except RuntimeError as e:  # capture unsupported (driver, op): run this batch size eagerly
            log.warning("KnifeEstimator: CUDA graph capture failed for %s (%s); running eagerly", _graph_name(key), e)
            torch.cuda.synchronize(dev)
            entry = _GraphEntry(None, x, y)
        self._graphs[key] = entry
        return entry

    # ------------------------------------------------------------------ export
    def export_torchscript(self, path: str | os.PathLike, batch_size: int = 1) -> Path:
        """Save a traced, frozen TorchScript module: preprocessed ``(B, 3, S, S)`` float32 → ``(B, 3)`` mm/deg.

        The module runs on the CPU in this estimator's precision; denormalization is included, OpenCV
        preprocessing is not (run :func:`knife_net.preprocess_image` with the parameters stored in the extra
        file ``knife_meta.json``: ``preprocess``, ``label_ranges``, ``label_keys``). Written atomically.

        Args:
            path: output file (``.pt``).
            batch_size: batch of the example input used for tracing (the module accepts any batch).

        Returns:
            The written path.
        """
        core = copy.deepcopy(self._core).to("cpu").eval()
        example = torch.zeros((batch_size, *self.input_shape), dtype=torch.float32)
        frozen = _freeze(core, example, optimize=False)
        extra = {"knife_meta.json": json.dumps(self._meta_dict())}
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            torch.jit.save(frozen, buf, _extra_files=extra)
        return atomic_write_bytes(path, buf.getvalue())

    def export_onnx(self, path: str | os.PathLike) -> Path:
        """Export to ONNX (preprocessed ``(B, 3, S, S)`` float32 → ``(B, 3)`` mm/deg, dynamic batch), atomically.

        The same graph the OpenCV backend runs (opset 17, torch's TorchScript-based exporter), in fp32.

        Raises:
            ImportError: the ``onnx`` package is not installed.
        """
        return atomic_write_bytes(path, _onnx_bytes(self._core, self.input_shape))

    def _meta_dict(self) -> dict[str, Any]:
        return {
            "format": "cfw-knife-torchscript",
            "version": 1,
            "label_keys": list(LABEL_KEYS),
            "label_ranges": self.label_ranges,
            "preprocess": self.preprocess.to_dict(),
            "precision": self.precision,
        }

    def __repr__(self) -> str:
        return (
            f"KnifeEstimator(device={self.device}, input_size={self.preprocess.input_size}, precision={self.precision}"
            f", cuda_graph={self.cuda_graph}, channels_last={self.channels_last}, graphs={sorted(self._graphs)})"
        )


_BACKENDS = ("auto", "opencv", "torch")


@contextlib.contextmanager
def _opencv_single_thread():
    """OpenCV at one thread inside, then restored.

    The preprocessing of one frame is a handful of small ops, whose parallel regions cost more than they save
    (2-core AMD EPYC, 640×480 → 128 px, OpenCV DNN backend at 2 threads, side by side: frame p50 5.98 vs 7.03 ms,
    p95 7.29 vs 9.28 ms).
    """
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(n)


def _onnx_bytes(core: nn.Module, input_shape: tuple[int, ...]) -> bytes:
    """ONNX model (opset 17, dynamic batch, fp32) of ``core``, via torch's TorchScript-based exporter."""
    if importlib.util.find_spec("onnx") is None:
        raise ImportError(
            "ONNX export (and the OpenCV DNN backend, which runs the ONNX graph) needs the "
            "package 'onnx' (pip install onnx); it is not installed. Use backend='torch' without it."
        )
    core = copy.deepcopy(core).to("cpu").float().eval()
    core.dtype = torch.float32
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            core,
            (torch.zeros((1, *input_shape), dtype=torch.float32),),
            buf,
            input_names=["image"],
            output_names=["labels"],
            dynamic_axes={"image": {0: "batch"}, "labels": {0: "batch"}},
            opset_version=17,
            dynamo=False,
        )
    return buf.getvalue()


def _opencv_net(onnx: bytes) -> Any:
    """An OpenCV DNN net (CPU, OpenCV's own backend) of an ONNX model."""
    try:
        net = cv2.dnn.readNetFromONNX(np.frombuffer(onnx, np.uint8))
    except cv2.error as e:
        raise RuntimeError(f"OpenCV {cv2.__version__} DNN could not read the knife network's ONNX graph ({e}); "
                           "use backend='torch'") from e  # fmt: skip
    net.setPreferableBackend(cv2.dnn.DNN_BACKEND_OPENCV)
    return net


def _freeze(module: nn.Module, example: torch.Tensor, optimize: bool = True) -> torch.jit.ScriptModule:
    """Trace + freeze (+ ``optimize_for_inference`` on the CPU); TorchScript deprecation warnings silenced."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(module, example, check_trace=False)
        frozen = torch.jit.freeze(traced.eval())
        if optimize and example.device.type == "cpu":
            with contextlib.suppress(RuntimeError):  # needs oneDNN; keep the frozen module otherwise
                frozen = torch.jit.optimize_for_inference(frozen)
    return frozen


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray | torch.Tensor):
        return f"{type(x).__name__} dtype={x.dtype} shape={tuple(x.shape)}"
    return type(x).__name__


def _as_image_batch(images: Any) -> tuple[list[np.ndarray] | np.ndarray, bool]:
    """Validate image input → (sequence of (H, W, 3) uint8 images, was it a single image)."""
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8 or images.ndim not in (3, 4) or images.shape[-1] != 3 or 0 in images.shape:
            raise ValueError(f"images: expected RGB uint8 of shape (H, W, 3) or (B, H, W, 3), got {_describe(images)}")
        return (images[None], True) if images.ndim == 3 else (images, False)
    if isinstance(images, list | tuple):
        if not images:
            raise ValueError("images: empty list; expected at least one RGB uint8 (H, W, 3) image")
        for i, img in enumerate(images):
            if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
                raise ValueError(f"images[{i}]: expected an RGB uint8 (H, W, 3) array, got {_describe(img)}")
        return list(images), False
    raise ValueError(f"images: expected a numpy uint8 array or a list of them, got {_describe(images)}")


def load_torchscript_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The ``knife_meta.json`` stored with :meth:`KnifeEstimator.export_torchscript` (preprocess, label ranges)."""
    extra = {"knife_meta.json": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    return json.loads(extra["knife_meta.json"])
