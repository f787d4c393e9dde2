"""The robot's volume: capsules in the world, the sweep sub-step bound, and conservative rasterization.

**Capsules.** The KR10's seven link capsules (``model.capsules``), the F/T sensor as a capsule
(``tool0`` → ``ft_sensor``, radius ``ft.radius``), and the tool's capsule (``ft_sensor`` frame) if any.

**Conservative rasterization.** A voxel is reserved iff its *cube* intersects the capsule (radius +
:data:`~safety_gpu._geometry.RASTER_EPS`). Every point of the capsule lies in some voxel cube, and that
cube then intersects the capsule, so no point is missed. The half-diagonal pad (centre within
``r + s·√3/2``) is the cheap outer test; the exact cube test removes the shell voxels whose cube does not
touch the capsule (see docs/SAFETY.md).

**Gap-free sweep.** Between trajectory samples ``q_k → q_{k+1}`` the motion is the joint-space line
``q(τ) = q_k + τ Δq``. A robot point ``x`` moves with ``|dx/dτ| = |Σ_j Δq_j a_j × (x − o_j)| ≤
Σ_j R_j |Δq_j| =: L``, where ``R_j`` bounds the distance of any capsule point behind joint ``j`` from
that joint's axis (:attr:`RobotVolume.lever_arms`, from the chain offsets by the triangle inequality, so
it holds in every configuration). With ``m`` equal sub-steps every intermediate pose is within ``L/(2m)``
of the nearest sub-sample, so each sub-sample's capsules are inflated by ``δ = L/(2m)``, with
``m = max(1, ⌈L / (2·tol)⌉)`` so that ``δ ≤ tol``.
"""

import logging
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
import warp as wp

from cfw_learn import FRAMES, LINKS, Device, Kinematics, RobotModel, resolve_device, warp_module

from ._camera import finite_scalar
from ._geometry import RASTER_EPS, WorldCapsules, cube_hits_capsule
from ._grid import VoxelGrid

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles
log = logging.getLogger(__name__)

_FRAME_TOOL0 = FRAMES.index("tool0")
_FRAME_FT = FRAMES.index("ft_sensor")


def _frame_offsets(model: RobotModel) -> np.ndarray:
    """``off[i]`` = distance between the origins of frame ``i−1`` and frame ``i`` (fixed by the model)."""
    off = np.zeros(len(FRAMES))
    for i, j in enumerate(model.joints, start=1):
        off[i] = np.linalg.norm(j.origin_xyz)
    off[7] = np.linalg.norm(model.T_link6_flange[:3, 3])
    off[8] = np.linalg.norm(model.T_flange_tool0[:3, 3])
    off[9] = model.ft.thickness
    off[10] = np.linalg.norm(model.tool.tcp_xyz)
    return off


class RobotVolume:
    """The robot's capsules on one device.

    Args:
        model: The robot (link capsules, F/T sensor, tool).
        device: ``cpu`` / ``cuda[:N]`` / a :class:`~cfw_learn.Device`.

    Attributes:
        names: Capsule names ``(K,)``: the links, ``"ft_sensor"``, then ``"tool"`` if the tool has a capsule.
        frame_index: Frame (index into :data:`~cfw_learn.FRAMES`) of each capsule ``(K,)``.
        p0: Segment starts in their frames ``(K, 3)``.
        p1: Segment ends ``(K, 3)``.
        radius: Radii ``(K,)`` (m).
        lever_arms: ``R_j`` ``(6,)`` (m): no capsule point behind joint ``j`` is farther from its axis.
    """

    def __init__(self, model: RobotModel, device: str | Device = "cpu"):
        if not isinstance(model, RobotModel):
            raise ValueError(f"model must be a RobotModel, got {type(model).__name__}")
        self.model = model
        self.device = resolve_device(device)
        warp_module()  # Warp is initialized (quietly) at first use, never at import
        names, frames, p0, p1, rad = [], [], [], [], []
        for link in LINKS:
            c = model.capsules[link]
            names.append(link), frames.append(FRAMES.index(link)), p0.append(c.p0), p1.append(c.p1)
            rad.append(c.radius)
        names.append("ft_sensor"), frames.append(_FRAME_TOOL0), p0.append((0.0, 0.0, 0.0))
        p1.append((0.0, 0.0, model.ft.thickness)), rad.append(model.ft.radius)
        if model.tool.capsule is not None:
            c = model.tool.capsule
            names.append("tool"), frames.append(_FRAME_FT), p0.append(c.p0), p1.append(c.p1), rad.append(c.radius)
        self.names = tuple(names)
        self.frame_index = np.array(frames, dtype=np.int32)
        self.p0 = np.array(p0, dtype=np.float64)
        self.p1 = np.array(p1, dtype=np.float64)
        self.radius = np.array(rad, dtype=np.float64)
        self.lever_arms = self._lever_arms()
        d = self.device.warp
        self._frame_wp = wp.array(self.frame_index, dtype=wp.int32, device=d)
        self._p0_wp = wp.array(self.p0.astype(np.float32), dtype=wp.vec3, device=d)
        self._p1_wp = wp.array(self.p1.astype(np.float32), dtype=wp.vec3, device=d)
        self._r_wp = wp.array(self.radius.astype(np.float32), dtype=float, device=d)
        self.kin = Kinematics(model, self.device, dtype=torch.float64)
        self.kin32 = Kinematics(model, self.device, dtype=torch.float32)

    @property
    def n_caps(self) -> int:
        """Number of capsules ``K``."""
        return len(self.names)

    def _lever_arms(self) -> np.ndarray:
        off = _frame_offsets(self.model)
        reach = np.maximum(np.linalg.norm(self.p0, axis=1), np.linalg.norm(self.p1, axis=1)) + self.radius
        R = np.zeros(self.model.dof)
        for j in range(1, self.model.dof + 1):  # joint j rotates frame j (its axis passes through its origin)
            behind = self.frame_index >= j
            chain = np.array([off[j + 1 : f + 1].sum() for f in self.frame_index[behind]])
            R[j - 1] = float((chain + reach[behind]).max())
        return R

    def substeps(self, dq: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """Sub-step counts ``m`` and inflations ``δ = L/(2m)`` for joint steps ``dq`` ``(S, 6)``.

        ``L = Σ_j R_j |Δq_j|`` bounds how far any robot point moves over the step; ``m = max(1, ⌈L/(2 tol)⌉)``.

        Raises:
            ValueError: Non-finite ``dq`` or ``tol`` outside ``(0, 1]`` m.
        """
        if not 0.0 < finite_scalar(tol, "tol", "a sweep tolerance in (0, 1] m") <= 1.0:
            raise ValueError(f"tol = {tol!r}: expected a sweep tolerance in (0, 1] m")
        dq = np.atleast_2d(np.asarray(dq, dtype=np.float64))
        if not np.isfinite(dq).all():
            raise ValueError("dq must be finite")
        L = np.abs(dq) @ self.lever_arms
        m = np.maximum(1, np.ceil(L / (2.0 * tol) - 1e-12)).astype(np.int64)
        return m, L / (2.0 * m)

    # -- placing capsules ----------------------------------------------------------------------------
    def empty_world_capsules(self, rows: int) -> WorldCapsules:
        """Preallocated :class:`WorldCapsules` for ``rows`` configurations (for graph-captured cycles)."""
        d, n = self.device.warp, rows * self.n_caps
        return WorldCapsules(
            wp.zeros(n, dtype=wp.vec3, device=d),
            wp.zeros(n, dtype=wp.vec3, device=d),
            wp.zeros(n, dtype=float, device=d),
            wp.zeros(rows, dtype=wp.vec3, device=d),
            wp.zeros(rows, dtype=wp.vec3, device=d),
            rows,
            self.n_caps,
            self.names,
        )

    def world_capsules(self, frames, out: WorldCapsules | None = None, pad: float = 0.0) -> WorldCapsules:
        """Capsules of ``B`` configurations in the world from their frames.

        Args:
            frames: ``T_base_frames`` ``(B, 11, 4, 4)`` (torch, numpy, or ``wp.array2d(dtype=mat44)``).
            out: Preallocated result with ``rows == B`` (no allocation: capturable).
            pad: Added to every radius (m).

        Returns:
            The :class:`WorldCapsules` (``out`` when given).
        """
        d = self.device.warp
        if isinstance(frames, wp.array):
            F = frames
        else:
            t = frames if isinstance(frames, torch.Tensor) else torch.as_tensor(np.asarray(frames))
            if t.ndim != 4 or t.shape[1:] != (len(FRAMES), 4, 4):
                raise ValueError(f"frames must have shape (B, {len(FRAMES)}, 4, 4), got {tuple(t.shape)}")
            t = t.to(device=self.device.torch, dtype=torch.float32).contiguous()
            F = wp.from_torch(t, dtype=wp.mat44)
        B = F.shape[0]
        if out is None:
            out = self.empty_world_capsules(B)
        elif out.rows != B or out.n_caps != self.n_caps:
            raise ValueError(f"out has {out.rows}x{out.n_caps} capsules, frames need {B}x{self.n_caps}")
        wp.launch(
            _place_kernel,
            dim=(B, self.n_caps),
            inputs=[self._frame_wp, self._p0_wp, self._p1_wp, self._r_wp, F, float(pad)],
            outputs=[out.a, out.b, out.r],
            device=d,
        )
        wp.launch(_aabb_kernel, dim=B, inputs=[out.a, out.b, out.r, self.n_caps], outputs=[out.lo, out.hi], device=d)
        return out

    def world_capsules_q(self, q, pad: float = 0.0) -> WorldCapsules:
        """Capsules of joint vectors ``q`` ``(B, 6)`` (FK in float64, placement in float32)."""
        frames = self.kin.fk(np.atleast_2d(self.model.check_q(q, "q")))
        return self.world_capsules(frames, pad=pad)


@wp.kernel
def _place_kernel(
    # Model:
    frame_index: wp.array(dtype=wp.int32),
    p0: wp.array(dtype=wp.vec3),
    p1: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    # Data in:
    frames_in: wp.array2d(dtype=wp.mat44),
    pad: float,
    # Data out:
    a_out: wp.array(dtype=wp.vec3),
    b_out: wp.array(dtype=wp.vec3),
    r_out: wp.array(dtype=float),
):
    row, k = wp.tid()
    T = frames_in[row, frame_index[k]]
    i = row * frame_index.shape[0] + k
    a_out[i] = wp.transform_point(T, p0[k])
    b_out[i] = wp.transform_point(T, p1[k])
    r_out[i] = radius[k] + pad


@wp.kernel
def _aabb_kernel(
    # Data in:
    a_in: wp.array(dtype=wp.vec3),
    b_in: wp.array(dtype=wp.vec3),
    r_in: wp.array(dtype=float),
    n_caps: int,
    # Data out:
    lo_out: wp.array(dtype=wp.vec3),
    hi_out: wp.array(dtype=wp.vec3),
):
    row = wp.tid()
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    for k in range(n_caps):
        i = row * n_caps + k
        r = wp.vec3(r_in[i])
        lo = wp.min(lo, wp.min(a_in[i], b_in[i]) - r)
        hi = wp.max(hi, wp.max(a_in[i], b_in[i]) + r)
    lo_out[row] = lo
    hi_out[row] = hi


# -- sweep instances -----------------------------------------------------------------------------------
@dataclass
class SweepInstances:
    """Capsule instances of a swept path: every sub-step configuration × every capsule.

    Attributes:
        a: Segment starts ``(I,)`` ``wp.vec3`` (device).
        b: Segment ends ``(I,)``.
        r: Inflated radii ``(I,)`` (``r + δ_seg + pad + RASTER_EPS``).
        batch: Trajectory index of each instance ``(I,)`` int32.
        segment: Segment index (within its trajectory) of each instance ``(I,)`` (host, int64).
        seg_begin: Per global segment, first instance ``(S + 1,)`` (host, int64; CSR offsets).
        substeps: ``m`` per global segment ``(S,)``.
        inflation: ``δ`` per global segment ``(S,)`` (m).
    """

    a: wp.array
    b: wp.array
    r: wp.array
    batch: wp.array
    segment: np.ndarray
    seg_begin: np.ndarray
    substeps: np.ndarray
    inflation: np.ndarray


def sweep_instances(volume: RobotVolume, q_paths, tol: float, pad: float = 0.0) -> SweepInstances:
    """Sub-stepped capsule instances of ``B`` joint paths ``(B, N, 6)`` (or one path ``(N, 6)``, ``N ≥ 2``).

    Raises:
        ValueError: Bad shapes, non-finite joints, bad ``tol``/``pad``.
    """
    q = np.asarray(q_paths, dtype=np.float64)
    if q.ndim == 2:
        q = q[None]
    if q.ndim != 3 or q.shape[1] < 2 or q.shape[2] != volume.model.dof:
        raise ValueError(f"q_paths must have shape (B, N >= 2, {volume.model.dof}), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("q_paths must be finite")
    if not 0.0 <= finite_scalar(pad, "pad", "a radius pad in [0, 1] m") <= 1.0:
        raise ValueError(f"pad = {pad!r}: expected a radius pad in [0, 1] m")
    B, N, _ = q.shape
    dq = (q[:, 1:] - q[:, :-1]).reshape(-1, q.shape[2])
    m, delta = volume.substeps(dq, tol)
    q0 = q[:, :-1].reshape(-1, q.shape[2])
    # Every segment s contributes m_s + 1 configurations q0_s + (j / m_s) dq_s, j = 0..m_s.
    counts = m + 1
    seg_of_cfg = np.repeat(np.arange(len(m)), counts)
    j = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cfg = q0[seg_of_cfg] + (j / m[seg_of_cfg])[:, None] * dq[seg_of_cfg]
    frames = volume.kin.fk(cfg)
    caps = volume.world_capsules(frames)
    K = volume.n_caps
    seg_of_inst = np.repeat(seg_of_cfg, K)
    radius = np.tile(volume.radius, len(cfg)) + delta[seg_of_inst] + pad + RASTER_EPS
    d = volume.device.warp
    seg_begin = np.concatenate([[0], np.cumsum(counts * K)]).astype(np.int64)
    return SweepInstances(
        a=caps.a,
        b=caps.b,
        r=wp.array(radius.astype(np.float32), dtype=float, device=d),
        batch=wp.array((seg_of_inst // (N - 1)).astype(np.int32), dtype=wp.int32, device=d),
        segment=seg_of_inst % (N - 1),
        seg_begin=seg_begin,
        substeps=m,
        inflation=delta,
    )


# -- rasterization -------------------------------------------------------------------------------------
@wp.kernel
def _instance_aabb_kernel(
    # Model:
    origin: wp.vec3,
    voxel: float,
    dims: wp.vec3i,
    # Data in:
    a_in: wp.array(dtype=wp.vec3),
    b_in: wp.array(dtype=wp.vec3),
    r_in: wp.array(dtype=float),
    # Data out:
    lo_out: wp.array(dtype=wp.vec3i),
    ext_out: wp.array(dtype=wp.vec3i),
    cols_out: wp.array(dtype=wp.int32),
    cells_out: wp.array(dtype=wp.int32),
    outside_out: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    r = wp.vec3(r_in[i])
    lo = wp.min(a_in[i], b_in[i]) - r
    hi = wp.max(a_in[i], b_in[i]) + r
    outside = wp.int32(0)
    ilo = wp.vec3i(0)
    ext = wp.vec3i(0)
    for k in range(3):
        flo = wp.floor((lo[k] - origin[k]) / voxel)
        fhi = wp.floor((hi[k] - origin[k]) / voxel)
        if flo < 0.0 or fhi >= float(dims[k]):
            outside = 1
        flo = wp.max(flo, 0.0)
        fhi = wp.min(fhi, float(dims[k] - 1))
        ilo[k] = int(flo)
        ext[k] = wp.max(int(fhi) - int(flo) + 1, 0)
    lo_out[i] = ilo
    ext_out[i] = ext
    cols_out[i] = ext[1] * ext[2]
    cells_out[i] = ext[0] * ext[1] * ext[2]
    outside_out[i] = outside


@cache
def _raster_kernel(mode: str):
    """Rasterize capsule instances; ``mode="bits"`` sets per-batch bitmaps, ``"runs"`` builds run lists."""
    runs_mode = mode == "runs"

    def raster_kernel(
        # Model:
        origin: wp.vec3,
        voxel: float,
        dims: wp.vec3i,
        # Data in:
        a_in: wp.array(dtype=wp.vec3),
        b_in: wp.array(dtype=wp.vec3),
        r_in: wp.array(dtype=float),
        batch_in: wp.array(dtype=wp.int32),
        lo_in: wp.array(dtype=wp.vec3i),
        ext_in: wp.array(dtype=wp.vec3i),
        col_start_in: wp.array(dtype=wp.int32),
        i_begin: int,
        i_end: int,
        col_begin: int,
        seg: int,
        runs_capacity: int,
        # Data out:
        bits_out: wp.array2d(dtype=wp.uint32),
        last_out: wp.array(dtype=wp.int32),
        head_out: wp.array(dtype=wp.int32),
        runs_out: wp.array(dtype=wp.vec3i),
        n_runs_out: wp.array(dtype=wp.int32),
        swept_out: wp.array(dtype=wp.int32),
        n_swept_out: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid() + col_begin
        lo = i_begin
        hi = i_end - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if col_start_in[mid] <= tid:
                lo = mid
            else:
                hi = mid - 1
        i = lo
        col = tid - col_start_in[i]
        ext = ext_in[i]
        base = lo_in[i]
        iy = base[1] + col % ext[1]
        iz = base[2] + col // ext[1]
        a = a_in[i]
        b = b_in[i]
        R = r_in[i]
        half = 0.5 * voxel
        cy = origin[1] + (float(iy) + 0.5) * voxel
        cz = origin[2] + (float(iz) + 0.5) * voxel
        row = dims[0] * (iy + dims[1] * iz)
        for ix in range(base[0], base[0] + ext[0]):
            c = wp.vec3(origin[0] + (float(ix) + 0.5) * voxel, cy, cz)
            if cube_hits_capsule(c, half, a, b, R):
                v = ix + row
                if wp.static(not runs_mode):
                    wp.atomic_or(bits_out, batch_in[i], v >> 5, wp.uint32(1) << wp.uint32(v & 31))
                else:
                    old = wp.atomic_max(last_out, v, seg)
                    if old < seg:
                        if old < 0:
                            swept_out[wp.atomic_add(n_swept_out, 0, 1)] = v
                        if old < seg - 1 or old < 0:
                            r = wp.atomic_add(n_runs_out, 0, 1)
                            if r < runs_capacity:
                                prev = head_out[v]
                                if prev >= 0:
                                    p = runs_out[prev]
                                    runs_out[prev] = wp.vec3i(p[0], old, p[2])
                                runs_out[r] = wp.vec3i(seg, seg, prev)
                                head_out[v] = r

    raster_kernel.__name__ = raster_kernel.__qualname__ = f"raster_{mode}"
    return wp.kernel(raster_kernel, module="unique", enable_backward=False)


class InstanceLayout:
    """Voxel AABBs and column offsets of a set of instances (computed on the device, totals read back)."""

    def __init__(self, grid: VoxelGrid, inst: SweepInstances, device: str):
        n = inst.a.shape[0]
        self.lo = wp.zeros(n, dtype=wp.vec3i, device=device)
        self.ext = wp.zeros(n, dtype=wp.vec3i, device=device)
        cols = wp.zeros(n, dtype=wp.int32, device=device)
        cells = wp.zeros(n, dtype=wp.int32, device=device)
        outside = wp.zeros(n, dtype=wp.int32, device=device)
        origin, voxel, dims = grid.wp_params()
        wp.launch(
            _instance_aabb_kernel,
            dim=n,
            inputs=[origin, voxel, dims, inst.a, inst.b, inst.r],
            outputs=[self.lo, self.ext, cols, cells, outside],
            device=device,
        )
        self.cols = cols.numpy().astype(np.int64)
        self.cells = cells.numpy().astype(np.int64)
        self.outside = outside.numpy().astype(bool)
        start = np.concatenate([[0], np.cumsum(self.cols)])
        if start[-1] >= 2**31:
            raise ValueError(f"sweep too large to rasterize in one launch ({start[-1]} columns)")
        self.col_start_np = start
        self.col_start = wp.array(start[:-1].astype(np.int32), dtype=wp.int32, device=device)


def raster_launch(
    grid: VoxelGrid,
    inst: SweepInstances,
    lay: InstanceLayout,
    mode: str,
    i0: int,
    i1: int,
    device: str,
    outputs: list,
    seg: int = 0,
    runs_capacity: int = 0,
) -> None:
    """Launch the rasterizer over instances ``[i0, i1)`` (one launch; ``outputs`` per :func:`_raster_kernel`)."""
    c0, c1 = int(lay.col_start_np[i0]), int(lay.col_start_np[i1])
    if c1 <= c0:
        return
    origin, voxel, dims = grid.wp_params()
    wp.launch(
        _raster_kernel(mode),
        dim=c1 - c0,
        inputs=[origin, voxel, dims, inst.a, inst.b, inst.r, inst.batch, lay.lo, lay.ext, lay.col_start,
                int(i0), int(i1), c0, int(seg), int(runs_capacity)],
        outputs=outputs,
        device=device,
    )  # fmt: skip


def sweep_bits(
    grid: VoxelGrid, volume: RobotVolume, q_paths, tol: float | None = None, pad: float = 0.0
) -> tuple[wp.array, SweepInstances, np.ndarray]:
    """Gap-free swept volumes of ``B`` joint paths as bitmaps ``(B, n_words)`` (one per path).

    Args:
        grid: The voxel grid.
        volume: The robot's capsules.
        q_paths: ``(B, N, 6)`` (or ``(N, 6)``) joint paths, linear between samples, ``N ≥ 2``.
        tol: Sub-step tolerance ``δ_max`` (m); default a quarter voxel.
        pad: Extra radius (m), e.g. a path-following tolerance.

    Returns:
        ``(bits, instances, outside)``: the bitmaps, the instances used, and per path whether any instance
        reached outside the grid (then the volume is clipped and must not be trusted: STOP).
    """
    tol = 0.25 * grid.voxel_size if tol is None else tol
    inst = sweep_instances(volume, q_paths, tol, pad)
    d = volume.device.warp
    n_batch = int(np.asarray(q_paths).shape[0]) if np.asarray(q_paths).ndim == 3 else 1
    bits = wp.zeros((n_batch, grid.n_words), dtype=wp.uint32, device=d)
    lay = InstanceLayout(grid, inst, d)
    dummy_i = wp.zeros(1, dtype=wp.int32, device=d)
    outputs = [bits, dummy_i, dummy_i, wp.zeros(1, dtype=wp.vec3i, device=d), dummy_i, dummy_i, dummy_i]
    raster_launch(grid, inst, lay, "bits", 0, inst.a.shape[0], d, outputs)
    outside = np.zeros(n_batch, dtype=bool)
    np.logical_or.at(outside, inst.batch.numpy(), lay.outside)
    return bits, inst, outside
