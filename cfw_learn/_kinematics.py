"""Batched forward kinematics and the 6×6 geometric Jacobian of the tool frame.

Two implementations of the same chain, built from the same :class:`~cfw_learn._model.RobotModel`:

* ``backend="warp"`` — a Warp kernel, one thread per configuration, on the CPU or a CUDA device;
* ``backend="torch"`` — pytorch-kinematics on the URDF generated from the model.

Results are torch tensors on the chosen device: ``T_base_frames`` ``(B, 11, 4, 4)`` in the order of
:data:`~cfw_learn._model.FRAMES` and ``J_base_tcp`` ``(B, 6, 6)`` with rows ``[v; ω]`` (base frame,
reference point = tcp origin), columns = joints.
"""

from functools import cache
from types import SimpleNamespace

import numpy as np
import torch

from ._device import Device, resolve_device, warp_module
from ._model import FRAMES, RobotModel, load_kr10

N_FRAMES = len(FRAMES)
_DTYPES = {torch.float32: "float32", torch.float64: "float64"}


@cache
def _fk_funcs(precision: str) -> SimpleNamespace:
    """The Warp functions of the one FK (cached per precision): used by the FK kernel here and fused kernels.

    Attributes of the namespace: ``scalar, vec3, mat33, mat44`` (types); ``joint_rotation(axis, angle)``;
    ``link_step(T_parent, origin, axis, q) -> T`` (one revolute joint: ``T_parent · origin · Rot(axis, q)``);
    ``jacobian_column(T_joint, axis, p_tcp) -> (v, z)`` (the joint's column of ``J_base_tcp``, rows ``[v; ω]``).
    """
    wp = warp_module()
    scalar = wp.float32 if precision == "float32" else wp.float64
    mat44 = wp.types.matrix(shape=(4, 4), dtype=scalar)
    mat33 = wp.types.matrix(shape=(3, 3), dtype=scalar)
    vec3 = wp.types.vector(length=3, dtype=scalar)
    one, zero = scalar(1.0), scalar(0.0)

    @wp.func
    def joint_rotation(axis: vec3, angle: scalar):
        # Rodrigues, homogeneous (4, 4): rotation about a unit axis through the origin.
        c = wp.cos(angle)
        s = wp.sin(angle)
        t = one - c
        x = axis[0]
        y = axis[1]
        z = axis[2]
        return mat44(
            t * x * x + c, t * x * y - s * z, t * x * z + s * y, zero,
            t * x * y + s * z, t * y * y + c, t * y * z - s * x, zero,
            t * x * z - s * y, t * y * z + s * x, t * z * z + c, zero,
            zero, zero, zero, one,
        )  # fmt: skip

    @wp.func
    def link_step(T: mat44, origin: mat44, axis: vec3, q: scalar):
        return T * origin * joint_rotation(axis, q)

    @wp.func
    def jacobian_column(Tj: mat44, a: vec3, p_tcp: vec3):
        z = vec3(
            Tj[0, 0] * a[0] + Tj[0, 1] * a[1] + Tj[0, 2] * a[2],
            Tj[1, 0] * a[0] + Tj[1, 1] * a[1] + Tj[1, 2] * a[2],
            Tj[2, 0] * a[0] + Tj[2, 1] * a[1] + Tj[2, 2] * a[2],
        )
        v = wp.cross(z, p_tcp - vec3(Tj[0, 3], Tj[1, 3], Tj[2, 3]))
        return v, z

    return SimpleNamespace(
        scalar=scalar, vec3=vec3, mat33=mat33, mat44=mat44, joint_rotation=joint_rotation, link_step=link_step,
        jacobian_column=jacobian_column,
    )  # fmt: skip


@cache
def _fk_kernel(precision: str):
    """Warp FK + Jacobian kernel specialized for ``float32`` or ``float64`` (cached per precision)."""
    wp = warp_module()
    f = _fk_funcs(precision)
    scalar, mat44, vec3 = f.scalar, f.mat44, f.vec3
    link_step, jacobian_column = f.link_step, f.jacobian_column

    def fk_jacobian(
        # Model:
        joint_origin: wp.array(dtype=mat44),
        joint_axis: wp.array(dtype=vec3),
        fixed_chain: wp.array(dtype=mat44),
        # Data in:
        q_in: wp.array2d(dtype=scalar),
        # Data out:
        frames_out: wp.array2d(dtype=mat44),
        jac_out: wp.array3d(dtype=scalar),
    ):
        b = wp.tid()
        T = wp.identity(n=4, dtype=scalar)
        frames_out[b, 0] = T
        for j in range(6):
            T = link_step(T, joint_origin[j], joint_axis[j], q_in[b, j])
            frames_out[b, j + 1] = T
        for k in range(4):
            T = T * fixed_chain[k]
            frames_out[b, 7 + k] = T
        p_tcp = vec3(T[0, 3], T[1, 3], T[2, 3])
        for j in range(6):
            v, z = jacobian_column(frames_out[b, j + 1], joint_axis[j], p_tcp)
            for r in range(3):
                jac_out[b, r, j] = v[r]
                jac_out[b, r + 3, j] = z[r]

    fk_jacobian.__name__ = f"fk_jacobian_{precision}"
    fk_jacobian.__qualname__ = fk_jacobian.__name__
    return wp.kernel(fk_jacobian, module="unique", enable_backward=False), mat44, vec3


class Kinematics:
    """Batched FK and tool-frame Jacobian of a :class:`RobotModel` on one device.

    Args:
        model: The robot; default :func:`load_kr10` without a tool.
        device: ``auto|cpu|cuda[:N]`` or a resolved :class:`Device` (see :func:`resolve_device`).
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        backend: ``"warp"`` or ``"torch"`` (pytorch-kinematics).
        enforce_limits: Reject joint vectors outside the model's limits.
    """

    def __init__(
        self,
        model: RobotModel | None = None,
        device: str | Device | None = "cpu",
        dtype: torch.dtype = torch.float64,
        backend: str = "warp",
        enforce_limits: bool = False,
    ):
        if dtype not in _DTYPES:
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if backend not in ("warp", "torch"):
            raise ValueError(f"backend must be 'warp' or 'torch', got {backend!r}")
        self.model = model or load_kr10()
        self.device = resolve_device(device)
        self.dtype = dtype
        self.backend = backend
        self.enforce_limits = enforce_limits
        if backend == "warp":
            self._init_warp()
        else:
            self._init_torch()

    # -- set-up ------------------------------------------------------------------------------------
    def _init_warp(self) -> None:
        wp = warp_module()
        self._kernel, mat44, vec3 = _fk_kernel(_DTYPES[self.dtype])
        np_dt = np.float32 if self.dtype == torch.float32 else np.float64
        origins = np.stack([j.T_parent_origin for j in self.model.joints]).astype(np_dt)
        axes = np.array([j.axis for j in self.model.joints], dtype=np_dt)
        dev = self.device.warp
        self._origin = wp.array(origins, dtype=mat44, device=dev)
        self._axis = wp.array(axes, dtype=vec3, device=dev)
        self._fixed = wp.array(self.model.fixed_chain().astype(np_dt), dtype=mat44, device=dev)
        self._mat44, self._vec3 = mat44, vec3

    def _init_torch(self) -> None:
        try:
            import pytorch_kinematics as pk
        except ImportError as e:
            raise ValueError(
                "backend='torch' needs pytorch-kinematics: pip install 'cfw-learn[torch-kinematics]' (or use 'warp')"
            ) from e

        from ._urdf import joint_origins

        default = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            chain = pk.build_serial_chain_from_urdf(self.model.to_urdf().encode(), "tcp")
        finally:
            torch.set_default_dtype(default)
        # pytorch-kinematics 0.10 builds each origin's rotation from float32 rpy (and the URDF has 12 digits):
        # write the model's float64 transforms into the chain's static offsets (link offsets are identity here).
        exact = joint_origins(self.model)
        offsets = chain._static_offsets.to(torch.float64).clone()
        for i, name in chain.idx_to_frame.items():
            if name in exact:
                offsets[i] = torch.as_tensor(exact[name])
        chain._static_offsets = offsets
        self._chain = chain.to(dtype=self.dtype, device=self.device.torch)

    # -- Warp building blocks for kernels that fuse the FK ----------------------------------------------
    @staticmethod
    def warp_funcs(precision: str) -> SimpleNamespace:
        """The Warp functions of the FK at ``"float32"``/``"float64"`` (``link_step``, ``jacobian_column``, types)."""
        if precision not in ("float32", "float64"):
            raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
        return _fk_funcs(precision)

    @property
    def warp_arrays(self) -> tuple:
        """``(joint_origin (6,) mat44, joint_axis (6,) vec3, fixed_chain (4,) mat44)`` on the device (warp backend)."""
        if self.backend != "warp":
            raise ValueError("warp_arrays needs backend='warp'")
        return self._origin, self._axis, self._fixed

    # -- API ---------------------------------------------------------------------------------------
    def _prepare(self, q, validate: bool) -> tuple[torch.Tensor, bool]:
        if validate:
            q = self.model.check_q(q, "q", self.enforce_limits)
        qt = torch.as_tensor(q, dtype=self.dtype, device=self.device.torch)
        single = qt.ndim == 1
        return (qt[None] if single else qt).contiguous(), single

    def fk_jacobian(
        self, q, validate: bool = True, out: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames and Jacobian for joint vectors ``q`` ``(B, 6)`` (or ``(6,)``).

        Args:
            q: Joint vectors (numpy, list or a torch tensor on any device).
            validate: Check shape/finiteness/limits first (one device sync for a tensor). ``False`` is the
                launch-only path for hot loops and CUDA-graph capture: the caller guarantees valid input.
            out: Preallocated ``(frames (B, 11, 4, 4), jac (B, 6, 6))`` on the device, in ``dtype``
                (Warp backend; avoids allocation, e.g. inside a captured graph).

        Returns:
            ``T_base_frames`` ``(B, 11, 4, 4)`` and ``J_base_tcp`` ``(B, 6, 6)`` (batch dim dropped for 1-D
            input).

        Raises:
            ValueError: ``q`` has the wrong shape, is not finite, or (with ``enforce_limits``) is out of range.
        """
        qt, single = self._prepare(q, validate)
        if self.backend == "warp":
            frames, jac = self._warp(qt, out)
        else:
            frames, jac = self._torch(qt)
        return (frames[0], jac[0]) if single else (frames, jac)

    def fk(self, q) -> torch.Tensor:
        """All frames ``T_base_frames`` ``(B, 11, 4, 4)``; see :meth:`fk_jacobian`."""
        return self.fk_jacobian(q)[0]

    def jacobian(self, q) -> torch.Tensor:
        """Geometric Jacobian ``J_base_tcp`` ``(B, 6, 6)``; see :meth:`fk_jacobian`."""
        return self.fk_jacobian(q)[1]

    def frame_index(self, name: str) -> int:
        """Index of a frame name in the ``frames`` axis."""
        if name not in FRAMES:
            raise ValueError(f"frame {name!r} is not one of {FRAMES}")
        return FRAMES.index(name)

    # -- backends ----------------------------------------------------------------------------------
    def _warp(self, q: torch.Tensor, out=None) -> tuple[torch.Tensor, torch.Tensor]:
        wp = warp_module()
        B = q.shape[0]
        if out is None:
            frames = torch.empty((B, N_FRAMES, 4, 4), dtype=self.dtype, device=self.device.torch)
            jac = torch.empty((B, 6, 6), dtype=self.dtype, device=self.device.torch)
        else:
            frames, jac = out
            if frames.shape != (B, N_FRAMES, 4, 4) or jac.shape != (B, 6, 6) or frames.dtype != self.dtype:
                raise ValueError(
                    f"out must be ((B, {N_FRAMES}, 4, 4), (B, 6, 6)) tensors of {self.dtype} with B = {B}, got "
                    f"{tuple(frames.shape)}, {tuple(jac.shape)} of {frames.dtype}"
                )
        if B == 0:
            return frames, jac
        wp.launch(
            self._kernel,
            dim=B,
            inputs=[self._origin, self._axis, self._fixed, wp.from_torch(q)],
            outputs=[wp.from_torch(frames, dtype=self._mat44), wp.from_torch(jac)],
            device=self.device.warp,
        )
        return frames, jac

    def _torch(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = q.shape[0]
        tf = self._chain.forward_kinematics(q, end_only=False)
        frames = torch.empty((B, N_FRAMES, 4, 4), dtype=self.dtype, device=self.device.torch)
        frames[:, 0] = torch.eye(4, dtype=self.dtype, device=self.device.torch)
        for i, name in enumerate(FRAMES[1:], start=1):
            frames[:, i] = tf[name].get_matrix()
        jac = self._chain.jacobian(q)
        return frames, jac
