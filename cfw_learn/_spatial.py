"""SE(3)/SO(3) helpers: homogeneous transforms, RPY, quaternions, axis-angle and the pose error.

All functions are batched over leading dimensions and accept ``torch.Tensor`` or ``numpy.ndarray``;
numpy in gives numpy out (float64). Quaternions are ``[qx, qy, qz, qw]`` (the thesis' Eq 4.9 order
``[x y z qx qy qz qw]`` for poses). RPY follows URDF: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = [
    "as_tensor",
    "make_transform",
    "invert_transform",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "quat_to_matrix",
    "matrix_to_quat",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose7_to_matrix",
    "matrix_to_pose7",
    "pose_error",
    "eigh",
    "mm",
    "mv",
]

# cuSOLVER's batched symmetric eigensolver (cusolverDnXsyevBatched, which torch uses for small matrices) fails with
# CUSOLVER_STATUS_INTERNAL_ERROR / INVALID_VALUE above an undocumented batch size of about 32k (seen on an H100 at
# 65 536 3×3 matrices; mujocolab/mjlab#732 reports the same limit), so CUDA batches go through it in chunks.
EIGH_CHUNK = 16384


def eigh(A: torch.Tensor, *, eigenvectors: bool = True, chunk: int | None = None):
    """``torch.linalg.eigh`` (or ``eigvalsh`` when ``eigenvectors=False``) of a ``(..., n, n)`` batch, chunked.

    ``chunk`` matrices per call (default ``EIGH_CHUNK`` on CUDA, one call elsewhere); the result is that of one call.
    """
    fn = torch.linalg.eigh if eigenvectors else torch.linalg.eigvalsh
    if chunk is None:
        chunk = EIGH_CHUNK if A.device.type == "cuda" else 0
    if chunk < 0:
        raise ValueError(f"chunk must be >= 0 matrices (0: one call), got {chunk}")
    flat = A.reshape(-1, *A.shape[-2:])
    if chunk == 0 or flat.shape[0] <= chunk:
        return fn(A)
    parts = [fn(c) for c in flat.split(chunk)]
    if not eigenvectors:
        return torch.cat(parts).reshape(A.shape[:-1])
    return (torch.cat([p[0] for p in parts]).reshape(A.shape[:-1]), torch.cat([p[1] for p in parts]).reshape(A.shape))


def mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Batched small matrix-vector product ``A (..., m, n) @ x (..., n) → (..., m)``.

    On CUDA a broadcast multiply and sum: cuBLAS runs a million 3×3 or 6×6 products as batched GEMM/GEMV kernels
    at ~60–370 µs each, which made up 56 % of the analytic env step at 2²⁰ worlds on an H200. On the CPU the
    matmul is the faster one (5× at 65 536 worlds).
    """
    if A.is_cuda:
        return (A * x[..., None, :]).sum(-1)
    return (A @ x[..., None])[..., 0]


def mm(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Batched small matrix product ``A (..., m, k) @ B (..., k, n)`` (elementwise on CUDA, see :func:`mv`)."""
    if A.is_cuda:
        return (A[..., :, :, None] * B[..., None, :, :]).sum(-2)
    return A @ B


_SMALL = 1e-6  # |sin(theta/2)| below which the axis-angle series expansion is used


def as_tensor(x, name: str = "x", dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """Convert array-likes to a floating tensor, rejecting non-numeric input with a named error."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.from_numpy(np.array(x, dtype=np.float64))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}: {e}") from None
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype or t.dtype, device=device or t.device)
    return t


def _numpy_io(fn):
    """Accept numpy/lists as well as tensors; return numpy when no input was a tensor."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        any_tensor = any(isinstance(a, torch.Tensor) for a in args)
        out = fn(*args, **kwargs)
        if any_tensor:
            return out
        if isinstance(out, tuple):
            return tuple(o.detach().cpu().numpy() for o in out)
        return out.detach().cpu().numpy()

    return wrapper


def _check_last(t: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if t.ndim < len(shape) or tuple(t.shape[t.ndim - len(shape) :]) != shape:
        want = "(..., " + ", ".join(map(str, shape)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


@_numpy_io
def make_transform(R, p) -> torch.Tensor:
    """Homogeneous transform ``(..., 4, 4)`` from rotation ``(..., 3, 3)`` and translation ``(..., 3)``.

    Example:
        >>> import numpy as np
        >>> T = make_transform(np.eye(3), [0.1, 0.2, 0.3])
        >>> T.shape, T[:3, 3].tolist(), T[3].tolist()
        ((4, 4), [0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0])
        >>> make_transform(np.eye(3)[None].repeat(5, 0), np.zeros(3)).shape  # the batch broadcasts
        (5, 4, 4)
    """
    R, p = as_tensor(R, "R"), as_tensor(p, "p")
    _check_last(R, (3, 3), "R")
    _check_last(p, (3,), "p")
    p = p.to(R.dtype)
    batch = torch.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


@_numpy_io
def invert_transform(T) -> torch.Tensor:
    """Inverse of a rigid transform ``(..., 4, 4)`` using ``R^T`` (no general matrix inverse).

    Example:
        >>> import numpy as np
        >>> T = make_transform(rpy_to_matrix([0.1, -0.4, 2.0]), [0.5, 0.0, -0.2])
        >>> bool(np.allclose(invert_transform(T) @ T, np.eye(4)))
        True
    """
    T = as_tensor(T, "T")
    _check_last(T, (4, 4), "T")
    Rt = T[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -mv(Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


@_numpy_io
def rpy_to_matrix(rpy) -> torch.Tensor:
    """Rotation ``(..., 3, 3)`` from URDF roll-pitch-yaw ``(..., 3)``: ``Rz(y) Ry(p) Rx(r)``.

    Example:
        >>> import numpy as np
        >>> R = rpy_to_matrix([0.0, 0.0, np.pi / 2])  # yaw 90°: x turns into y
        >>> np.round(R @ [1.0, 0.0, 0.0], 12).tolist()
        [0.0, 1.0, 0.0]
        >>> np.round(matrix_to_rpy(rpy_to_matrix([0.3, -0.2, 1.1])), 12).tolist()
        [0.3, -0.2, 1.1]
    """
    rpy = as_tensor(rpy, "rpy")
    _check_last(rpy, (3,), "rpy")
    cr, cp, cy = torch.cos(rpy).unbind(-1)
    sr, sp, sy = torch.sin(rpy).unbind(-1)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


@_numpy_io
def matrix_to_rpy(R) -> torch.Tensor:
    """URDF roll-pitch-yaw ``(..., 3)`` of a rotation; at pitch = ±90° the roll is set to 0."""
    R = as_tensor(R, "R")
    _check_last(R, (3, 3), "R")
    sp = (-R[..., 2, 0]).clamp(-1.0, 1.0)
    pitch = torch.asin(sp)
    cp = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    gimbal = cp < 1e-9
    roll = torch.where(gimbal, torch.zeros_like(sp), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = torch.where(gimbal, torch.atan2(-R[..., 0, 1], R[..., 1, 1]), torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    return torch.stack([roll, pitch, yaw], -1)


@_numpy_io
def quat_to_matrix(q, *, check: bool = True) -> torch.Tensor:
    """Rotation ``(..., 3, 3)`` from quaternion ``[qx, qy, qz, qw]`` (normalized first).

    ``check=False`` skips the zero-quaternion test, which reads the tensor back to the host: for unit quaternions
    that a simulator keeps on the GPU, inside a stepping loop.
    """
    q = as_tensor(q, "q")
    _check_last(q, (4,), "q")
    n = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if check and bool((n < 1e-12).any()):
        raise ValueError("q contains a zero quaternion; expected unit quaternions [qx, qy, qz, qw]")
    x, y, z, w = (q / n).unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _matrix_to_quat_t(R: torch.Tensor) -> torch.Tensor:
    """Shepperd's method, branch-free: pick the best-conditioned of four candidates. Returns xyzw, w >= 0."""
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    d = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cand = torch.stack(
        [
            torch.stack([m21 - m12, m02 - m20, m10 - m01, d[..., 0]], -1),  # from w
            torch.stack([d[..., 1], m01 + m10, m02 + m20, m21 - m12], -1),  # from x
            torch.stack([m01 + m10, d[..., 2], m12 + m21, m02 - m20], -1),  # from y
            torch.stack([m02 + m20, m12 + m21, d[..., 3], m10 - m01], -1),  # from z
        ],
        -2,
    )
    k = d.argmax(-1)
    best = torch.gather(cand, -2, k[..., None, None].expand(*k.shape, 1, 4))[..., 0, :]
    scale = 0.5 / torch.sqrt(torch.gather(d, -1, k[..., None]).clamp_min(1e-300))
    q = best * scale
    return torch.where(q[..., 3:4] < 0, -q, q)


@_numpy_io
def matrix_to_quat(R) -> torch.Tensor:
    """Unit quaternion ``[qx, qy, qz, qw]`` with ``qw >= 0`` of a rotation ``(..., 3, 3)``."""
    R = as_tensor(R, "R")
    _check_last(R, (3, 3), "R")
    return _matrix_to_quat_t(R)


@_numpy_io
def axis_angle_to_matrix(rotvec) -> torch.Tensor:
    """Rodrigues: rotation ``(..., 3, 3)`` from a rotation vector ``ω̂·Θ`` ``(..., 3)``."""
    v = as_tensor(rotvec, "rotvec")
    _check_last(v, (3,), "rotvec")
    half = 0.5 * torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    small = half < _SMALL
    # sin(half)/ (2 half) with its series near 0
    s = torch.where(small, 0.5 - half**2 / 12.0, torch.sin(half) / (2 * half.clamp_min(1e-300)))
    q = torch.cat([v * s, torch.cos(half)], -1)
    return quat_to_matrix(q)


def _quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    v, w = q[..., :3], q[..., 3:4]
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(n, w)
    w_safe = torch.where(n < _SMALL, w, torch.ones_like(w))
    series = 2.0 / w_safe - 2.0 * n**2 / (3.0 * w_safe**3)
    scale = torch.where(n < _SMALL, series, angle / n.clamp_min(1e-300))
    return v * scale


@_numpy_io
def matrix_to_axis_angle(R) -> torch.Tensor:
    """Rotation vector ``ω̂·Θ`` with ``Θ ∈ [0, π]`` of a rotation ``(..., 3, 3)``; finite at 0 and π."""
    R = as_tensor(R, "R")
    _check_last(R, (3, 3), "R")
    return _quat_to_rotvec(_matrix_to_quat_t(R))


@_numpy_io
def pose7_to_matrix(pose) -> torch.Tensor:
    """Transform ``(..., 4, 4)`` from a pose ``[x, y, z, qx, qy, qz, qw]`` (Eq 4.9)."""
    pose = as_tensor(pose, "pose")
    _check_last(pose, (7,), "pose")
    return make_transform(quat_to_matrix(pose[..., 3:]), pose[..., :3])


@_numpy_io
def matrix_to_pose7(T) -> torch.Tensor:
    """Pose ``[x, y, z, qx, qy, qz, qw]`` (Eq 4.9) of a transform ``(..., 4, 4)``."""
    T = as_tensor(T, "T")
    _check_last(T, (4, 4), "T")
    return torch.cat([T[..., :3, 3], _matrix_to_quat_t(T[..., :3, :3])], -1)


@_numpy_io
def pose_error(T_base_e, T_base_t, frame: str = "e") -> torch.Tensor:
    """Pose error ``ΔX = [Δp; Δr]`` ``(..., 6)`` from the current pose ``T_e`` to the target ``T_t``.

    Thesis Eq 3.13–3.15: ``ΔT = T_e⁻¹ T_t``, ``Δr = ω̂·Θ`` of ``ΔR``. The rotation vector is taken
    through the quaternion of ``ΔR`` (Shepperd), so it stays finite and exact at ``Θ = 0`` (where Eq 3.15
    divides by ``sin Θ = 0``) and at ``Θ = π``.

    Args:
        T_base_e: Current pose ``(..., 4, 4)``.
        T_base_t: Target pose ``(..., 4, 4)``.
        frame: ``"e"`` expresses ``ΔX`` in the current frame (the thesis' ``ΔT``); ``"base"`` rotates
            both parts into the base frame (``R_e Δp``, ``R_e Δr``).

    Returns:
        ``(..., 6)`` with ``[Δp (m); Δr (rad)]``.
    """
    Te, Tt = as_tensor(T_base_e, "T_base_e"), as_tensor(T_base_t, "T_base_t")
    _check_last(Te, (4, 4), "T_base_e")
    _check_last(Tt, (4, 4), "T_base_t")
    if frame not in ("e", "base"):
        raise ValueError(f"frame must be 'e' or 'base', got {frame!r}")
    Tt = Tt.to(Te.dtype)
    Re = Te[..., :3, :3]
    Ret = Re.transpose(-1, -2)
    dR = mm(Ret, Tt[..., :3, :3])
    dp = mv(Ret, Tt[..., :3, 3] - Te[..., :3, 3])
    dr = _quat_to_rotvec(_matrix_to_quat_t(dR))
    if frame == "base":
        dp = mv(Re, dp)
        dr = mv(Re, dr)
    return torch.cat([dp, dr], -1)
