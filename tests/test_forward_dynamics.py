"""Forward dynamics kernel vs MuJoCo (mj_forward, gravity off, same virtual model in an MJCF).

Error measure: per state the norm-wise relative error ``‖q̈ − q̈_ref‖ / ‖q̈_ref‖``. The reference is MuJoCo in
float64 on the *same* (for float32: float32-rounded) inputs, with ``qfrc_applied = Jᵀ F`` from
``mj_jacSite`` at the tcp, so ``qacc = D⁻¹ (Jᵀ F − C q̇)`` includes the Coriolis/centrifugal terms.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from cfw_learn import load_kr10
from cfw_learn._mjcf import to_mjcf
from controllers import DEFAULT_LINK_MASS, ForwardDynamics, forward_dynamics, virtual_model

N_STATES = 10_000
N_SINGULAR = 2_000  # of which within 1e-3 rad of the wrist singularity A5 = 0
TOL_F64 = 1e-9  # float64 kernel (the issue's 1e-5 with margin; measured ~1e-10)
TOL_MIXED = 1e-5  # float32 tensors, float64 compute: the issue's bar
U32 = 2.0**-24  # float32 unit roundoff
K_COND = 10.0  # pure float32: ‖Δq̈‖/‖q̈‖ <= K_COND · cond(D) · u (backward-stable solve; measured k <= 1.5)
EE_MASS, EE_INERTIA = 4.0, np.array([[0.05, 0.004, 0.0], [0.004, 0.04, -0.003], [0.0, -0.003, 0.03]])


@pytest.fixture(scope="module")
def vmodel():
    return virtual_model(load_kr10("drill"), ee_mass=EE_MASS, ee_inertia=EE_INERTIA)


def mujoco_model(model):
    return mujoco.MjModel.from_xml_string(to_mjcf(model, gravity=False, actuators=False, armature=(0.0,) * 6))


def mujoco_fd(model, q, qd, F):
    """qacc, full mass matrix and qfrc_bias from MuJoCo for each state."""
    m = mujoco_model(model)
    d = mujoco.MjData(m)
    tcp = m.site("tcp").id
    jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
    qacc, M, bias = np.zeros((len(q), 6)), np.zeros((len(q), 6, 6)), np.zeros((len(q), 6))
    for i in range(len(q)):
        d.qpos[:], d.qvel[:] = q[i], qd[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, tcp)
        d.qfrc_applied[:] = jp.T @ F[i, :3] + jr.T @ F[i, 3:]
        mujoco.mj_forward(m, d)
        qacc[i], bias[i] = d.qacc, d.qfrc_bias
        mujoco.mj_fullM(m, d, M[i])
    return qacc, M, bias


@pytest.fixture(scope="module")
def states(vmodel):
    rng = np.random.default_rng(2024)
    q = vmodel.random_q(N_STATES, rng)
    q[:N_SINGULAR, 4] = rng.uniform(-1e-3, 1e-3, N_SINGULAR)
    qd = rng.uniform(-2.0, 2.0, (N_STATES, 6))
    F = rng.uniform(-1.0, 1.0, (N_STATES, 6)) * np.r_[50.0, 50.0, 50.0, 5.0, 5.0, 5.0]
    return q, qd, F


@pytest.fixture(scope="module")
def reference(vmodel, states):
    return mujoco_fd(vmodel, *states)


def rel_err(a, b):
    return np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)


def test_mjcf_is_the_same_model(vmodel):
    m = mujoco_model(vmodel)
    np.testing.assert_allclose(m.body("tool").mass[0], EE_MASS, rtol=1e-12, err_msg="end-effector mass")
    links = [m.body(f"link_{i}").mass[0] for i in range(1, 7)]
    np.testing.assert_allclose(links, DEFAULT_LINK_MASS, rtol=1e-12, err_msg="small link masses")


def test_float64_matches_mujoco(vmodel, states, reference):
    q, qd, F = states
    qacc, M, bias = reference
    fd = ForwardDynamics(vmodel, "cpu", torch.float64)
    qdd, D, Cqd = (t.numpy() for t in fd.terms(q, qd, F))
    err = rel_err(qdd, qacc)
    np.testing.assert_array_less(err, TOL_F64, err_msg=f"float64 q̈ vs MuJoCo: max {err.max():.2e}")
    np.testing.assert_array_less(
        err[:N_SINGULAR], TOL_F64, err_msg="float64 q̈ within 1e-3 rad of the wrist singularity"
    )
    np.testing.assert_allclose(D, M, rtol=0, atol=1e-12 * np.abs(M).max(), err_msg="mass matrix D(q) vs mj_fullM")
    np.testing.assert_allclose(Cqd, bias, rtol=0, atol=1e-12 * np.abs(bias).max(), err_msg="C(q, q̇) q̇ vs qfrc_bias")


def test_float32_meets_issue_bar(vmodel, states):
    """float32 tensors in and out, the default float64 arithmetic inside: within 1e-5 of MuJoCo everywhere."""
    q, qd, F = (a.astype(np.float32) for a in states)
    ref = mujoco_fd(vmodel, *(a.astype(np.float64) for a in (q, qd, F)))[0]
    fd = ForwardDynamics(vmodel, "cpu", torch.float32)
    assert fd.compute_dtype == torch.float64
    qdd = fd(torch.from_numpy(q), torch.from_numpy(qd), torch.from_numpy(F))
    assert qdd.dtype == torch.float32
    err = rel_err(qdd.double().numpy(), ref)
    np.testing.assert_array_less(err, TOL_MIXED, err_msg=f"float32 I/O + float64 compute: max {err.max():.2e}")


def test_float32_kernel_error_is_bounded_by_conditioning(vmodel, states):
    """Pure float32 (opt-in) cannot reach 1e-5 on ill-conditioned D (cond up to ~1e6 near singular poses)."""
    q, qd, F = (a.astype(np.float32) for a in states)
    ref, M, _ = mujoco_fd(vmodel, *(a.astype(np.float64) for a in (q, qd, F)))
    fd = ForwardDynamics(vmodel, "cpu", torch.float32, compute_dtype=torch.float32)
    err = rel_err(fd(torch.from_numpy(q), torch.from_numpy(qd), torch.from_numpy(F)).double().numpy(), ref)
    bound = K_COND * np.linalg.cond(M) * U32
    np.testing.assert_array_less(err, bound, err_msg="float32 error exceeds K·cond(D)·u")
    assert np.median(err) < TOL_MIXED, f"median float32 error {np.median(err):.2e}"
    well = np.linalg.cond(M) < 100
    assert err[well].max() < TOL_MIXED if well.any() else True


def test_per_world_end_effector_matches_its_own_mjcf():
    base = load_kr10("sander")
    vm = virtual_model(base)
    rng = np.random.default_rng(5)
    ees = [(2.0, np.diag([0.02, 0.03, 0.04])), (7.5, np.diag([0.1, 0.1, 0.1])), (0.5, np.diag([0.004, 0.005, 0.006]))]
    q, qd = vm.random_q(3 * 50, rng), rng.uniform(-1, 1, (150, 6))
    F = rng.uniform(-20, 20, (150, 6))
    mass = np.repeat([e[0] for e in ees], 50)
    inertia = np.repeat(np.stack([e[1] for e in ees]), 50, axis=0)
    qdd = ForwardDynamics(vm, "cpu")(q, qd, F, ee_mass=mass, ee_inertia=inertia).numpy()
    for k, (m, inert) in enumerate(ees):
        s = slice(50 * k, 50 * (k + 1))
        ref = mujoco_fd(virtual_model(base, m, inert), q[s], qd[s], F[s])[0]
        err = rel_err(qdd[s], ref)
        np.testing.assert_array_less(err, TOL_F64, err_msg=f"per-world end effector {k} (m = {m} kg)")


@pytest.mark.parametrize(
    "q",
    [
        [0.3, -1.2, 1.5, 0.7, 0.0, -0.4],  # wrist: A4 ∥ A6
        [0.0, -1.0, -np.arctan2(0.035, 0.515), 0.2, 0.8, 0.1],  # elbow stretched
        [0.0, -np.pi / 2, np.pi / 2, 0.0, 0.0, 0.0],  # wrist + wrist centre near the A1 axis
    ],
)
def test_mass_matrix_positive_definite_at_singularities(q):
    vm = virtual_model(load_kr10("drill"))
    fd = ForwardDynamics(vm, "cpu")
    qdd, D, _ = fd.terms(np.array(q), np.ones(6), np.r_[10.0, -5.0, 3.0, 1.0, 0.5, -0.2])
    ev = torch.linalg.eigvalsh(D)
    assert float(ev.min()) > 0.5 * 1e-5, f"D not positive definite: eigenvalues {ev.tolist()}"
    assert bool(torch.isfinite(qdd).all())
    ref = mujoco_fd(vm, np.array([q]), np.ones((1, 6)), np.array([[10.0, -5.0, 3.0, 1.0, 0.5, -0.2]]))[0]
    np.testing.assert_allclose(qdd.numpy()[None], ref, rtol=1e-8, atol=0, err_msg="q̈ at an exact singularity")


def test_device(device, vmodel, states, reference):
    """The kernel on each available device (cuda skipped without a GPU) against MuJoCo, at the CPU float64 bar.

    Not bit-for-bit against the CPU build: nvcc contracts to FMA, and the H100 result differs from the CPU one
    by up to 2e-11 relative (measured 2026-12-21), well inside TOL_F64.
    """
    q, qd, F = (a[:512] for a in states)
    t = [torch.tensor(a, device=device.torch) for a in (q, qd, F)]
    out = ForwardDynamics(vmodel, device)(*t)
    assert out.device == device.torch and out.dtype == torch.float64
    err = rel_err(out.cpu().numpy(), reference[0][:512])
    np.testing.assert_array_less(err, TOL_F64, err_msg=f"{device} q̈ vs MuJoCo: max {err.max():.2e}")


def test_unbatched_and_one_shot(vmodel, states):
    q, qd, F = (a[7] for a in states)
    a = forward_dynamics(vmodel, q, qd, F)
    b = ForwardDynamics(vmodel)(q[None], qd[None], F[None])[0]
    assert a.shape == (6,)
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=0, err_msg="unbatched == batched")


@pytest.mark.parametrize(
    ("arg", "value", "match"),
    [
        ("q", np.full((2, 6), np.nan), "q must be finite"),
        ("qd", np.array([[0, 0, np.inf, 0, 0, 0]] * 2), "qd must be finite"),
        ("wrench", np.zeros((2, 5)), r"wrench must have shape \(2, 6\)"),
        ("q", np.zeros((2, 7)), r"q must have shape"),
    ],
)
def test_bad_input_raises(vmodel, arg, value, match):
    args = {"q": np.zeros((2, 6)), "qd": np.zeros((2, 6)), "wrench": np.zeros((2, 6))}
    args[arg] = value
    with pytest.raises(ValueError, match=match):
        ForwardDynamics(vmodel)(**args)


def test_bad_end_effector_raises(vmodel):
    fd = ForwardDynamics(vmodel)
    with pytest.raises(ValueError, match="ee_mass must be > 0"):
        fd(np.zeros((1, 6)), np.zeros((1, 6)), np.zeros((1, 6)), ee_mass=-1.0)
    with pytest.raises(ValueError, match="ee_inertia must be symmetric positive definite"):
        virtual_model(load_kr10(), ee_inertia=[[1, 2, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match="link_mass must be finite and > 0"):
        virtual_model(load_kr10(), link_mass=0.0)
