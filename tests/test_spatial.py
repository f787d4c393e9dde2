"""SE(3)/SO(3) helpers and the pose error of Eq 3.13-3.15, against scipy's Rotation as the reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cfw_learn import (
    axis_angle_to_matrix,
    eigh,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_pose7,
    matrix_to_quat,
    matrix_to_rpy,
    mm,
    mv,
    pose7_to_matrix,
    pose_error,
    quat_to_matrix,
    rpy_to_matrix,
)

RNG = np.random.default_rng(42)


def random_rotations(n):
    return Rotation.random(n, random_state=1).as_matrix()


def test_rpy_matches_scipy_extrinsic_xyz():
    rpy = RNG.uniform(-np.pi, np.pi, (500, 3))
    rpy[:, 1] /= 2  # pitch in (-pi/2, pi/2): the unique branch
    R_ref = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic xyz == Rz Ry Rx
    np.testing.assert_allclose(rpy_to_matrix(rpy), R_ref, atol=1e-14)
    np.testing.assert_allclose(matrix_to_rpy(R_ref), rpy, atol=1e-12)


def test_rpy_gimbal_lock_roundtrip():
    rpy = np.array([[0.3, np.pi / 2, -0.2], [0.0, -np.pi / 2, 1.0]])
    R = rpy_to_matrix(rpy)
    np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(R)), R, atol=1e-12)


def test_quaternion_roundtrip_and_scipy_order():
    R = random_rotations(1000)
    q = matrix_to_quat(R)
    q_ref = Rotation.from_matrix(R).as_quat()  # xyzw
    q_ref *= np.sign(q_ref[:, 3:4])
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)


def test_axis_angle_matches_scipy_rotvec():
    R = random_rotations(1000)
    np.testing.assert_allclose(matrix_to_axis_angle(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-10)
    v = Rotation.random(100, random_state=2).as_rotvec()
    np.testing.assert_allclose(axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_matrix(np.zeros(3)), np.eye(3), atol=0)


def test_transform_inverse_and_pose7():
    R = random_rotations(50)
    p = RNG.normal(size=(50, 3))
    T = make_transform(R, p)
    np.testing.assert_allclose(invert_transform(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(pose7_to_matrix(matrix_to_pose7(T)), T, atol=1e-12)


def test_torch_in_torch_out():
    R = torch.as_tensor(random_rotations(4))
    assert isinstance(matrix_to_quat(R), torch.Tensor)
    assert isinstance(matrix_to_quat(R.numpy()), np.ndarray)


def test_pose_error_zero_for_equal_poses():
    T = make_transform(random_rotations(100), RNG.normal(size=(100, 3)))
    np.testing.assert_array_equal(pose_error(T, T), np.zeros((100, 6)))


def test_pose_error_equals_applied_axis_angle():
    """T_t = T_e · [R(ω̂Θ), d]: ΔX = [d; ω̂Θ] in the current frame for Θ in (0, π − 1e-3)."""
    n = 1000
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = RNG.uniform(1e-6, np.pi - 1e-3, n)
    theta[:3] = [1e-6, np.pi - 1e-3, np.pi / 2]
    rotvec = axis * theta[:, None]
    d = RNG.normal(scale=0.1, size=(n, 3))
    T_e = make_transform(random_rotations(n), RNG.normal(size=(n, 3)))
    T_t = T_e @ make_transform(Rotation.from_rotvec(rotvec).as_matrix(), d)
    dX = pose_error(T_e, T_t)
    np.testing.assert_allclose(dX[:, :3], d, atol=1e-12, err_msg="Δp")
    np.testing.assert_allclose(dX[:, 3:], rotvec, atol=1e-9, err_msg="Δr = ω̂Θ")
    # base-frame variant: the same vector rotated by R_e
    dXb = pose_error(T_e, T_t, frame="base")
    np.testing.assert_allclose(dXb[:, 3:], np.einsum("nij,nj->ni", T_e[:, :3, :3], rotvec), atol=1e-9)


@pytest.mark.parametrize("theta", [0.0, 1e-9, np.pi - 1e-9, np.pi])
def test_pose_error_finite_at_singular_angles(theta):
    axes = np.eye(3).tolist() + [[1 / np.sqrt(3)] * 3]
    R = Rotation.from_rotvec(np.array(axes) * theta).as_matrix()
    T_e = np.broadcast_to(np.eye(4), (len(axes), 4, 4))
    dX = pose_error(T_e, make_transform(R, np.zeros(3)))
    assert np.isfinite(dX).all(), f"non-finite pose error at Θ={theta}"
    np.testing.assert_allclose(np.linalg.norm(dX[:, 3:], axis=1), theta, atol=1e-7, err_msg="|Δr| = Θ")
    # the axis is ±the applied axis (sign is ambiguous only at exactly π)
    if theta > 0:
        cos = np.abs(np.sum(dX[:, 3:] / theta * np.array(axes), axis=1))
        np.testing.assert_allclose(cos, 1.0, atol=1e-6)


@pytest.mark.parametrize(
    ("fn", "arg", "match"),
    [
        (rpy_to_matrix, np.zeros(4), r"rpy must have shape \(\.\.\., 3\)"),
        (quat_to_matrix, np.zeros(4), "zero quaternion"),
        (matrix_to_quat, np.zeros((3, 4)), r"R must have shape \(\.\.\., 3, 3\)"),
        (invert_transform, np.eye(3), r"T must have shape \(\.\.\., 4, 4\)"),
    ],
)
def test_bad_shapes_raise(fn, arg, match):
    with pytest.raises(ValueError, match=match):
        fn(arg)


def test_pose_error_bad_frame():
    with pytest.raises(ValueError, match="frame"):
        pose_error(np.eye(4), np.eye(4), frame="tool")


def test_eigh_chunked_matches_numpy():
    """Chunked eigh/eigvalsh (any chunk, any leading shape) equals numpy's per-matrix LAPACK result to 1e-10."""
    a = RNG.normal(size=(2, 25, 4, 4))
    A = torch.as_tensor(a @ np.swapaxes(a, -1, -2))
    w_ref, v_ref = np.linalg.eigh(A.numpy())
    for chunk in (0, 7, 50, 1000):
        w, V = eigh(A, chunk=chunk)
        assert w.shape == (2, 25, 4) and V.shape == (2, 25, 4, 4)
        np.testing.assert_allclose(w.numpy(), w_ref, atol=1e-10)
        np.testing.assert_allclose((V @ torch.diag_embed(w) @ V.mT).numpy(), A.numpy(), atol=1e-10)
        np.testing.assert_allclose(np.abs(np.sum(V.numpy() * v_ref, -2)), 1.0, atol=1e-8)  # same vectors up to sign
        np.testing.assert_allclose(eigh(A, eigenvectors=False, chunk=chunk).numpy(), w_ref, atol=1e-10)
    with pytest.raises(ValueError, match="chunk"):
        eigh(A, chunk=-1)


def test_eigvalsh_large_batch_on_device(device):
    """65 536 3×3 matrices in one call: on CUDA this is above cuSOLVER's batched limit and must still work."""
    a = RNG.normal(size=(65536, 3, 3))
    A = a @ np.swapaxes(a, -1, -2)
    w = eigh(torch.as_tensor(A, device=device.torch), eigenvectors=False)
    np.testing.assert_allclose(w.cpu().numpy(), np.linalg.eigvalsh(A), rtol=1e-9, atol=1e-9)


def test_small_products_match_numpy_on_device(device):
    """mv/mm (elementwise on CUDA, matmul on CPU) equal numpy's matmul to 1e-12 for 3×3, 6×6 and 4×3 shapes."""
    for m, k, n in ((3, 3, 3), (6, 6, 6), (4, 3, 2)):
        a, b, x = RNG.normal(size=(500, m, k)), RNG.normal(size=(500, k, n)), RNG.normal(size=(500, k))
        A, B, X = (torch.as_tensor(v, device=device.torch) for v in (a, b, x))
        np.testing.assert_allclose(mm(A, B).cpu().numpy(), a @ b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mv(A, X).cpu().numpy(), (a @ x[..., None])[..., 0], rtol=0, atol=1e-12)
    v = torch.as_tensor(RNG.normal(size=(7, 3)), device=device.torch)
    w = torch.as_tensor(RNG.normal(size=3), device=device.torch)
    np.testing.assert_allclose(mv(v, w).cpu().numpy(), v.cpu().numpy() @ w.cpu().numpy(), rtol=0, atol=1e-12)
