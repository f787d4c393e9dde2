"""Image preprocessing of the thesis (§6.3.2): crop to the region of interest, brightness/contrast, resize.

One implementation for training and for the runtime estimator. The region of interest is given as fractions
of the image size, so the same parameters serve a 640×480 RealSense frame and a smaller simulated render.
Output is ImageNet-normalized float32 CHW (what torchvision's MobileNetV2 expects).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from cfw_learn import Config

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PreprocessParams",
    "preprocess_batch",
    "preprocess_image",
    "preprocess_uint8",
]

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclasses.dataclass
class PreprocessParams(Config):
    """Crop → brightness/contrast → resize → [local contrast normalization] → [low-pass] → normalize.

    Attributes:
        roi: ``(x0, y0, x1, y1)`` as fractions of width/height, ``0 <= x0 < x1 <= 1``.
        input_size: side of the square network input in pixels.
        contrast: gain ``alpha`` of ``cv2.convertScaleAbs`` (1 = unchanged).
        brightness: offset ``beta`` in 8-bit levels (0 = unchanged).
        blur_sigma_px: Gaussian low-pass of the resized network input, sigma in input pixels (0 = off). A
            fixed pre-blur makes the model see every image at least this blurred, so a camera that is more
            out of focus than any training image moves the input less (a robustness knob, paid for in detail).
        lcn_sigma_px: local contrast normalization of the resized input, sigma in input pixels of its Gaussian
            window (0 = off). On, the input becomes grey ``128 + 48 (Y - m) / (s + 4)`` in all three channels, with
            ``Y`` the luminance and ``m``, ``s`` its mean and standard deviation over the window: the light's
            colour, level and slow fall-off across the blade are divided out, so lighting the model has not seen
            moves the input less (a robustness knob, paid for in colour and in the noise of flat regions).
    """

    roi: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    input_size: int = 128
    contrast: float = 1.0
    brightness: float = 0.0
    blur_sigma_px: float = 0.0
    lcn_sigma_px: float = 0.0

    def validate(self) -> None:
        super().validate()
        x0, y0, x1, y1 = (float(v) for v in self.roi)
        if not (0.0 <= x0 < x1 <= 1.0 and 0.0 <= y0 < y1 <= 1.0):
            raise ValueError(f"roi={tuple(self.roi)!r}: expected fractions 0 <= x0 < x1 <= 1, 0 <= y0 < y1 <= 1")
        if not (isinstance(self.input_size, int) and 32 <= self.input_size <= 1024):
            raise ValueError(f"input_size={self.input_size!r}: expected an int in [32, 1024]")
        if not (np.isfinite(self.contrast) and self.contrast > 0):
            raise ValueError(f"contrast={self.contrast!r}: expected a finite value > 0")
        if not (np.isfinite(self.brightness) and abs(self.brightness) <= 255):
            raise ValueError(f"brightness={self.brightness!r}: expected a finite value in [-255, 255]")
        if not (np.isfinite(self.blur_sigma_px) and 0 <= self.blur_sigma_px <= 16):
            raise ValueError(f"blur_sigma_px={self.blur_sigma_px!r}: expected a finite value in [0, 16] (input px)")
        if not (np.isfinite(self.lcn_sigma_px) and 0 <= self.lcn_sigma_px <= self.input_size / 4):
            raise ValueError(
                f"lcn_sigma_px={self.lcn_sigma_px!r}: expected a finite value in [0, input_size / 4 = "
                f"{self.input_size / 4:g}] (input px, 0 = off)"
            )

    def roi_pixels(self, width: int, height: int) -> tuple[int, int, int, int]:
        """The ROI as integer pixel bounds ``(x0, y0, x1, y1)`` of a ``width × height`` image."""
        x0, y0, x1, y1 = self.roi
        px = (round(x0 * width), round(y0 * height), round(x1 * width), round(y1 * height))
        return px[0], px[1], max(px[2], px[0] + 1), max(px[3], px[1] + 1)


def _check_image(img: np.ndarray) -> None:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        got = f"{type(img).__name__} {getattr(img, 'dtype', '')} shape {getattr(img, 'shape', '')}"
        raise ValueError(f"image: expected a uint8 array of shape (H, W, 3) in RGB order, got {got}")


def preprocess_uint8(img: np.ndarray, params: PreprocessParams) -> np.ndarray:
    """One RGB uint8 ``(H, W, 3)`` image → crop → brightness/contrast → resize → LCN → low-pass: uint8 ``(S, S, 3)``."""
    _check_image(img)
    h, w = img.shape[:2]
    x0, y0, x1, y1 = params.roi_pixels(w, h)
    crop = img[y0:y1, x0:x1]
    if params.contrast != 1.0 or params.brightness != 0.0:
        crop = cv2.convertScaleAbs(crop, alpha=float(params.contrast), beta=float(params.brightness))
    s = params.input_size
    interp = cv2.INTER_AREA if crop.shape[0] >= s and crop.shape[1] >= s else cv2.INTER_LINEAR
    small = cv2.resize(crop, (s, s), interpolation=interp)
    if params.lcn_sigma_px > 0:
        y = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32)
        k = float(params.lcn_sigma_px)
        m = cv2.GaussianBlur(y, (0, 0), k, borderType=cv2.BORDER_REFLECT_101)
        d = y - m
        sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), k, borderType=cv2.BORDER_REFLECT_101))
        small = np.clip(np.rint(128.0 + 48.0 * d / (sd + 4.0)), 0, 255).astype(np.uint8)  # grey, (S, S)
    if params.blur_sigma_px > 0:  # on the one grey channel after LCN: the same result as on its three copies
        small = cv2.GaussianBlur(small, (0, 0), float(params.blur_sigma_px), borderType=cv2.BORDER_REFLECT_101)
    return cv2.merge((small, small, small)) if small.ndim == 2 else small


def preprocess_image(img: np.ndarray, params: PreprocessParams, out: np.ndarray | None = None) -> np.ndarray:
    """One RGB uint8 ``(H, W, 3)`` image → normalized float32 ``(3, S, S)`` (written into ``out`` if given)."""
    small = preprocess_uint8(img, params)
    s = params.input_size
    x = (small.astype(np.float32) * np.float32(1.0 / 255.0) - IMAGENET_MEAN) / IMAGENET_STD
    chw = x.transpose(2, 0, 1)
    if out is None:
        return np.ascontiguousarray(chw)
    if out.shape != (3, s, s) or out.dtype != np.float32:
        raise ValueError(f"out: expected float32 of shape (3, {s}, {s}), got {out.dtype} {out.shape}")
    out[...] = chw
    return out


def preprocess_batch(images: np.ndarray | list[np.ndarray], params: PreprocessParams) -> np.ndarray:
    """A batch ``(B, H, W, 3)`` (or a list of images) → float32 ``(B, 3, S, S)``."""
    n = len(images)
    s = params.input_size
    out = np.empty((n, 3, s, s), dtype=np.float32)
    for i in range(n):
        preprocess_image(images[i], params, out[i])
    return out
