"""F/T filters against scipy.signal: Butterworth (butter + lfilter, freqz) and PT1 (lfilter, closed form)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

import controllers as ctl


def test_streaming_lowpass_equals_butter_lfilter_sample_by_sample():
    rng = np.random.default_rng(0)
    x = 30.0 + 20.0 * rng.standard_normal((6, 4, 3000))  # 6 channels x 4 envs, 3 s at 1 kHz
    f = ctl.ButterworthLowpass()  # 3rd order, 90 Hz, 1 kHz (the defaults)
    y = np.stack([f.step(x[..., k]) for k in range(x.shape[-1])], -1)
    b, a = scipy.signal.butter(3, 90.0, fs=1000.0)
    ref = scipy.signal.lfilter(b, a, x, axis=-1)
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-9, err_msg="step() vs butter + lfilter")
    # block filtering continues the same state: chunks == one pass == per-sample
    f.reset()
    yb = np.concatenate([f.filter(x[..., :1234]), f.filter(x[..., 1234:2000]), f.filter(x[..., 2000:])], -1)
    np.testing.assert_allclose(yb, ref, rtol=0, atol=1e-9, err_msg="chunked filter() vs lfilter")
    f.reset()
    f.filter(x[..., :700])
    mixed = np.stack([f.step(x[..., k]) for k in range(700, 800)], -1)
    np.testing.assert_allclose(mixed, ref[..., 700:800], rtol=0, atol=1e-9, err_msg="filter() then step()")


@pytest.mark.parametrize("order, cutoff, fs", [(2, 50.0, 500.0), (5, 90.0, 2000.0), (3, 20.0, 250.0)])
def test_lowpass_is_configurable(order, cutoff, fs):
    x = np.random.default_rng(1).standard_normal(2000)
    f = ctl.ButterworthLowpass(cutoff, fs, order)
    b, a = scipy.signal.butter(order, cutoff, fs=fs)
    np.testing.assert_allclose(
        f.filter(x), scipy.signal.lfilter(b, a, x), rtol=0, atol=1e-9, err_msg=f"order {order}, {cutoff} Hz, fs {fs}"
    )


def test_lowpass_torch_matches_numpy():
    torch = pytest.importorskip("torch")
    x = np.random.default_rng(2).standard_normal((3, 500))
    y = ctl.ButterworthLowpass().filter(x)
    yt = ctl.ButterworthLowpass().filter(torch.as_tensor(x))
    np.testing.assert_allclose(yt.numpy(), y, rtol=0, atol=1e-12, err_msg="torch step path vs numpy sosfilt")


def test_300_hz_attenuation_is_the_theoretical_one():
    fs, f0 = 1000.0, 300.0
    t = np.arange(0, 2.0, 1 / fs)
    x = np.sin(2 * np.pi * f0 * t + 0.3)
    f = ctl.ButterworthLowpass()
    y = f.filter(x)
    steady = t > 0.5  # transients of the 90 Hz poles are gone after ~0.05 s
    X = np.stack([np.sin(2 * np.pi * f0 * t), np.cos(2 * np.pi * f0 * t)], 1)[steady]
    amp = np.hypot(*np.linalg.lstsq(X, y[steady], rcond=None)[0])
    _, h = scipy.signal.freqz(*scipy.signal.butter(3, 90.0, fs=fs), worN=[f0], fs=fs)
    np.testing.assert_allclose(amp, np.abs(h[0]), rtol=1e-9, err_msg="measured 300 Hz gain vs freqz")
    np.testing.assert_allclose(f.gain(f0), np.abs(h[0]), rtol=1e-12, err_msg="closed-form bilinear Butterworth gain")
    analog = 1 / np.sqrt(1 + (f0 / 90.0) ** 6)  # the analog prototype, for orientation: pre-warping makes it stronger
    assert amp < analog


def test_band_limited_noise_above_150_hz_is_cut_by_more_than_two_thirds():
    fs, n = 1000.0, 2**16
    rng = np.random.default_rng(3)
    spec = np.fft.rfft(rng.standard_normal(n))
    freqs = np.fft.rfftfreq(n, 1 / fs)
    spec[(freqs < 150.0) | (freqs > 480.0)] = 0.0  # sander-like noise band
    noise = 50.0 * np.fft.irfft(spec, n) / np.std(np.fft.irfft(spec, n))
    y = ctl.ButterworthLowpass().filter(noise)
    ratio = np.sqrt(np.mean(y[1000:] ** 2)) / np.sqrt(np.mean(noise[1000:] ** 2))
    assert ratio <= 1 / 3, f"filtered/raw RMS = {ratio:.4f}; the thesis reports ~3x reduction"
    # and the rejection agrees with the integral of |H|² over the band (Parseval)
    band = (freqs >= 150.0) & (freqs <= 480.0)
    expect = np.sqrt(
        np.sum(np.abs(spec[band]) ** 2 * ctl.butterworth_gain(freqs[band], 90.0, fs) ** 2)
        / np.sum(np.abs(spec[band]) ** 2)
    )
    np.testing.assert_allclose(ratio, expect, rtol=0.02, err_msg="RMS reduction vs Parseval estimate")


def test_reset_to_steady_state_has_no_transient():
    f = ctl.ButterworthLowpass()
    w = np.array([1.0, -2.0, 29.4, 0.1, 0.2, 0.0])  # a tool weight on six channels
    f.reset(w)
    y = f.filter(np.repeat(w[:, None], 200, 1))
    np.testing.assert_allclose(y, np.repeat(w[:, None], 200, 1), rtol=1e-12, atol=1e-12, err_msg="steady-state start")


def test_pt1_against_lfilter_and_closed_form():
    T1, dt = 0.02, 0.004
    p = ctl.PT1(T1, dt)
    a = np.exp(-dt / T1)
    x = np.random.default_rng(4).standard_normal((2, 400))
    y = np.stack([p.step(x[:, k]) for k in range(400)], -1)
    np.testing.assert_allclose(
        y, scipy.signal.lfilter([1 - a], [1, -a], x, axis=-1), rtol=0, atol=1e-12, err_msg="PT1 vs lfilter"
    )
    q = ctl.PT1(T1, dt)
    step = q.filter(np.ones(100))
    k = np.arange(100)
    np.testing.assert_allclose(step, 1 - np.exp(-(k + 1) * dt / T1), rtol=1e-12, err_msg="step-invariant PT1")
    # exact ZOH discretization of 1/(T1 s + 1), one sample ahead
    nd, dd, _ = scipy.signal.cont2discrete(([1.0], [T1, 1.0]), dt, "zoh")
    np.testing.assert_allclose(np.squeeze(nd)[-1], 1 - a, rtol=1e-12, err_msg="ZOH numerator")
    np.testing.assert_allclose(dd[-1], -a, rtol=1e-12, err_msg="ZOH pole")
    r = ctl.PT1.from_cutoff(10.0, 1e-3)
    np.testing.assert_allclose(r.time_constant, 1 / (2 * np.pi * 10.0), rtol=1e-12, err_msg="T1 from cut-off")


@pytest.mark.parametrize(
    "kwargs, match",
    [({"cutoff": 600.0}, "cutoff"), ({"fs": 0.0}, "fs"), ({"order": 0}, "order"), ({"order": 2.5}, "order")],
)
def test_lowpass_rejects_bad_configs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ctl.ButterworthLowpass(**kwargs)


def test_state_shape_mismatch_and_pt1_errors():
    f = ctl.ButterworthLowpass()
    f.step(np.zeros(3))
    with pytest.raises(ValueError, match="batch shape"):
        f.step(np.zeros(4))
    with pytest.raises(ValueError, match="time_constant"):
        ctl.PT1(0.0, 0.004)
    with pytest.raises(ValueError, match="dt"):
        ctl.PT1(0.1, -1.0)
