"""FK and Jacobian: Warp vs pytorch-kinematics vs MuJoCo, finite differences, facts-file anchors."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from cfw_learn import FRAMES, Kinematics, load_kr10, matrix_to_axis_angle

N = 1000
POS_TOL, ROT_TOL, JAC_TOL = 1e-12, 1e-12, 1e-12  # float64, both backends (issue 37; measured ~2e-13: MJCF digits)
F32_TOL = 1e-4  # float32: all of positions, rotations, Jacobian entries
BODY_FRAMES = ["base_link", "link_1", "link_2", "link_3", "link_4", "link_5", "link_6"]
SITE_FRAMES = ["flange", "tool0", "ft_sensor", "tcp"]


def rot_err(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between two batches of rotations."""
    return np.linalg.norm(matrix_to_axis_angle(np.swapaxes(Ra, -1, -2) @ Rb), axis=-1)


@pytest.fixture(scope="module")
def model():
    return load_kr10("drill")


@pytest.fixture(scope="module")
def q(model):
    return model.random_q(N, rng=1234)


def mujoco_reference(model, q):
    """Frames (N, 11, 4, 4) and tcp Jacobian (N, 6, 6) from mj_kinematics + mj_jacSite."""
    m = mujoco.MjModel.from_xml_string(model.to_mjcf())
    d = mujoco.MjData(m)
    frames = np.zeros((len(q), len(FRAMES), 4, 4))
    frames[..., 3, 3] = 1.0
    jac = np.zeros((len(q), 6, 6))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    tcp = m.site("tcp").id
    for i, qi in enumerate(q):
        d.qpos[:] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        for k, name in enumerate(FRAMES):
            if name in BODY_FRAMES:
                b = m.body(name).id
                frames[i, k, :3, :3] = d.xmat[b].reshape(3, 3)
                frames[i, k, :3, 3] = d.xpos[b]
            else:
                s = m.site(name).id
                frames[i, k, :3, :3] = d.site_xmat[s].reshape(3, 3)
                frames[i, k, :3, 3] = d.site_xpos[s]
        mujoco.mj_jacSite(m, d, jp, jr, tcp)
        jac[i, :3], jac[i, 3:] = jp, jr
    return frames, jac


@pytest.fixture(scope="module")
def reference(model, q):
    return mujoco_reference(model, q)


def assert_frames_close(F, F_ref, pos_tol, rot_tol, what):
    np.testing.assert_allclose(F[..., :3, 3], F_ref[..., :3, 3], rtol=0, atol=pos_tol, err_msg=f"{what}: positions")
    err = rot_err(F[..., :3, :3].reshape(-1, 3, 3), F_ref[..., :3, :3].reshape(-1, 3, 3))
    assert err.max() <= rot_tol, f"{what}: max rotation error {err.max():.3e} rad > {rot_tol}"


def test_q0_matches_facts_file(kr10):
    F = Kinematics(kr10).fk(np.zeros(6)).numpy()
    np.testing.assert_allclose(F[FRAMES.index("flange"), :3, 3], [1.180, 0.0, 0.435], atol=1e-12)
    T_tool0 = F[FRAMES.index("tool0")]
    np.testing.assert_allclose(T_tool0[:3, 2], [1.0, 0.0, 0.0], atol=1e-6, err_msg="tool0 z = +x_base")
    np.testing.assert_allclose(T_tool0[:3, 0], [0.0, 0.0, -1.0], atol=1e-6, err_msg="tool0 x = -z_base")
    np.testing.assert_allclose(F[FRAMES.index("link_5"), :3, 3], [1.100, 0.0, 0.435], atol=1e-12, err_msg="wrist")


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_float64_matches_mujoco(model, q, reference, backend):
    F_ref, J_ref = reference
    F, J = (x.numpy() for x in Kinematics(model, backend=backend).fk_jacobian(q))
    assert_frames_close(F, F_ref, POS_TOL, ROT_TOL, f"{backend} vs MuJoCo")
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=JAC_TOL, err_msg=f"{backend} Jacobian vs mj_jacSite")


def test_torch_backend_keeps_float64_origins(model):
    """pytorch-kinematics builds origins from float32 rpy; the chain must carry the model's float64 transforms."""
    kin = Kinematics(model, backend="torch")
    F = kin.fk(np.zeros(6)).numpy()
    T = np.eye(4)
    for k, j in enumerate(model.joints):
        T = T @ j.T_parent_origin
        np.testing.assert_allclose(F[k + 1], T, rtol=0, atol=1e-15, err_msg=f"frame {FRAMES[k + 1]} at q = 0")


def test_warp_matches_torch(model, q):
    F_w, J_w = (x.numpy() for x in Kinematics(model, backend="warp").fk_jacobian(q))
    F_t, J_t = (x.numpy() for x in Kinematics(model, backend="torch").fk_jacobian(q))
    assert_frames_close(F_w, F_t, POS_TOL, ROT_TOL, "warp vs torch")
    np.testing.assert_allclose(J_w, J_t, rtol=0, atol=JAC_TOL, err_msg="warp vs torch Jacobian")


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_float32_within_1e4(model, q, reference, backend):
    F_ref, J_ref = reference
    F, J = Kinematics(model, dtype=torch.float32, backend=backend).fk_jacobian(q)
    assert F.dtype == torch.float32 and J.dtype == torch.float32
    assert_frames_close(F.double().numpy(), F_ref, F32_TOL, F32_TOL, f"{backend} float32")
    np.testing.assert_allclose(J.double().numpy(), J_ref, rtol=0, atol=F32_TOL, err_msg=f"{backend} float32 J")


def test_jacobian_equals_central_difference(model):
    """Linear rows: d p_tcp / dq; angular rows: vee(dR/dq_j R^T). Central difference, h = 1e-6 rad.

    Truncation error is O(h^2 * |d3 FK|) ~ 1e-12 and rounding O(eps / h) ~ 1e-10, so 1e-8 is a safe bar.
    """
    kin = Kinematics(model)
    q = model.random_q(200, rng=7)
    J = kin.jacobian(q).numpy()
    h = 1e-6
    J_fd = np.zeros_like(J)
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        Tp, Tm = kin.fk(q + dq).numpy()[:, -1], kin.fk(q - dq).numpy()[:, -1]
        J_fd[:, :3, j] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        dR = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h)
        W = dR @ np.swapaxes(Tp[:, :3, :3] + Tm[:, :3, :3], -1, -2) / 2  # dR R^T, skew-symmetric
        J_fd[:, 3:, j] = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-8, err_msg="Jacobian vs central difference of FK")


def test_same_kernels_on_every_device(model, device):
    """The one Warp kernel gives the same numbers on each available device (CUDA skipped without a GPU)."""
    q = model.random_q(256, rng=3)
    F_cpu, J_cpu = Kinematics(model, "cpu").fk_jacobian(q)
    F, J = Kinematics(model, device).fk_jacobian(torch.as_tensor(q, device=device.torch))
    assert F.device.type == device.torch.type
    np.testing.assert_allclose(F.cpu().numpy(), F_cpu.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(J.cpu().numpy(), J_cpu.numpy(), rtol=0, atol=1e-12)


def test_single_and_empty_batch(model):
    kin = Kinematics(model)
    q = model.random_q(3, rng=0)
    F, J = kin.fk_jacobian(q)
    F1, J1 = kin.fk_jacobian(q[1])
    assert F1.shape == (len(FRAMES), 4, 4) and J1.shape == (6, 6)
    np.testing.assert_array_equal(F1.numpy(), F[1].numpy())
    F0, J0 = kin.fk_jacobian(np.zeros((0, 6)))
    assert F0.shape == (0, len(FRAMES), 4, 4) and J0.shape == (0, 6, 6)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((4, 5)), r"q must have shape \(B, 6\)"),
        (np.zeros((2, 3, 6)), r"q must have shape \(B, 6\)"),
        (np.array([0.0, np.nan, 0, 0, 0, 0]), r"q must be finite"),
        (np.array([[0.0, 0, 0, 0, 0, np.inf]]), r"q must be finite"),
        ("abc", r"q must be a numeric array of shape \(B, 6\)"),
    ],
)
def test_bad_input_raises(model, bad, match):
    with pytest.raises(ValueError, match=match):
        Kinematics(model).fk(bad)


def test_out_of_limit_rejected_when_enforced(model):
    q = np.zeros(6)
    q[1] = 1.0  # A2 upper limit is 45 deg = 0.785 rad
    Kinematics(model).fk(q)  # not enforced: fine
    with pytest.raises(ValueError, match=r"q\[\(1,\)\] = 1.000000 rad is outside the joint_a2 range"):
        Kinematics(model, enforce_limits=True).fk(q)


def test_bad_constructor_arguments(model):
    with pytest.raises(ValueError, match="dtype"):
        Kinematics(model, dtype=torch.float16)
    with pytest.raises(ValueError, match="backend"):
        Kinematics(model, backend="jax")


def test_tensor_input_validated_on_its_device(model):
    kin = Kinematics(model, enforce_limits=True)
    q = torch.zeros(4, 6, dtype=torch.float64)
    q[2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"q must be finite; q\[\(2, 3\)\] = nan"):
        kin.fk(q)
    q[2, 3] = 0.0
    q[1, 1] = 1.0
    with pytest.raises(ValueError, match="outside the joint_a2 range"):
        kin.fk(q)
    with pytest.raises(ValueError, match=r"q must have shape \(B, 6\)"):
        kin.fk(torch.zeros(3, 7))


def test_launch_only_path_with_preallocated_outputs(model):
    kin = Kinematics(model)
    q = torch.as_tensor(model.random_q(64, rng=11))
    frames = torch.empty((64, len(FRAMES), 4, 4), dtype=torch.float64)
    jac = torch.empty((64, 6, 6), dtype=torch.float64)
    F, J = kin.fk_jacobian(q, validate=False, out=(frames, jac))
    assert F.data_ptr() == frames.data_ptr() and J.data_ptr() == jac.data_ptr()
    F_ref, J_ref = kin.fk_jacobian(q)
    np.testing.assert_array_equal(F.numpy(), F_ref.numpy())
    np.testing.assert_array_equal(J.numpy(), J_ref.numpy())
    with pytest.raises(ValueError, match="out must be"):
        kin.fk_jacobian(q, out=(frames[:3], jac))
