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


# ---------------------------------------------------------------------- DevicePreprocess (torch) vs OpenCV
# The reference is the OpenCV path itself (preprocess_image, what training saw). DevicePreprocess reproduces
# OpenCV's integer and float arithmetic, so wherever OpenCV computes in integers or in a fixed float order
# (crop, convertScaleAbs, both resize modes, grey conversion, the uint8 Gaussian) the normalized output is equal bit
# for bit. The local contrast normalization sums a float32 Gaussian window, which OpenCV vectorizes in its own
# order; rounding its result to 8 bits may then land one level apart on values within float rounding of a .5 tie:
# at most 1 level, on at most 1e-3 of the values.
DEVICE_CASES = [
    # (frame H, W, PreprocessParams kwargs) — resize mode in the comment
    (480, 640, {"roi": (0.1, 0.0, 0.9, 1.0)}),  # area, 3.75 × 4 (the RealSense frame)
    (480, 640, {"roi": (0.0, 0.0, 1.0, 1.0), "contrast": 1.3, "brightness": -10.0, "blur_sigma_px": 1.5}),
    (256, 256, {}),  # area fast path, 2 × 2
    (256, 128, {}),  # area fast path, 2 × 1 (OpenCV's generic integer path, not its 2 × 2 kernel)
    (1024, 768, {}),  # area fast path, 8 × 6
    (384, 512, {"blur_sigma_px": 3.5}),  # area fast path, 3 × 4
    (333, 517, {"roi": (0.23, 0.11, 0.87, 0.95), "contrast": 0.7, "brightness": 3.3}),  # area, odd sizes
    (84, 128, {"roi": (0.1, 0.0, 0.9, 1.0)}),  # linear upscaling (the simulator's render)
    (97, 131, {"contrast": 1.2, "blur_sigma_px": 0.7}),  # linear, odd sizes
    (200, 100, {"input_size": 64}),  # linear: one side shrinks, one grows
]
LCN_CASES = [
    (480, 640, {"roi": (0.1, 0.0, 0.9, 1.0), "lcn_sigma_px": 8.0, "blur_sigma_px": 3.5}),
    (84, 128, {"roi": (0.1, 0.0, 0.9, 1.0), "lcn_sigma_px": 3.0, "contrast": 1.3, "brightness": -10.0}),
]


def _frames(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Three frames: uniform noise, a ramp with noise, and flat patches with soft edges (LCN's hard case)."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    ramp = np.clip(np.linspace(0, 255, w)[None, :, None] + rng.normal(0, 20, (h, w, 3)), 0, 255)
    patches = scipy.ndimage.gaussian_filter(rng.uniform(0, 255, (h // 8 + 1, w // 8 + 1, 3)), (1, 1, 0))
    patches = np.repeat(np.repeat(patches, 8, 0), 8, 1)[:h, :w]
    return np.stack([noise, ramp.astype(np.uint8), patches.astype(np.uint8)])


def _run_device(frames: np.ndarray, p: PreprocessParams, device) -> np.ndarray:
    import torch

    from knife_net import DevicePreprocess

    m = DevicePreprocess(p, *frames.shape[1:3]).to(device.torch)
    out = m(torch.from_numpy(frames).to(device.torch))
    assert out.dtype == torch.float32 and tuple(out.shape) == (len(frames), 3, p.input_size, p.input_size)
    return out.cpu().numpy()


@pytest.mark.parametrize("h, w, kw", DEVICE_CASES)
def test_device_preprocess_equals_opencv_bit_for_bit(device, h, w, kw):
    p = PreprocessParams(**kw)
    frames = _frames(h, w)
    ref = np.stack([preprocess_image(f, p) for f in frames])
    np.testing.assert_array_equal(_run_device(frames, p, device), ref, err_msg=f"{h}x{w} {kw}")


def _levels(x: np.ndarray) -> np.ndarray:
    mean = np.array([0.485, 0.456, 0.406])[:, None, None]
    std = np.array([0.229, 0.224, 0.225])[:, None, None]
    return np.rint((x * std + mean) * 255.0).astype(np.int64)


@pytest.mark.parametrize("h, w, kw", LCN_CASES)
def test_device_preprocess_lcn_within_one_level(device, h, w, kw):
    p = PreprocessParams(**kw)
    frames = _frames(h, w, seed=1)
    ref = _levels(np.stack([preprocess_image(f, p) for f in frames]))
    d = np.abs(_levels(_run_device(frames, p, device)) - ref)
    assert d.max() <= 1, f"{h}x{w} {kw}: {d.max()} levels apart"
    assert (d > 0).mean() <= 1e-3, f"{h}x{w} {kw}: {(d > 0).mean():.2e} of the values differ"


def test_device_preprocess_rejects_bad_frames():
    import torch

    from knife_net import DevicePreprocess

    m = DevicePreprocess(PreprocessParams(input_size=32), 48, 64)
    for bad, match in [
        (torch.zeros((1, 48, 64, 3)), "float32"),
        (torch.zeros((1, 48, 60, 3), dtype=torch.uint8), r"\(1, 48, 60, 3\)"),
        (torch.zeros((48, 64, 3), dtype=torch.uint8), r"\(48, 64, 3\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            m(bad)
    with pytest.raises(ValueError, match="height=0"):
        DevicePreprocess(PreprocessParams(), 0, 64)
