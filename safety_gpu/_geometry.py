"""Exact geometric primitives shared by the safety kernels (Warp functions), and the capsule–box distance.

All device geometry is ``float32`` in the robot base frame (= world frame of the cell), metres.

* :func:`point_segment_dist2` — squared distance from a point to a segment.
* :func:`segment_box_dist2` — exact squared distance from a segment to an axis-aligned box centred at the
  origin (convex piecewise-quadratic minimization over the segment parameter; no sampling).
* :func:`cube_hits_capsule` — the conservative-rasterization predicate: does a voxel *cube* intersect a
  capsule? Cheap inner/outer ball tests first, the exact segment–box distance only in the shell between.
* :func:`ray_capsule` / :func:`ray_box` — first hit along a unit ray (simulated depth cameras).
* :func:`capsule_box_distance` — host function (+ kernel): surface-to-surface distances between capsules
  and oriented boxes, the measurement of the Table 5.2 scenario.
"""

import numpy as np
import warp as wp

from cfw_learn import Device, resolve_device, warp_module

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles

vec8 = wp.types.vector(length=8, dtype=wp.float32)

RASTER_EPS = 5.0e-5
"""Metres added to every capsule radius before a voxel test, so float32 rounding can only add voxels.

It is the budget of :func:`float32_error_bound`: grids and sensor poses whose rounding could exceed it are
rejected (:class:`~safety_gpu.VoxelGrid`, the voxelizers)."""

U32 = 2.0**-24
"""Unit roundoff of float32."""


def float32_error_bound(extent_m: float, translation_m: float = 0.0) -> float:
    """Worst-case float32 rounding (m) of a sensed point's position relative to its voxel's sub-voxel box.

    Standard error analysis of the device arithmetic, with ``u = 2⁻²⁴``, ``M`` = the largest absolute corner
    coordinate of the grid and ``t`` = the sensor pose's translation (points that land in the grid have
    ``|p| ≤ √3 M + t``): the transform ``x = R p + t`` (three products, three sums) errs by at most
    ``4u(|p|₁ + t) ≤ 4u(3M + 2.74 t)``; the voxel coordinate ``(x − o)/s`` by ``2u·2M``; the kernel's box
    ``o + (i + e/8)·s`` by ``4uM``. Sum: ``u(20 M + 11 t)``. A 2 km grid origin gives 2.4 mm (measured:
    0.21 mm); the KR10 cell (``M`` = 2 m) with a camera 3 m away, 4.4 µm.
    """
    return U32 * (20.0 * float(extent_m) + 11.0 * float(translation_m))


_BIG = 1.0e30


@wp.func
def point_segment_dist2(p: wp.vec3, a: wp.vec3, b: wp.vec3) -> float:
    """Squared distance from ``p`` to the segment ``a–b`` (a point when ``a == b``)."""
    ab = b - a
    L2 = wp.dot(ab, ab)
    u = wp.float32(0.0)
    if L2 > 0.0:
        u = wp.clamp(wp.dot(p - a, ab) / L2, 0.0, 1.0)
    d = p - (a + u * ab)
    return wp.dot(d, d)


@wp.func
def _excess2(x: float, h: float) -> float:
    e = wp.abs(x) - h
    if e > 0.0:
        return e * e
    return 0.0


@wp.func
def _box_excess2(a: wp.vec3, d: wp.vec3, u: float, h: wp.vec3) -> float:
    return _excess2(a[0] + u * d[0], h[0]) + _excess2(a[1] + u * d[1], h[1]) + _excess2(a[2] + u * d[2], h[2])


@wp.func
def _breakpoint(a: float, d: float, h: float) -> float:
    if wp.abs(d) > 1.0e-20:
        return wp.clamp((h - a) / d, 0.0, 1.0)
    return 0.0


@wp.func
def segment_box_dist2(a: wp.vec3, b: wp.vec3, h: wp.vec3) -> float:
    """Exact squared distance between the segment ``a–b`` and the box ``[-h, h]`` (centred at the origin).

    ``f(u) = Σ_i max(|a_i + u d_i| − h_i, 0)²`` is convex and piecewise quadratic in ``u ∈ [0, 1]`` with
    breakpoints where a coordinate crosses ``±h_i``. On each piece the active set is fixed, so its
    minimizer is closed-form; the minimum over the (≤ 7) pieces is the distance.
    """
    d = b - a
    t = vec8(0.0)
    t[1] = 1.0
    t[2] = _breakpoint(a[0], d[0], h[0])
    t[3] = _breakpoint(a[0], d[0], -h[0])
    t[4] = _breakpoint(a[1], d[1], h[1])
    t[5] = _breakpoint(a[1], d[1], -h[1])
    t[6] = _breakpoint(a[2], d[2], h[2])
    t[7] = _breakpoint(a[2], d[2], -h[2])
    for i in range(8):
        for j in range(7 - i):
            lo = wp.min(t[j], t[j + 1])
            hi = wp.max(t[j], t[j + 1])
            t[j] = lo
            t[j + 1] = hi
    best = wp.min(_box_excess2(a, d, 0.0, h), _box_excess2(a, d, 1.0, h))
    for k in range(7):
        lo = t[k]
        hi = t[k + 1]
        if hi > lo:
            m = 0.5 * (lo + hi)
            alpha = wp.float32(0.0)
            beta = wp.float32(0.0)
            for i in range(3):
                x = a[i] + m * d[i]
                if x > h[i]:
                    alpha += d[i] * d[i]
                    beta += (a[i] - h[i]) * d[i]
                elif x < -h[i]:
                    alpha += d[i] * d[i]
                    beta += (a[i] + h[i]) * d[i]
            u = m
            if alpha > 0.0:
                u = wp.clamp(-beta / alpha, lo, hi)
            best = wp.min(best, _box_excess2(a, d, u, h))
    return best


@wp.func
def cube_hits_capsule(c: wp.vec3, half: float, a: wp.vec3, b: wp.vec3, radius: float) -> bool:
    """True iff the cube of centre ``c`` and half edge ``half`` intersects the capsule ``a–b``, ``radius``.

    The ball of radius ``half`` lies inside the cube and the cube inside the ball of radius ``half·√3``,
    so centre distances ``≤ radius + half`` are hits and ``> radius + half·√3`` misses; only the shell in
    between needs the exact segment–box distance.
    """
    d2 = point_segment_dist2(c, a, b)
    r_in = radius + half
    if d2 <= r_in * r_in:
        return True
    r_out = radius + half * 1.7320508
    if d2 > r_out * r_out:
        return False
    return segment_box_dist2(a - c, b - c, wp.vec3(half, half, half)) <= radius * radius


@wp.func
def _ray_sphere(ro: wp.vec3, rd: wp.vec3, c: wp.vec3, r: float) -> float:
    oc = ro - c
    b = wp.dot(oc, rd)
    q = wp.dot(oc, oc) - r * r
    h = b * b - q
    if h < 0.0:
        return -1.0
    return -b - wp.sqrt(h)


@wp.func
def ray_capsule(ro: wp.vec3, rd: wp.vec3, a: wp.vec3, b: wp.vec3, r: float) -> float:
    """Smallest ``t ≥ 0`` with ``ro + t·rd`` on the capsule surface (``rd`` unit), or ``-1`` for a miss."""
    best = float(_BIG)
    ba = b - a
    oa = ro - a
    baba = wp.dot(ba, ba)
    bard = wp.dot(ba, rd)
    baoa = wp.dot(ba, oa)
    rdoa = wp.dot(rd, oa)
    oaoa = wp.dot(oa, oa)
    qa = baba - bard * bard
    if qa > 1.0e-12 * baba and baba > 0.0:
        qb = baba * rdoa - baoa * bard
        qc = baba * oaoa - baoa * baoa - r * r * baba
        h = qb * qb - qa * qc
        if h >= 0.0:
            t = (-qb - wp.sqrt(h)) / qa
            y = baoa + t * bard
            if t >= 0.0 and y > 0.0 and y < baba:
                best = t
    ta = _ray_sphere(ro, rd, a, r)
    if ta >= 0.0:
        best = wp.min(best, ta)
    tb = _ray_sphere(ro, rd, b, r)
    if tb >= 0.0:
        best = wp.min(best, tb)
    if best >= _BIG:
        return -1.0
    return best


@wp.func
def ray_box(ro: wp.vec3, rd: wp.vec3, h: wp.vec3) -> float:
    """Smallest ``t ≥ 0`` where the ray (box frame) enters the box ``[-h, h]``, or ``-1`` for a miss."""
    t0 = float(-_BIG)
    t1 = float(_BIG)
    for i in range(3):
        if wp.abs(rd[i]) < 1.0e-12:
            if ro[i] < -h[i] or ro[i] > h[i]:
                return -1.0
        else:
            ta = (-h[i] - ro[i]) / rd[i]
            tb = (h[i] - ro[i]) / rd[i]
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    if t0 > t1 or t1 < 0.0:
        return -1.0
    return wp.max(t0, 0.0)


@wp.kernel
def _capsule_box_distance_kernel(
    # Model:
    box_center: wp.array(dtype=wp.vec3),
    box_rot: wp.array(dtype=wp.mat33),
    box_half: wp.array(dtype=wp.vec3),
    # Data in:
    cap_a_in: wp.array(dtype=wp.vec3),
    cap_b_in: wp.array(dtype=wp.vec3),
    cap_r_in: wp.array(dtype=float),
    # Data out:
    dist_out: wp.array2d(dtype=float),
):
    k, j = wp.tid()
    Rt = wp.transpose(box_rot[j])
    a = Rt * (cap_a_in[k] - box_center[j])
    b = Rt * (cap_b_in[k] - box_center[j])
    dist_out[k, j] = wp.sqrt(segment_box_dist2(a, b, box_half[j])) - cap_r_in[k]


def _as_f32(x, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, this is not a numeric array
        raise ValueError(f"{name} must be a numeric array with trailing shape {shape_tail}, got {x!r:.60}") from None
    if a.ndim == len(shape_tail):
        a = a[None]
    if a.ndim != len(shape_tail) + 1 or a.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.isfinite(a).all() or (np.abs(a) > 1e30).any():
        raise ValueError(f"{name} must be finite (and within float32 range)")
    return a.astype(np.float32)


def capsule_box_distance(
    cap_a, cap_b, cap_r, box_center, box_half, box_rot=None, device: str | Device = "cpu"
) -> np.ndarray:
    """Surface distances ``(K, M)`` between ``K`` capsules and ``M`` oriented boxes (negative = overlap depth).

    Args:
        cap_a: Capsule segment starts ``(K, 3)`` (world, m).
        cap_b: Capsule segment ends ``(K, 3)``.
        cap_r: Radii ``(K,)`` (m, ≥ 0).
        box_center: Box centres ``(M, 3)``.
        box_half: Box half extents ``(M, 3)`` (m, ≥ 0).
        box_rot: Box rotations ``(M, 3, 3)`` (world from box), default identity.
        device: Where to run.

    Returns:
        ``dist[k, j] = dist(segment_k, box_j) − r_k`` (exact up to float32 rounding); inside a box the
        segment distance is 0 so the value is ``−r_k``.

    Raises:
        ValueError: Wrong shapes, non-finite values or negative sizes.
    """
    dev = resolve_device(device)
    warp_module()  # Warp is initialized (quietly) at first use, never at import
    a, b = _as_f32(cap_a, "cap_a", (3,)), _as_f32(cap_b, "cap_b", (3,))
    try:
        r = np.atleast_1d(np.asarray(cap_r, dtype=np.float64))
    except Exception:  # noqa: BLE001 - whatever the conversion raises, these are not radii
        raise ValueError(f"cap_r must be a numeric array (K,), got {type(cap_r).__name__}") from None
    if (np.abs(r) > 1e30).any():
        raise ValueError("cap_r must be within float32 range")
    r = r.astype(np.float32)
    if a.shape != b.shape or r.shape != (a.shape[0],):
        raise ValueError(
            f"cap_a, cap_b, cap_r must have shapes (K, 3), (K, 3), (K,); got {a.shape}, {b.shape}, {r.shape}"
        )
    if not np.isfinite(r).all() or (r < 0).any():
        raise ValueError(f"cap_r must be finite and >= 0 m, got {r}")
    c, h = _as_f32(box_center, "box_center", (3,)), _as_f32(box_half, "box_half", (3,))
    if c.shape != h.shape:
        raise ValueError(f"box_center and box_half must have the same shape (M, 3), got {c.shape}, {h.shape}")
    if (h < 0).any():
        raise ValueError(f"box_half must be >= 0 m, got {h}")
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (c.shape[0], 3, 3)) if box_rot is None else box_rot
    R = _as_f32(R, "box_rot", (3, 3))
    if R.shape[0] != c.shape[0]:
        raise ValueError(f"box_rot must have shape ({c.shape[0]}, 3, 3), got {R.shape}")
    d = dev.warp
    out = wp.zeros((a.shape[0], c.shape[0]), dtype=float, device=d)
    wp.launch(
        _capsule_box_distance_kernel,
        dim=(a.shape[0], c.shape[0]),
        inputs=[
            wp.array(c, dtype=wp.vec3, device=d),
            wp.array(R, dtype=wp.mat33, device=d),
            wp.array(h, dtype=wp.vec3, device=d),
            wp.array(a, dtype=wp.vec3, device=d),
            wp.array(b, dtype=wp.vec3, device=d),
            wp.array(r, dtype=float, device=d),
        ],
        outputs=[out],
        device=d,
    )
    return out.numpy()


class WorldCapsules:
    """Robot capsules placed in the world, ``rows`` configurations × ``n_caps`` capsules, on one device.

    Row ``i`` holds the capsules of the ``i``-th configuration (e.g. the current ``q`` and the ``q`` at
    each sensor's capture time). Produced by :meth:`safety_gpu.RobotVolume.world_capsules`.

    Attributes:
        a: Segment starts ``(rows·n_caps,)`` ``wp.vec3``.
        b: Segment ends ``(rows·n_caps,)`` ``wp.vec3``.
        r: Radii ``(rows·n_caps,)`` ``float32``.
        lo: Per-row AABB minimum of all capsules (radius included) ``(rows,)`` ``wp.vec3``.
        hi: Per-row AABB maximum ``(rows,)`` ``wp.vec3``.
        rows: Number of configurations.
        n_caps: Capsules per configuration.
        names: Capsule names.
    """

    def __init__(self, a, b, r, lo, hi, rows: int, n_caps: int, names: tuple[str, ...]):
        self.a, self.b, self.r, self.lo, self.hi = a, b, r, lo, hi
        self.rows, self.n_caps, self.names = int(rows), int(n_caps), tuple(names)

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, r)`` as ``(rows, n_caps, 3)``, ``(rows, n_caps, 3)``, ``(rows, n_caps)`` NumPy arrays."""
        shape = (self.rows, self.n_caps)
        return (
            self.a.numpy().reshape(*shape, 3),
            self.b.numpy().reshape(*shape, 3),
            self.r.numpy().reshape(shape),
        )
