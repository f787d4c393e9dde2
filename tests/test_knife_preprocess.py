"""knife_net preprocessing (crop → brightness/contrast → resize → local contrast normalization → low-pass).

References (NumPy/SciPy): the crop is array slicing of the ROI fractions, brightness/contrast is
``clip(round(a·x + b))``, an integer-factor area resize is the block mean, the low-pass is
``scipy.ndimage.gaussian_filter`` (mirror border = OpenCV's BORDER_REFLECT_101, truncated at 3 σ like OpenCV's
uint8 kernels), the local contrast normalization is its formula over ``scipy.ndimage.gaussian_filter`` (4 σ, like
OpenCV's float kernels). OpenCV works in fixed point, so uint8 outputs may differ from the float references by
one level (``atol = 1``).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import scipy.ndimage

from knife_net import PreprocessParams, preprocess_image, preprocess_uint8


@pytest.fixture
def img() -> np.ndarray:
    rng = np.random.default_rng(0)
    smooth = scipy.ndimage.gaussian_filter(rng.uniform(0, 255, (120, 160, 3)), (3, 3, 0))  # some structure
    return np.clip(smooth * 3 - 255, 0, 255).astype(np.uint8)


def _reference(img: np.ndarray, roi, size: int, contrast: float, brightness: float, sigma: float) -> np.ndarray:
    h, w = img.shape[:2]
    x0, y0, x1, y1 = round(roi[0] * w), round(roi[1] * h), round(roi[2] * w), round(roi[3] * h)
    crop = img[y0:y1, x0:x1].astype(np.float64)
    crop = np.clip(np.rint(contrast * crop + brightness), 0, 255)
    fy, fx = crop.shape[0] // size, crop.shape[1] // size
    assert fy * size == crop.shape[0] and fx * size == crop.shape[1], "choose an ROI that is an integer multiple"
    small = np.rint(crop.reshape(size, fy, size, fx, 3).mean(axis=(1, 3)))
    if sigma > 0:
        small = np.rint(scipy.ndimage.gaussian_filter(small, (sigma, sigma, 0), mode="mirror", truncate=3.0))
    return small


@pytest.mark.parametrize("sigma", [0.0, 0.8, 1.5])
def test_pipeline_matches_reference(img, sigma):
    roi = (0.1, 0.1, 0.9, 0.9)  # 128 x 96 px of the 160 x 120 image → a 32 px input is 4 x 3 blocks
    p = PreprocessParams(roi=roi, input_size=32, contrast=1.3, brightness=-20.0, blur_sigma_px=sigma)
    out = preprocess_uint8(img, p)
    ref = _reference(img, roi, 32, 1.3, -20.0, sigma)
    assert out.shape == (32, 32, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(np.int64) - ref).max() <= 1
    # the normalized float path is the same uint8 image, ImageNet-normalized, CHW
    x = preprocess_image(img, p)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(x, ((out / 255.0 - mean) / std).transpose(2, 0, 1), atol=1e-5)


def test_low_pass_removes_detail_and_keeps_mean(img):
    sharp = preprocess_uint8(img, PreprocessParams(input_size=64)).astype(np.float64)
    soft = preprocess_uint8(img, PreprocessParams(input_size=64, blur_sigma_px=2.0)).astype(np.float64)
    assert abs(soft.mean() - sharp.mean()) < 1.0  # a normalized kernel keeps the mean (up to the borders)
    assert np.abs(np.diff(soft, axis=1)).mean() < 0.5 * np.abs(np.diff(sharp, axis=1)).mean()


@pytest.mark.parametrize("bad", [-0.5, float("nan"), 17.0])
def test_bad_blur_named(bad):
    with pytest.raises(ValueError, match="blur_sigma_px"):
        PreprocessParams(blur_sigma_px=bad).validate()


def _lcn_reference(small: np.ndarray, sigma: float) -> np.ndarray:
    """``128 + 48 (Y - m) / (s + 4)`` with SciPy's Gaussian (mirror border, 4 σ like OpenCV's float kernels).

    ``Y`` is OpenCV's fixed-point BT.601 luma (checked against the float formula to one level): one level of
    ``Y`` in a flat region, where ``s`` is small, is up to 12 output levels, more than the test's tolerance.
    """
    y = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float64)
    assert np.abs(y - small.astype(np.float64) @ [0.299, 0.587, 0.114]).max() <= 1
    m = scipy.ndimage.gaussian_filter(y, sigma, mode="mirror", truncate=4.0)
    s = np.sqrt(scipy.ndimage.gaussian_filter((y - m) ** 2, sigma, mode="mirror", truncate=4.0))
    return np.clip(np.rint(128 + 48 * (y - m) / (s + 4)), 0, 255)


@pytest.mark.parametrize("sigma", [2.0, 6.0])
def test_local_contrast_normalization_matches_reference(img, sigma):
    p = PreprocessParams(input_size=64, lcn_sigma_px=sigma)
    out = preprocess_uint8(img, p)
    ref = _lcn_reference(preprocess_uint8(img, PreprocessParams(input_size=64)), sigma)
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 0] == out[..., 2]).all(), "grey in all three channels"
    assert np.abs(out[..., 0].astype(np.int64) - ref).max() <= 1


def test_lcn_then_low_pass_blurs_each_channel_alike(img):
    """LCN + low-pass blurs the one grey channel: bit-identical to blurring its three copies (the 3-channel form)."""
    lcn = preprocess_uint8(img, PreprocessParams(input_size=64, lcn_sigma_px=4.0))
    both = preprocess_uint8(img, PreprocessParams(input_size=64, lcn_sigma_px=4.0, blur_sigma_px=1.5))
    ref = cv2.GaussianBlur(lcn, (0, 0), 1.5, borderType=cv2.BORDER_REFLECT_101)
    assert both.shape == ref.shape == (64, 64, 3) and both.dtype == np.uint8
    assert np.array_equal(both, ref) and not np.array_equal(both, lcn)


def _blade(gain: np.ndarray, tint=(1.0, 1.0, 1.0)) -> np.ndarray:
    """A grey blade with a 12 px grid of dark dots on a darker background, times a per-pixel ``gain`` and a tint."""
    yy, xx = np.mgrid[0:96, 0:128]
    scene = np.where((xx > 8) & (xx < 120) & (yy > 8) & (yy < 88), 0.75, 0.3)
    scene = np.where(((xx % 12 - 6) ** 2 + (yy % 12 - 6) ** 2 < 9) & (scene > 0.5), 0.1, scene)
    rgb = scene[..., None] * gain[..., None] * np.asarray(tint)[None, None]
    return np.clip(np.rint(255 * rgb), 0, 255).astype(np.uint8)


def test_local_contrast_normalization_divides_out_lighting():
    """Dim, tinted light falling off across the blade barely moves the normalized input; the plain one moves a lot."""
    x = np.linspace(0.0, 1.0, 128)[None, :].repeat(96, 0)
    lit = _blade(np.ones((96, 128)))
    dim = _blade(0.75 - 0.45 * x, tint=(1.25, 1.0, 0.7))  # gain 0.75 → 0.30 across, warm tint
    p0, p1 = PreprocessParams(input_size=64), PreprocessParams(input_size=64, lcn_sigma_px=4.0)
    plain = np.abs(preprocess_uint8(lit, p0).astype(float) - preprocess_uint8(dim, p0)).mean()
    eq_lit, eq_dim = preprocess_uint8(lit, p1).astype(float), preprocess_uint8(dim, p1).astype(float)
    assert np.abs(eq_lit - eq_dim).mean() < 0.1 * plain
    assert eq_lit.std() > 20, "the dots and the blade's edge stay"


@pytest.mark.parametrize(("bad", "size"), [(-1.0, 64), (float("nan"), 64), (16.5, 64), (33.0, 128)])
def test_bad_lcn_named(bad, size):
    with pytest.raises(ValueError, match="lcn_sigma_px"):
        PreprocessParams(input_size=size, lcn_sigma_px=bad).validate()
