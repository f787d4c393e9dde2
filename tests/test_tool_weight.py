"""Tool-weight model Eq 6.1: parameter recovery from noisy synthetic data, residual at the noise level,
physical gravity wrenches (scipy Rotation as the reference), and the streaming compensator."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import controllers as ctl

NOISE = 0.5  # N


def _angles(n: int, seed: int):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.3, 1.3, n), rng.uniform(-1.3, 1.3, n), rng


@pytest.mark.parametrize(
    "phi",
    [
        [5.0, 25.0, 1.05, 0.4, 0.95, -0.3],
        [-3.0, 29.4, 1.0, 1.2, 1.1, 0.25],
        [2.0, 18.0, 0.9, -2.0, 1.0, 0.6],
    ],
)
def test_fit_recovers_eq_6_1_parameters_within_2_percent(phi):
    a, b, rng = _angles(2000, seed=7)
    truth = ctl.canonical_phi(phi)
    y = ctl.tool_weight_model(phi, a, b) + NOISE * rng.standard_normal(a.size)
    m = ctl.fit_tool_weight(a, b, y)
    np.testing.assert_allclose(m.phi[0], truth, rtol=0.02, err_msg="Eq 6.1 parameters (canonical form)")
    assert abs(m.rms[0] / NOISE - 1) < 0.05, f"residual RMS {m.rms[0]:.3f} N is not the noise level {NOISE} N"
    assert m.raw_rms[0] > 10 * m.rms[0], "the uncompensated reading is far above the residual"


def test_canonical_form_is_the_same_function_and_idempotent():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(200, 6)) * [3, 20, 1.5, 4, 1.5, 4]
    c = ctl.canonical_phi(phi)
    a, b = rng.uniform(-3, 3, (2, 200))
    np.testing.assert_allclose(
        ctl.tool_weight_model(c, a, b), ctl.tool_weight_model(phi, a, b), rtol=1e-10, atol=1e-10, err_msg="same F_0"
    )
    np.testing.assert_allclose(ctl.canonical_phi(c), c, rtol=0, atol=1e-12, err_msg="idempotent")
    assert np.all(c[:, 1] >= 0) and np.all(c[:, 2] >= 0) and np.all(c[:, 4] >= 0)


def test_gravity_wrench_matches_rotated_gravity():
    a, b, rng = _angles(50, seed=1)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    R = Rotation.from_euler("ZYX", np.stack([yaw, b, a], 1)).as_matrix()  # R = Rz(yaw) Ry(pitch) Rx(roll)
    com = np.array([0.01, -0.02, 0.12])
    F_ref = np.einsum("nji,j->ni", R, [0.0, 0.0, -3.0 * 9.81])  # Rᵀ g m
    W = ctl.gravity_wrench(3.0, com, a, b)
    np.testing.assert_allclose(W[:, :3], F_ref, rtol=1e-12, atol=1e-12, err_msg="force part")
    np.testing.assert_allclose(W[:, 3:], np.cross(com, F_ref), rtol=1e-12, atol=1e-12, err_msg="torque part")
    roll, pitch = ctl.roll_pitch_from_matrix(R)
    np.testing.assert_allclose(roll, a, atol=1e-12, err_msg="roll")
    np.testing.assert_allclose(pitch, b, atol=1e-12, err_msg="pitch")


def test_physical_tool_weight_is_compensated_to_the_noise_level():
    a, b, rng = _angles(1500, seed=2)
    com, bias = np.array([0.01, -0.02, 0.12]), np.array([1.0, 2.0, -3.0, 0.1, 0.2, 0.3])
    noise = NOISE * rng.standard_normal((a.size, 6))
    W = ctl.gravity_wrench(3.0, com, a, b, bias=bias) + noise
    model = ctl.fit_tool_weight(a, b, W)
    assert model.channels == ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
    # forces: each channel of a point-mass tool is exactly of the form of Eq 6.1
    np.testing.assert_allclose(model.rms[:3], NOISE, rtol=0.05, err_msg="force residual RMS = noise")
    assert np.all(model.raw_rms[:3] > 10 * NOISE)
    # fresh poses through the streaming compensator, from rotation matrices
    a2, b2, rng2 = _angles(500, seed=3)
    R = Rotation.from_euler("ZYX", np.stack([rng2.uniform(-3, 3, 500), b2, a2], 1)).as_matrix()
    raw = ctl.gravity_wrench(3.0, com, a2, b2, bias=bias)
    comp = ctl.ToolWeightCompensator(model)
    out = np.stack([comp.from_rotation(raw[k], R[k]) for k in range(500)])
    err = np.sqrt(np.mean(out[:, :3] ** 2, 0))
    assert np.all(err < 0.1 * NOISE), f"compensated force RMS {err} on noise-free poses (fit noise {NOISE} N)"
    assert np.all(np.sqrt(np.mean(raw[:, :3] ** 2, 0)) > 5.0)
    np.testing.assert_allclose(comp(raw, a2, b2), np.stack(out), rtol=1e-10, atol=1e-10, err_msg="batched == streaming")


def test_compensator_with_lowpass_and_errors():
    a, b, rng = _angles(200, seed=4)
    m = ctl.fit_tool_weight(a, b, ctl.gravity_wrench(3.0, [0, 0, 0.1], a, b)[:, :3])
    comp = ctl.ToolWeightCompensator(m, lowpass=ctl.ButterworthLowpass())
    comp.lowpass.reset(ctl.gravity_wrench(3.0, [0, 0, 0.1], 0.2, 0.1)[:3])
    y = comp(ctl.gravity_wrench(3.0, [0, 0, 0.1], 0.2, 0.1)[:3], 0.2, 0.1)
    np.testing.assert_allclose(y, 0.0, atol=1e-6, err_msg="a static pose compensates to zero")
    with pytest.raises(ValueError, match="wrench"):
        comp(np.zeros(6), 0.0, 0.0)
    with pytest.raises(ValueError, match="at least 12"):
        ctl.fit_tool_weight(a[:5], b[:5], np.zeros(5))
    with pytest.raises(ValueError, match="phi"):
        ctl.tool_weight_model(np.zeros(5), 0.0, 0.0)
    with pytest.raises(ValueError, match="mass"):
        ctl.gravity_wrench(-1.0, [0, 0, 0], 0.0, 0.0)
