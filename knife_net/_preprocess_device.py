"""The preprocessing of :func:`knife_net.preprocess_image` as torch ops, so that a frame can cross to the GPU as is.

:class:`DevicePreprocess` runs crop → brightness/contrast → resize → [local contrast normalization] → [low-pass]
→ ImageNet normalization on uint8 frames already on the device (CPU or CUDA), inside the estimator's CUDA graph.
It reproduces OpenCV's own arithmetic rather than the ideal operation, so its output equals the OpenCV path's
(the one training saw) bit for bit wherever OpenCV computes in integers, and to float rounding elsewhere:

- ``cv2.convertScaleAbs``: ``|a x + b|`` as one float32 fused multiply-add (what its SIMD kernel computes),
  rounded half to even, saturated.
- ``cv2.resize(INTER_AREA)`` (both sides shrink): integer factors take OpenCV's fast path (exact sums; ×2 rounds
  ``(s + 2) >> 2``, other factors ``round(s · float32(1/area))``); other factors the area table of fractional
  cell weights, accumulated in float32 in OpenCV's order, then rounded.
- ``cv2.resize(INTER_LINEAR)`` (otherwise): 11-bit fixed-point weights, the horizontal pass in int32, the
  vertical pass as OpenCV's SIMD kernel does it (``((h >> 4) · β) >> 16`` per tap, then ``(v + 2) >> 2``).
- ``cv2.cvtColor(RGB2GRAY)``: ``(9798 R + 19235 G + 3735 B + 2^14) >> 15``.
- ``cv2.GaussianBlur`` on uint8: OpenCV's bit-exact fixed-point kernel (8 fractional bits, error diffusion) in
  both passes, rounded ``(v + 2^15) >> 16``; on float32 (the LCN window): the same float32 kernel, summed in
  float64 (so no TF32 either) and rounded to float32.

``tests/test_knife_preprocess.py`` checks it against the OpenCV path (noise, ramp and flat-patch frames, eight
frame-size/parameter cases and two with LCN), so an OpenCV release that changed its arithmetic would fail there.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import torch
from torch import nn

from ._preprocess import IMAGENET_MEAN, IMAGENET_STD, PreprocessParams

__all__ = ["DevicePreprocess", "normalize_uint8"]


def normalize_uint8(x: torch.Tensor) -> torch.Tensor:
    """uint8 ``(B, S, S, 3)`` → ImageNet-normalized float32 ``(B, 3, S, S)`` (channels_last strides), on x's device.

    The same float32 operations as :func:`knife_net.preprocess_image`, so the same values bit for bit.
    """
    mean, std = _imagenet_stats(x.device)
    return (x.permute(0, 3, 1, 2).float() * np.float32(1.0 / 255.0) - mean) / std


@functools.cache
def _imagenet_stats(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1, 3, 1, 1)`` mean and std on ``device``, made once (no host→device copy inside a CUDA-graph capture)."""
    return tuple(torch.as_tensor(v, device=device).view(1, 3, 1, 1) for v in (IMAGENET_MEAN, IMAGENET_STD))


def _area_taps(n: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's INTER_AREA table for ``n → s`` source pixels (``computeResizeAreaTab``).

    Returns indices and float32 weights ``(s, K)`` in OpenCV's summation order; unused taps have weight 0
    (adding ``+0`` changes no float).
    """
    scale = 1.0 / (s / n)  # as OpenCV forms it: 1 / inv_scale
    rows: list[list[tuple[int, float]]] = []
    for d in range(s):
        f1 = d * scale
        f2 = f1 + scale
        cell = min(scale, n - f1)
        s2 = min(math.floor(f2), n - 1)
        s1 = min(math.ceil(f1), s2)
        taps = []
        if s1 - f1 > 1e-3:
            taps.append((s1 - 1, (s1 - f1) / cell))
        taps += [(x, 1.0 / cell) for x in range(s1, s2)]
        if f2 - s2 > 1e-3:
            taps.append((s2, min(min(f2 - s2, 1.0), cell) / cell))
        rows.append(taps)
    k = max(len(t) for t in rows)
    idx = np.zeros((s, k), np.int64)
    w = np.zeros((s, k), np.float32)
    for d, taps in enumerate(rows):
        for j, (i, a) in enumerate(taps):
            idx[d, j], w[d, j] = i, a
    return idx, w


def _linear_taps(n: int, s: int, clamp_weight: bool) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's INTER_LINEAR taps for ``n → s``: indices ``(s, 2)`` and 11-bit fixed-point weights ``(s, 2)``.

    ``clamp_weight``: the horizontal table, where OpenCV also zeroes the weight outside the image; the vertical
    one only clamps the row index.
    """
    scale = 1.0 / (s / n)
    idx = np.zeros((s, 2), np.int64)
    w = np.zeros((s, 2), np.int64)
    for d in range(s):
        f = np.float32((d + 0.5) * scale - 0.5)
        i = math.floor(f)
        f = np.float32(f - i)
        if clamp_weight and i < 0:
            f, i = np.float32(0.0), 0
        if clamp_weight and i >= n - 1:
            f, i = np.float32(0.0), n - 1
        idx[d] = (min(max(i, 0), n - 1), min(max(i + 1, 0), n - 1))
        w[d] = (int(np.rint(np.float32(1.0 - f) * 2048)), int(np.rint(f * 2048)))
    return idx, w


def _gauss_fixed(sigma: float) -> np.ndarray:
    """OpenCV's bit-exact uint8 Gaussian kernel (``getGaussianKernelFixedPoint_ED``, 8 fractional bits)."""
    n = round(sigma * 3 * 2 + 1) | 1
    half = n // 2
    x = np.arange(1 - n, 0, 2, dtype=np.float64)[:half]
    t = np.exp(x * x * (-0.125 / (sigma * sigma)))
    vals = t / (2.0 * t.sum() + 1.0)
    out = np.zeros(n, np.int64)
    err = 0.0
    for i in range(half):
        adj = vals[i] * 256 + err
        v = int(np.rint(adj))
        err = adj - v
        out[i] = out[n - 1 - i] = v
    out[half] = 256 - 2 * int(out[:half].sum())
    return out


def _reflect101(n: int, pad: int) -> np.ndarray:
    """Source indices of ``BORDER_REFLECT_101`` padding of a length-``n`` axis by ``pad`` on both sides."""
    i = np.abs(np.arange(-pad, n + pad))
    while (i > n - 1).any():
        i = np.where(i > n - 1, 2 * (n - 1) - i, i)
        i = np.abs(i)
    return i


class DevicePreprocess(nn.Module):
    """``preprocess_image`` for a batch of ``height × width`` RGB frames on the device, as OpenCV computes it.

    Args:
        params: the checkpoint's preprocessing.
        height: frame height in pixels.
        width: frame width in pixels.

    ``forward``: uint8 ``(B, height, width, 3)`` → float32 ``(B, 3, S, S)`` (channels_last strides).
    """

    def __init__(self, params: PreprocessParams, height: int, width: int) -> None:
        super().__init__()
        params.validate()
        if not (isinstance(height, int) and isinstance(width, int) and height >= 1 and width >= 1):
            raise ValueError(f"frame size must be positive ints, got height={height!r}, width={width!r}")
        self.params = params
        self.frame = (height, width)
        x0, y0, x1, y1 = params.roi_pixels(width, height)
        self.crop = (y0, y1, x0, x1)
        h, w, s = y1 - y0, x1 - x0, params.input_size
        self.mode = "area" if h >= s and w >= s else "linear"
        if self.mode == "area":
            fy, fx = 1.0 / (s / h), 1.0 / (s / w)
            self.fast = (int(fy), int(fx)) if fy == int(fy) and fx == int(fx) else None
            taps = (_area_taps(h, s), _area_taps(w, s))
        else:
            self.fast = None
            taps = (_linear_taps(h, s, clamp_weight=False), _linear_taps(w, s, clamp_weight=True))
        for axis, (idx, wt) in zip("yx", taps, strict=True):
            self.register_buffer(f"idx_{axis}", torch.from_numpy(idx), persistent=False)
            self.register_buffer(f"w_{axis}", torch.from_numpy(wt), persistent=False)
        if params.lcn_sigma_px > 0:
            k = float(params.lcn_sigma_px)
            kern = cv2.getGaussianKernel(round(k * 4 * 2 + 1) | 1, k, cv2.CV_32F)[:, 0].astype(np.float64)
            self.register_buffer("lcn_kernel", torch.from_numpy(kern), persistent=False)
            self.register_buffer("lcn_pad", torch.from_numpy(_reflect101(s, len(kern) // 2)), persistent=False)
        if params.blur_sigma_px > 0:
            kern = _gauss_fixed(float(params.blur_sigma_px)).astype(np.float64)
            self.register_buffer("blur_kernel", torch.from_numpy(kern), persistent=False)
            self.register_buffer("blur_pad", torch.from_numpy(_reflect101(s, len(kern) // 2)), persistent=False)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.dtype != torch.uint8 or frames.ndim != 4 or tuple(frames.shape[1:]) != (*self.frame, 3):
            raise ValueError(
                f"frames: expected uint8 (B, {self.frame[0]}, {self.frame[1]}, 3), got {frames.dtype} "
                f"{tuple(frames.shape)}"
            )
        p = self.params
        y0, y1, x0, x1 = self.crop
        x = frames[:, y0:y1, x0:x1]  # (B, h, w, 3)
        if p.contrast != 1.0 or p.brightness != 0.0:  # cv2.convertScaleAbs: a float32 FMA (its SIMD kernel)
            v = (x.double() * float(np.float32(p.contrast)) + float(np.float32(p.brightness))).float()
            x = torch.round(v.abs()).clamp_(0, 255).to(torch.uint8)
        x = self._resize(x)  # (B, S, S, 3) int32 in [0, 255]
        if p.lcn_sigma_px > 0:
            x = self._lcn(x)  # (B, S, S, 1)
        if p.blur_sigma_px > 0:
            x = self._blur_u8(x)
        if x.shape[-1] == 1:
            x = x.expand(*x.shape[:-1], 3)
        return normalize_uint8(x)

    # ------------------------------------------------------------------ resize
    def _resize(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "linear":
            return self._resize_linear(x)
        if self.fast is not None:
            return self._resize_area_fast(x)
        xf = x.float()
        h = xf[:, :, self.idx_x[:, 0]] * self.w_x[:, 0, None]  # horizontal: buf = 0 + S[si] alpha, buf += ... in order
        for j in range(1, self.idx_x.shape[1]):
            h = h + xf[:, :, self.idx_x[:, j]] * self.w_x[:, j, None]
        out = h[:, self.idx_y[:, 0]] * self.w_y[:, 0, None, None]  # vertical: sum = beta0 buf0; sum += ...
        for j in range(1, self.idx_y.shape[1]):
            out = out + h[:, self.idx_y[:, j]] * self.w_y[:, j, None, None]
        return torch.round(out).clamp_(0, 255).to(torch.int32)

    def _resize_area_fast(self, x: torch.Tensor) -> torch.Tensor:
        fy, fx = self.fast
        b, h, w, c = x.shape
        s = x.to(torch.int32).view(b, h // fy, fy, w // fx, fx, c).sum(dim=(2, 4), dtype=torch.int32)
        if (fy, fx) == (2, 2):
            return (s + 2) >> 2
        area = np.float32(1.0 / (fy * fx))
        return torch.round(s.float() * area).clamp_(0, 255).to(torch.int32)

    def _resize_linear(self, x: torch.Tensor) -> torch.Tensor:
        xi = x.to(torch.int32)
        wx, wy = self.w_x.to(torch.int32), self.w_y.to(torch.int32)
        h = xi[:, :, self.idx_x[:, 0]] * wx[:, 0, None] + xi[:, :, self.idx_x[:, 1]] * wx[:, 1, None]
        v = ((h[:, self.idx_y[:, 0]] >> 4) * wy[:, 0, None, None]) >> 16
        v = v + (((h[:, self.idx_y[:, 1]] >> 4) * wy[:, 1, None, None]) >> 16)
        return ((v + 2) >> 2).clamp_(0, 255)

    # ------------------------------------------------------------------ LCN and low-pass
    @staticmethod
    def _sep_conv(x: torch.Tensor, kernel: torch.Tensor, pad_idx: torch.Tensor) -> torch.Tensor:
        """Separable correlation of float64 ``(B, S, S, C)`` with ``kernel``, border via the index table."""
        b, s, _, c = x.shape
        k = kernel.view(1, 1, -1)
        t = x[:, :, pad_idx].permute(0, 1, 3, 2).reshape(-1, 1, pad_idx.numel())  # rows along x
        t = torch.nn.functional.conv1d(t, k).view(b, s, c, s).permute(0, 1, 3, 2)
        t = t[:, pad_idx].permute(0, 2, 3, 1).reshape(-1, 1, pad_idx.numel())  # columns along y
        return torch.nn.functional.conv1d(t, k).view(b, s, c, s).permute(0, 3, 1, 2)

    def _lcn(self, x: torch.Tensor) -> torch.Tensor:
        r, g, b = x[..., 0], x[..., 1], x[..., 2]
        y = ((r * 9798 + g * 19235 + b * 3735 + (1 << 14)) >> 15).float()[..., None]
        m = self._sep_conv(y.double(), self.lcn_kernel, self.lcn_pad).float()
        d = y - m
        sd = torch.sqrt(self._sep_conv((d * d).double(), self.lcn_kernel, self.lcn_pad).float())
        v = 128.0 + 48.0 * d / (sd + 4.0)  # float32, in the numpy path's order
        return torch.round(v).clamp_(0, 255).to(torch.int32)

    def _blur_u8(self, x: torch.Tensor) -> torch.Tensor:
        v = self._sep_conv(x.double(), self.blur_kernel, self.blur_pad)  # exact: integers below 2^53
        return torch.floor((v + 32768.0) / 65536.0).clamp_(0, 255).to(torch.int32)
