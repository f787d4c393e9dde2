"""Image-space randomization after rendering (OpenCV): exposure, blur, sensor noise, JPEG — seeded.

Scene-level randomization (lighting, colours, dots, plaster smudges that occlude dots, camera jitter) happens in
the simulator (``knife_net._sim.RandomizationParams``); the ``ood`` profile there uses unseen lighting (low,
strongly tinted) and recolours exactly 20 % of the dots with plaster. Here the ``ood`` profile adds a stronger blur
than training ever sees. Depth images are never augmented (they feed the label pipeline).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from cfw_learn import Config

__all__ = ["AugmentParams", "augment_images", "augment_profile"]


@dataclasses.dataclass
class AugmentParams(Config):
    """Uniform ranges ``(lo, hi)`` of the per-image draws.

    Attributes:
        gain: exposure gain (multiplies the linear image).
        offset: brightness offset in 8-bit levels.
        gamma: display gamma applied after gain/offset.
        blur_sigma_px: Gaussian blur sigma in pixels (0 = none).
        noise_sigma: additive Gaussian sensor noise in 8-bit levels.
        jpeg_quality: JPEG re-encode quality (100 = skip).
        jpeg_prob: probability of the JPEG step.
    """

    gain: tuple[float, float] = (0.8, 1.2)
    offset: tuple[float, float] = (-12.0, 12.0)
    gamma: tuple[float, float] = (0.85, 1.15)
    blur_sigma_px: tuple[float, float] = (0.0, 1.1)
    noise_sigma: tuple[float, float] = (0.0, 4.0)
    jpeg_quality: tuple[float, float] = (60.0, 95.0)
    jpeg_prob: float = 0.5

    def validate(self) -> None:
        super().validate()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and (len(v) != 2 or not v[0] <= v[1] or not all(math.isfinite(x) for x in v)):
                raise ValueError(f"AugmentParams.{f.name} must be (lo, hi) with lo <= hi, got {v!r}")
        if self.blur_sigma_px[0] < 0 or self.noise_sigma[0] < 0 or self.gain[0] <= 0 or self.gamma[0] <= 0:
            raise ValueError(f"AugmentParams: blur/noise must be >= 0 and gain/gamma > 0, got {self}")
        if not (1 <= self.jpeg_quality[0] and self.jpeg_quality[1] <= 100):
            raise ValueError(f"AugmentParams.jpeg_quality must lie in [1, 100], got {self.jpeg_quality!r}")
        if not 0.0 <= self.jpeg_prob <= 1.0:
            raise ValueError(f"AugmentParams.jpeg_prob must lie in [0, 1], got {self.jpeg_prob!r}")


def augment_profile(name: str) -> AugmentParams:
    """``"train"``, ``"ood"`` (blur sigma 1.2–2.0 px, beyond training's 1.1) or ``"none"`` (identity)."""
    if name == "train":
        return AugmentParams()
    if name == "ood":
        return AugmentParams(blur_sigma_px=(1.2, 2.0), noise_sigma=(2.0, 5.0))
    if name == "none":
        return AugmentParams(
            gain=(1.0, 1.0), offset=(0.0, 0.0), gamma=(1.0, 1.0), blur_sigma_px=(0.0, 0.0), noise_sigma=(0.0, 0.0),
            jpeg_quality=(100.0, 100.0), jpeg_prob=0.0,
        )  # fmt: skip
    raise ValueError(f"augment profile must be 'train', 'ood' or 'none', got {name!r}")


def augment_images(
    rgb: np.ndarray, params: AugmentParams, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Augment a batch ``(B, H, W, 3)`` uint8 RGB; returns the new batch and per-image parameter columns."""
    params.validate()
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 (B, H, W, 3), got {rgb.dtype} {rgb.shape}")
    B = rgb.shape[0]
    u = lambda r: rng.uniform(r[0], r[1], B)  # noqa: E731
    gain, offset, gamma = u(params.gain), u(params.offset), u(params.gamma)
    blur, noise, quality = u(params.blur_sigma_px), u(params.noise_sigma), np.rint(u(params.jpeg_quality))
    use_jpeg = (rng.uniform(size=B) < params.jpeg_prob) & (quality < 100)
    out = np.empty_like(rgb)
    levels = np.arange(256, dtype=np.float32) / 255.0
    H, W = rgb.shape[1:3]
    # One block of sensor noise per call, read at a random offset per image (cheaper than B fresh draws).
    bank = rng.standard_normal(2 * H * W * 3, dtype=np.float32)
    for i in range(B):
        lut = np.power(np.clip(levels * gain[i] + offset[i] / 255.0, 0.0, 1.0), gamma[i]) * 255.0
        img8 = cv2.LUT(rgb[i], np.clip(np.rint(lut), 0, 255).astype(np.uint8))
        if blur[i] > 0.05:
            img8 = cv2.GaussianBlur(img8, (0, 0), float(blur[i]))
        if noise[i] > 0:
            o = int(rng.integers(0, H * W * 3))
            n = bank[o : o + H * W * 3].reshape(H, W, 3)
            img8 = np.clip(img8 + noise[i] * n + 0.5, 0, 255).astype(np.uint8)
        if use_jpeg[i]:
            ok, buf = cv2.imencode(".jpg", img8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality[i])])
            if not ok:
                raise RuntimeError("cv2.imencode failed")
            img8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
        out[i] = img8
    cols = {
        "aug_gain": gain, "aug_offset": offset, "aug_gamma": gamma, "aug_blur_px": blur, "aug_noise": noise,
        "aug_jpeg_quality": np.where(use_jpeg, quality, 100.0),
    }  # fmt: skip
    return out, cols
