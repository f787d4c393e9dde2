"""The world voxel grid and the voxelization of sensor data (point clouds and depth images) into it.

A :class:`VoxelGrid` is an axis-aligned lattice (``origin`` = min corner, cubic voxels of edge
``voxel_size``, ``dims = (nx, ny, nz)``). Voxel ``(ix, iy, iz)`` holds the points with
``ix = floor((x − origin_x) / voxel_size)`` (floor, not truncation: ``x`` just below the origin is
``ix = -1``, out of the grid) and has the linear index ``v = ix + nx·(iy + ny·iz)``.

Occupancy is one **bit** per voxel per sensor (``uint32`` words, bit ``v & 31`` of word ``v >> 5``), set
with ``atomic_or`` so threads sharing a word never race. Every input point lands in exactly one counter
bucket (:data:`COUNTERS`): voxelized, rejected (NaN/inf), out of grid, removed as the robot's own, no return
(depth 0), out of range. Counters are spread over :data:`N_SLOTS` slots to avoid atomic contention on GPU.

Depth images are back-projected **inside the kernel** (the image and the intrinsics cross to the device,
not a point cloud). Optional self-removal drops points within ``margin`` of the robot's capsules at the
capture-time configuration (see docs/SAFETY.md for why the margin must stay small).
"""

import logging
import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import warp as wp

from cfw_learn import Device, resolve_device, warp_module

from ._camera import Intrinsics, check_pose, finite_scalar
from ._geometry import RASTER_EPS, WorldCapsules, float32_error_bound, point_segment_dist2

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles
log = logging.getLogger(__name__)

COUNTERS: tuple[str, ...] = (
    "voxelized",
    "rejected_nonfinite",
    "out_of_grid",
    "self_removed",
    "no_return",
    "out_of_range",
)
"""Names of the per-sensor counters, in counter-index order."""
C_VOXELIZED, C_NONFINITE, C_OUT_OF_GRID, C_SELF, C_NO_RETURN, C_OUT_OF_RANGE = range(len(COUNTERS))
N_SLOTS = 64
"""Counter slots per counter (thread ``i`` adds to slot ``i % N_SLOTS``); the host sums them."""
MAX_VOXELS = 1 << 30
MAX_GRID_EXTENT_M = 0.5 * RASTER_EPS / (20.0 * 2.0**-24)
"""The farthest a grid corner may lie from the base frame (m): :func:`float32_error_bound` ≤ RASTER_EPS/2."""


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel lattice in the robot base (world) frame.

    Attributes:
        origin: Minimum corner ``(x, y, z)`` (m).
        voxel_size: Edge of a cubic voxel (m, > 0).
        dims: ``(nx, ny, nz)`` voxels per axis (each ≥ 1, product ≤ 2³⁰).

    The kernels compute in float32 in the base frame, so the grid must lie close enough to the base that
    rounding stays within half the :data:`~safety_gpu.RASTER_EPS` margin (:func:`float32_error_bound`):
    every corner within :data:`MAX_GRID_EXTENT_M` (≈ 21 m) of the base frame; a grid beyond raises.
    """

    origin: tuple[float, float, float] = (-1.6, -1.6, -0.2)
    voxel_size: float = 0.02
    dims: tuple[int, int, int] = (160, 160, 110)

    def __post_init__(self) -> None:
        try:
            o = np.asarray(self.origin, dtype=np.float64)
        except Exception:  # noqa: BLE001 - any unconvertible value is a bad origin
            o = np.full(1, np.nan)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"grid.origin = {self.origin!r}: expected 3 finite coordinates (m)")
        s = finite_scalar(self.voxel_size, "grid.voxel_size", "a voxel edge in [0.0001, 1] m")
        if not 1e-4 <= s <= 1.0:
            raise ValueError(f"grid.voxel_size = {s!r}: expected a voxel edge in [0.0001, 1] m")
        d = tuple(self.dims)
        if len(d) != 3 or any(isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1 for n in d):
            raise ValueError(f"grid.dims = {self.dims!r}: expected 3 integers >= 1")
        if math.prod(int(n) for n in d) > MAX_VOXELS:
            raise ValueError(f"grid.dims = {self.dims!r}: at most {MAX_VOXELS} voxels")
        upper = o + np.asarray(d, dtype=np.float64) * float(s)
        extent = float(max(np.abs(o).max(), np.abs(upper).max()))
        if float32_error_bound(extent) > 0.5 * RASTER_EPS:
            raise ValueError(
                f"grid corners reach {extent:.4g} m from the base frame: float32 rounding (up to "
                f"{float32_error_bound(extent):.2g} m) would exceed half the {RASTER_EPS:g} m sub-voxel margin; "
                f"keep every corner within {MAX_GRID_EXTENT_M:.1f} m of the base"
            )
        object.__setattr__(self, "origin", tuple(float(x) for x in o))
        object.__setattr__(self, "voxel_size", float(s))
        object.__setattr__(self, "dims", tuple(int(n) for n in d))

    @property
    def n_voxels(self) -> int:
        """``nx·ny·nz``."""
        return math.prod(self.dims)

    @property
    def extent_m(self) -> float:
        """The largest absolute corner coordinate ``M`` (m) (see :func:`float32_error_bound`)."""
        return float(max(max(abs(x) for x in self.origin), max(abs(x) for x in self.upper)))

    @property
    def n_words(self) -> int:
        """``uint32`` words of one occupancy bitmap."""
        return (self.n_voxels + 31) // 32

    @property
    def upper(self) -> tuple[float, float, float]:
        """Maximum corner (m)."""
        return tuple(o + n * self.voxel_size for o, n in zip(self.origin, self.dims, strict=True))

    @property
    def half_diagonal(self) -> float:
        """Half the voxel's space diagonal ``voxel_size·√3/2`` (m)."""
        return self.voxel_size * math.sqrt(3.0) / 2.0

    def centers(self, index) -> np.ndarray:
        """Voxel centres ``(N, 3)`` (m, float64) of linear indices ``(N,)``."""
        v = np.asarray(index, dtype=np.int64)
        nx, ny, _ = self.dims
        ijk = np.stack([v % nx, (v // nx) % ny, v // (nx * ny)], axis=-1)
        return np.asarray(self.origin) + (ijk + 0.5) * self.voxel_size

    def wp_params(self) -> tuple:
        """``(origin vec3, voxel_size, dims vec3i)`` for kernel launches."""
        return wp.vec3(*self.origin), float(self.voxel_size), wp.vec3i(*self.dims)


def default_grid(voxel_size: float = 0.02) -> VoxelGrid:
    """The KR10 cell: x, y ∈ [−1.6, 1.6] m, z ∈ [−0.2, 2.0] m (reach 1.1 m + tool), cubic voxels."""
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, int | float) or not 0.002 <= voxel_size <= 0.5:
        raise ValueError(f"voxel_size = {voxel_size!r}: expected a voxel edge in [0.002, 0.5] m")
    extent = np.array([3.2, 3.2, 2.2])
    dims = tuple(int(n) for n in np.ceil(extent / voxel_size - 1e-9))
    return VoxelGrid((-1.6, -1.6, -0.2), float(voxel_size), dims)


class Occupancy:
    """Per-sensor occupancy bitmaps ``(n_sensors, n_words)``, sub-voxel extents and counters.

    ``extent[s, v]`` holds, for each axis, which eighths of voxel ``v`` its points fall in (bits 0–7: x,
    8–15: y, 16–23: z), OR-ed like the occupancy bits. The box spanned by the lowest and highest set
    eighth per axis contains every point of the voxel (:func:`subvoxel_box`); the collision narrow phase
    tests that box instead of the whole cube. Counters: ``(n_sensors, 6, N_SLOTS)``.

    Args:
        grid: The voxel grid.
        n_sensors: Number of independent sensor rows (each cleared and rewritten by its own frames).
        device: Where the arrays live.
    """

    def __init__(self, grid: VoxelGrid, n_sensors: int = 1, device: str | Device = "cpu"):
        if isinstance(n_sensors, bool) or not isinstance(n_sensors, int) or not 1 <= n_sensors <= 64:
            raise ValueError(f"n_sensors = {n_sensors!r}: expected an integer in [1, 64]")
        self.grid = grid
        self.n_sensors = n_sensors
        self.device = resolve_device(device)
        warp_module()  # Warp is initialized (quietly) at first use, never at import
        d = self.device.warp
        self.bits = wp.zeros((n_sensors, grid.n_words), dtype=wp.uint32, device=d)
        self.extent = wp.zeros((n_sensors, grid.n_voxels), dtype=wp.uint32, device=d)
        self.counters = wp.zeros((n_sensors, len(COUNTERS), N_SLOTS), dtype=wp.int32, device=d)

    def check_sensor(self, sensor: int) -> int:
        """Validate a sensor row index."""
        if isinstance(sensor, bool) or not isinstance(sensor, int | np.integer) or not 0 <= sensor < self.n_sensors:
            raise ValueError(f"sensor = {sensor!r}: expected an integer in [0, {self.n_sensors - 1}]")
        return int(sensor)

    def clear(self, sensor: int | None = None) -> None:
        """Zero one sensor's bitmap and counters (all sensors with ``None``); capturable in a CUDA graph."""
        if sensor is None:
            self.bits.zero_()
            self.extent.zero_()
            self.counters.zero_()
        else:
            s = self.check_sensor(sensor)
            # Only voxels whose bit is set can have a non-zero extent: clear those, then the bitmap.
            wp.launch(_clear_extent_kernel, dim=self.grid.n_words, inputs=[self.bits, s], outputs=[self.extent],
                      device=self.device.warp)  # fmt: skip
            self.bits[s].zero_()
            self.counters[s].zero_()

    def counts(self, sensor: int) -> dict[str, int]:
        """The counters of one sensor as ``{name: count}`` (host read)."""
        c = self.counters.numpy()[self.check_sensor(sensor)].sum(axis=-1)
        return {name: int(c[i]) for i, name in enumerate(COUNTERS)}

    def occupied(self, sensor: int | None = None) -> np.ndarray:
        """Sorted linear indices (int64) of occupied voxels of one sensor, or of the union with ``None``."""
        bits = self.bits.numpy()
        words = np.bitwise_or.reduce(bits, axis=0) if sensor is None else bits[self.check_sensor(sensor)]
        return decode_bits(words, self.grid.n_voxels)


@wp.kernel
def _clear_extent_kernel(
    # Data in:
    bits_in: wp.array2d(dtype=wp.uint32),
    sensor: int,
    # Data out:
    extent_out: wp.array2d(dtype=wp.uint32),
):
    w = wp.tid()
    word = bits_in[sensor, w]
    if word == wp.uint32(0):
        return
    for b in range(32):
        if (word >> wp.uint32(b)) & wp.uint32(1) != wp.uint32(0):
            extent_out[sensor, w * 32 + b] = wp.uint32(0)


def decode_bits(words: np.ndarray, n_voxels: int) -> np.ndarray:
    """Linear indices (sorted, int64) of the set bits of an occupancy bitmap ``(n_words,)`` ``uint32``."""
    w = np.ascontiguousarray(words, dtype=np.uint32)
    bits = np.unpackbits(w.view(np.uint8), bitorder="little")
    idx = np.flatnonzero(bits)
    return idx[idx < n_voxels].astype(np.int64)


def subvoxel_box(grid: VoxelGrid, index, extent) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``(lo, hi)`` ``(N, 3)`` (m) bounding the points of voxels ``index`` from their extent words."""
    v = np.asarray(index, dtype=np.int64)
    e = np.asarray(extent, dtype=np.uint32)
    nx, ny, _ = grid.dims
    ijk = np.stack([v % nx, (v // nx) % ny, v // (nx * ny)], axis=-1).astype(np.float64)
    lo, hi = np.zeros((len(v), 3)), np.zeros((len(v), 3))
    for a in range(3):
        m = (e >> np.uint32(8 * a)) & np.uint32(0xFF)
        bits = (m[:, None] >> np.arange(8, dtype=np.uint32)) & 1
        lo[:, a] = np.argmax(bits, axis=1)
        hi[:, a] = 7 - np.argmax(bits[:, ::-1], axis=1) + 1
    o = np.asarray(grid.origin)
    return o + (ijk + lo / 8.0) * grid.voxel_size, o + (ijk + hi / 8.0) * grid.voxel_size


# -- the shared per-point step --------------------------------------------------------------------------
@wp.func
def _count(counters: wp.array3d(dtype=wp.int32), sensor: int, which: int, slot: int):
    wp.atomic_add(counters, sensor, which, slot, 1)


@wp.func
def _is_self(
    x: wp.vec3,
    cap_a: wp.array(dtype=wp.vec3),
    cap_b: wp.array(dtype=wp.vec3),
    cap_r: wp.array(dtype=float),
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
    row: int,
    n_caps: int,
    margin: float,
) -> bool:
    l = lo[row]
    h = hi[row]
    if x[0] < l[0] - margin or x[1] < l[1] - margin or x[2] < l[2] - margin:
        return False
    if x[0] > h[0] + margin or x[1] > h[1] + margin or x[2] > h[2] + margin:
        return False
    for k in range(n_caps):
        i = row * n_caps + k
        rr = cap_r[i] + margin
        if point_segment_dist2(x, cap_a[i], cap_b[i]) <= rr * rr:
            return True
    return False


@wp.func
def _eighth(t: float, f: float) -> int:
    return wp.min(int((t - f) * 8.0), 7)


@wp.func
def _mark(
    x: wp.vec3,
    origin: wp.vec3,
    voxel: float,
    dims: wp.vec3i,
    bits: wp.array2d(dtype=wp.uint32),
    extent: wp.array2d(dtype=wp.uint32),
    counters: wp.array3d(dtype=wp.int32),
    sensor: int,
    slot: int,
):
    tx = (x[0] - origin[0]) / voxel
    ty = (x[1] - origin[1]) / voxel
    tz = (x[2] - origin[2]) / voxel
    fx = wp.floor(tx)
    fy = wp.floor(ty)
    fz = wp.floor(tz)
    inside = fx >= 0.0 and fy >= 0.0 and fz >= 0.0
    inside = inside and fx < float(dims[0]) and fy < float(dims[1]) and fz < float(dims[2])
    if not inside:
        _count(counters, sensor, C_OUT_OF_GRID, slot)
        return
    v = int(fx) + dims[0] * (int(fy) + dims[1] * int(fz))
    wp.atomic_or(bits, sensor, v >> 5, wp.uint32(1) << wp.uint32(v & 31))
    sub = (wp.uint32(1) << wp.uint32(_eighth(tx, fx))) | (wp.uint32(1) << wp.uint32(8 + _eighth(ty, fy)))
    sub = sub | (wp.uint32(1) << wp.uint32(16 + _eighth(tz, fz)))
    wp.atomic_or(extent, sensor, v, sub)
    _count(counters, sensor, C_VOXELIZED, slot)


@wp.func
def _transform(T: wp.mat44, p: wp.vec3) -> wp.vec3:
    # Written out left to right so the NumPy reference can mirror the float32 operation order.
    return wp.vec3(
        T[0, 0] * p[0] + T[0, 1] * p[1] + T[0, 2] * p[2] + T[0, 3],
        T[1, 0] * p[0] + T[1, 1] * p[1] + T[1, 2] * p[2] + T[1, 3],
        T[2, 0] * p[0] + T[2, 1] * p[1] + T[2, 2] * p[2] + T[2, 3],
    )


# -- point clouds ---------------------------------------------------------------------------------------
@cache
def _points_kernel(self_filter: bool):
    def voxelize_points_kernel(
        # Model:
        origin: wp.vec3,
        voxel: float,
        dims: wp.vec3i,
        # Data in:
        points_in: wp.array(dtype=wp.vec3),
        T_in: wp.mat44,
        sensor: int,
        cap_a_in: wp.array(dtype=wp.vec3),
        cap_b_in: wp.array(dtype=wp.vec3),
        cap_r_in: wp.array(dtype=float),
        cap_lo_in: wp.array(dtype=wp.vec3),
        cap_hi_in: wp.array(dtype=wp.vec3),
        self_row: int,
        n_caps: int,
        margin: float,
        # Data out:
        bits_out: wp.array2d(dtype=wp.uint32),
        extent_out: wp.array2d(dtype=wp.uint32),
        counters_out: wp.array3d(dtype=wp.int32),
    ):
        i = wp.tid()
        slot = i % N_SLOTS
        p = points_in[i]
        if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
            _count(counters_out, sensor, C_NONFINITE, slot)
            return
        x = _transform(T_in, p)
        if not (wp.isfinite(x[0]) and wp.isfinite(x[1]) and wp.isfinite(x[2])):
            _count(counters_out, sensor, C_NONFINITE, slot)
            return
        if wp.static(self_filter):
            if _is_self(x, cap_a_in, cap_b_in, cap_r_in, cap_lo_in, cap_hi_in, self_row, n_caps, margin):
                _count(counters_out, sensor, C_SELF, slot)
                return
        _mark(x, origin, voxel, dims, bits_out, extent_out, counters_out, sensor, slot)

    name = f"voxelize_points_{'self' if self_filter else 'plain'}"
    voxelize_points_kernel.__name__ = voxelize_points_kernel.__qualname__ = name
    return wp.kernel(voxelize_points_kernel, module="unique", enable_backward=False)


def _self_args(self_capsules: WorldCapsules | None, self_row: int, margin: float, device: str) -> list:
    if self_capsules is None:
        z3 = wp.zeros(1, dtype=wp.vec3, device=device)
        return [z3, z3, wp.zeros(1, dtype=float, device=device), z3, z3, 0, 0, 0.0]
    if not isinstance(self_capsules, WorldCapsules):
        raise ValueError(f"self_capsules must be WorldCapsules (RobotVolume.world_capsules), got {type(self_capsules)}")
    if isinstance(self_row, bool) or not isinstance(self_row, int) or not 0 <= self_row < self_capsules.rows:
        raise ValueError(f"self_row = {self_row!r}: expected an integer in [0, {self_capsules.rows - 1}]")
    margin = finite_scalar(margin, "margin", "a self-removal margin in [0, 0.5] m")
    if not 0.0 <= margin <= 0.5:
        raise ValueError(f"margin = {margin!r}: expected a self-removal margin in [0, 0.5] m")
    c = self_capsules
    return [c.a, c.b, c.r, c.lo, c.hi, int(self_row), c.n_caps, float(margin)]


def _pose32(T, name: str, grid: VoxelGrid) -> wp.mat44:
    T = check_pose(T, name)
    t = float(np.linalg.norm(T[:3, 3]))
    if float32_error_bound(grid.extent_m, t) > 0.9 * RASTER_EPS:
        raise ValueError(
            f"{name} translation |t| = {t:.4g} m: float32 rounding of its points (up to "
            f"{float32_error_bound(grid.extent_m, t):.2g} m) would exceed the {RASTER_EPS:g} m sub-voxel margin"
        )
    return wp.mat44(*T.astype(np.float32).ravel())


def voxelize_points(
    occ: Occupancy,
    points,
    T_world_sensor=None,
    *,
    sensor: int = 0,
    self_capsules: WorldCapsules | None = None,
    self_row: int = 0,
    margin: float = 0.0,
) -> int:
    """Add a point cloud ``(N, 3)`` (sensor frame) to one sensor row of ``occ``; returns ``N``.

    NaN/inf points are rejected and counted, points outside the grid counted, the rest set their voxel's
    bit. Call :meth:`Occupancy.clear` first to replace (not accumulate) a sensor's previous frame.

    Args:
        occ: Target occupancy.
        points: ``(N, 3)`` float array (numpy, torch or ``wp.array(dtype=vec3)`` on ``occ``'s device).
        T_world_sensor: Sensor pose ``(4, 4)`` (rigid); ``None`` = identity.
        sensor: Sensor row.
        self_capsules: Robot capsules for self-removal (``None``: keep every point).
        self_row: The row of ``self_capsules`` (configuration at capture time).
        margin: Points within ``radius + margin`` of a capsule axis are removed (m).

    Raises:
        ValueError: Bad shapes/dtypes, a non-rigid pose, bad ``sensor``/``self_row``/``margin``.
    """
    return launch_points(occ, prepare_points(occ, points, T_world_sensor), sensor, self_capsules, self_row, margin)


def prepare_points(occ: Occupancy, points, T_world_sensor=None) -> tuple:
    """Validate a cloud and its pose and put the cloud on ``occ``'s device (no kernel launch)."""
    dev = occ.device.warp
    T = _pose32(np.eye(4) if T_world_sensor is None else T_world_sensor, "T_world_sensor", occ.grid)
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3 or points.ndim != 1 or str(points.device) != dev:
            raise ValueError(f"points as wp.array must be vec3, 1-D, on {dev}; got {points.dtype}, {points.device}")
        return points, T
    try:
        p = np.asarray(points.detach().cpu().numpy() if hasattr(points, "detach") else points)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, these are not points
        raise ValueError(f"points must be a numeric (N, 3) array, got {type(points).__name__}") from None
    if p.dtype.kind not in "fiu" or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be a numeric (N, 3) array, got dtype {p.dtype}, shape {p.shape}")
    return wp.array(np.ascontiguousarray(p, dtype=np.float32), dtype=wp.vec3, device=dev), T


def launch_points(
    occ: Occupancy,
    prepared: tuple,
    sensor: int,
    self_capsules: WorldCapsules | None = None,
    self_row: int = 0,
    margin: float = 0.0,
) -> int:
    """Voxelize a cloud from :func:`prepare_points`; returns its point count."""
    dev = occ.device.warp
    s = occ.check_sensor(sensor)
    pts, T = prepared
    extra = _self_args(self_capsules, self_row, margin, dev)
    if pts.shape[0] == 0:
        return 0
    origin, voxel, dims = occ.grid.wp_params()
    wp.launch(
        _points_kernel(self_capsules is not None),
        dim=pts.shape[0],
        inputs=[origin, voxel, dims, pts, T, s, *extra],
        outputs=[occ.bits, occ.extent, occ.counters],
        device=dev,
    )
    return int(pts.shape[0])


# -- depth images ---------------------------------------------------------------------------------------
@cache
def _depth_kernel(is_uint16: bool, self_filter: bool):
    dtype = wp.uint16 if is_uint16 else wp.float32

    def voxelize_depth_kernel(
        # Model:
        origin: wp.vec3,
        voxel: float,
        dims: wp.vec3i,
        # Data in:
        depth_in: wp.array2d(dtype=dtype),
        intr_in: wp.vec4,
        depth_scale: float,
        min_range: float,
        max_range: float,
        T_in: wp.mat44,
        sensor: int,
        cap_a_in: wp.array(dtype=wp.vec3),
        cap_b_in: wp.array(dtype=wp.vec3),
        cap_r_in: wp.array(dtype=float),
        cap_lo_in: wp.array(dtype=wp.vec3),
        cap_hi_in: wp.array(dtype=wp.vec3),
        self_row: int,
        n_caps: int,
        margin: float,
        # Data out:
        bits_out: wp.array2d(dtype=wp.uint32),
        extent_out: wp.array2d(dtype=wp.uint32),
        counters_out: wp.array3d(dtype=wp.int32),
    ):
        row, col = wp.tid()
        slot = (row * depth_in.shape[1] + col) % N_SLOTS
        z = float(depth_in[row, col]) * depth_scale
        if not wp.isfinite(z) or z < 0.0:
            _count(counters_out, sensor, C_NONFINITE, slot)
            return
        if z == 0.0:
            _count(counters_out, sensor, C_NO_RETURN, slot)
            return
        if z < min_range or z > max_range:
            _count(counters_out, sensor, C_OUT_OF_RANGE, slot)
            return
        p = wp.vec3((float(col) - intr_in[2]) * z / intr_in[0], (float(row) - intr_in[3]) * z / intr_in[1], z)
        x = _transform(T_in, p)
        if wp.static(self_filter):
            if _is_self(x, cap_a_in, cap_b_in, cap_r_in, cap_lo_in, cap_hi_in, self_row, n_caps, margin):
                _count(counters_out, sensor, C_SELF, slot)
                return
        _mark(x, origin, voxel, dims, bits_out, extent_out, counters_out, sensor, slot)

    name = f"voxelize_depth_{'u16' if is_uint16 else 'f32'}_{'self' if self_filter else 'plain'}"
    voxelize_depth_kernel.__name__ = voxelize_depth_kernel.__qualname__ = name
    return wp.kernel(voxelize_depth_kernel, module="unique", enable_backward=False)


def depth_array(depth, intrinsics: Intrinsics, device: str) -> wp.array:
    """Validate a depth image ``(H, W)`` (float metres or uint16 units) and put it on ``device``.

    Raises:
        ValueError: Wrong type, dtype or shape (must match ``intrinsics``).
    """
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
    shape = (intrinsics.height, intrinsics.width)
    if isinstance(depth, wp.array):
        if depth.dtype not in (wp.float32, wp.uint16) or depth.shape != shape or str(depth.device) != device:
            raise ValueError(
                f"depth as wp.array must be float32/uint16 of shape {shape} on {device}; "
                f"got {depth.dtype.__name__}, {depth.shape}, {depth.device}"
            )
        return depth
    try:
        d = np.asarray(depth.detach().cpu().numpy() if hasattr(depth, "detach") else depth)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, this is not an image
        raise ValueError(f"depth must be a numeric (H, W) image, got {type(depth).__name__}") from None
    if d.shape != shape:
        raise ValueError(f"depth must have shape (height, width) = {shape} from the intrinsics, got {d.shape}")
    if d.dtype == np.uint16:
        return wp.array(np.ascontiguousarray(d), dtype=wp.uint16, device=device)
    if d.dtype.kind != "f":
        raise ValueError(f"depth must be float (metres) or uint16 (units of depth_scale), got dtype {d.dtype}")
    return wp.array(np.ascontiguousarray(d, dtype=np.float32), dtype=wp.float32, device=device)


def voxelize_depth(
    occ: Occupancy,
    depth,
    intrinsics: Intrinsics,
    T_world_cam,
    *,
    sensor: int = 0,
    depth_scale: float = 1.0,
    min_range: float = 0.05,
    max_range: float = 10.0,
    self_capsules: WorldCapsules | None = None,
    self_row: int = 0,
    margin: float = 0.0,
) -> int:
    """Back-project a depth image in the kernel and add it to one sensor row of ``occ``; returns ``H·W``.

    Per pixel: ``z = depth·depth_scale``; NaN/inf/negative → rejected, ``0`` → no return,
    outside ``[min_range, max_range]`` → out of range; otherwise ``p_cam`` (see :mod:`._camera`),
    ``x = T_world_cam·p_cam``, optional self-removal, voxel bit.

    Args:
        occ: Target occupancy.
        depth: ``(H, W)`` float (m) or uint16 image (numpy, torch or ``wp.array`` on ``occ``'s device).
        intrinsics: Camera intrinsics (``H, W`` must match).
        T_world_cam: Camera pose ``(4, 4)`` (OpenCV camera frame).
        sensor: Sensor row.
        depth_scale: Metres per depth unit (1.0 for float metres, 0.001 for uint16 millimetres).
        min_range: Nearest valid depth (m).
        max_range: Farthest valid depth (m).
        self_capsules: Robot capsules for self-removal (``None``: keep every point).
        self_row: The row of ``self_capsules`` (configuration at capture time).
        margin: Self-removal margin (m).

    Raises:
        ValueError: Bad image, intrinsics, pose, ranges or self-removal arguments.
    """
    prepared = prepare_depth(occ, depth, intrinsics, T_world_cam, depth_scale, min_range, max_range)
    return launch_depth(occ, prepared, sensor, self_capsules, self_row, margin)


def prepare_depth(
    occ: Occupancy,
    depth,
    intrinsics: Intrinsics,
    T_world_cam,
    depth_scale: float = 1.0,
    min_range: float = 0.05,
    max_range: float = 10.0,
) -> tuple:
    """Validate a depth frame, its pose and ranges and put the image on ``occ``'s device (no kernel launch)."""
    dev = occ.device.warp
    img = depth_array(depth, intrinsics, dev)
    T = _pose32(T_world_cam, "T_world_cam", occ.grid)
    depth_scale, min_range, max_range = (
        finite_scalar(v, name, "a finite number >= 0")
        for name, v in (("depth_scale", depth_scale), ("min_range", min_range), ("max_range", max_range))
    )
    if min(depth_scale, min_range, max_range) < 0:
        raise ValueError(f"depth_scale, min_range, max_range must be >= 0, got {depth_scale}, {min_range}, {max_range}")
    if depth_scale <= 0 or max_range <= min_range:
        raise ValueError(
            f"need depth_scale > 0 and max_range > min_range, got {depth_scale}, [{min_range}, {max_range}]"
        )
    return img, wp.vec4(*intrinsics.as_vec4()), T, depth_scale, min_range, max_range


def launch_depth(
    occ: Occupancy,
    prepared: tuple,
    sensor: int,
    self_capsules: WorldCapsules | None = None,
    self_row: int = 0,
    margin: float = 0.0,
) -> int:
    """Voxelize a depth frame from :func:`prepare_depth`; returns its pixel count."""
    dev = occ.device.warp
    s = occ.check_sensor(sensor)
    img, intr, T, depth_scale, min_range, max_range = prepared
    extra = _self_args(self_capsules, self_row, margin, dev)
    origin, voxel, dims = occ.grid.wp_params()
    wp.launch(
        _depth_kernel(img.dtype == wp.uint16, self_capsules is not None),
        dim=img.shape,
        inputs=[origin, voxel, dims, img, intr, float(depth_scale), float(min_range), float(max_range), T, s, *extra],
        outputs=[occ.bits, occ.extent, occ.counters],
        device=dev,
    )
    return int(img.shape[0] * img.shape[1])
