"""Collision check (world voxels ∩ reserved voxels) and speed & separation monitoring (thesis Fig 5.3).

One thread per occupancy word (the OR of all sensors' bitmaps). For each occupied voxel:

* **broad phase** — the sweep's run list gives the segments whose reserved voxels contain this voxel;
  the first one ``≥ k_cur`` is a hit of the static baseline, and it is a candidate if it lies in the
  dynamic window ``[k_cur, k_end)``;
* **narrow phase** (default) — from the candidate on, the segment's capsule instances are tested exactly
  against the box bounding the voxel's points (the sub-voxel extent, 1/8 voxel resolution) instead of the
  whole cube; the first segment that hits is the collision (``atomic_min``). Every point of the voxel lies
  in that box and the box lies in the cube, so the answer is still conservative, just tighter;
* **margin** (``protect="robot"``) — the window is the braking envelope ``[k_cur, k_b)``, and a voxel whose
  point box lies within the spatial margin ``S_d`` (+ the human term) of any capsule at any envelope sample
  ``k`` (radius + path pad + ``max(L_{k−1}, L_k)/2``, which covers every configuration between samples) is a
  hit too. A capsule is tested only where the voxel meets its envelope box (the box around that capsule at
  every envelope sample, grown the same way, plus the margin): the cull drops nothing the test would find;
* **separation** — a lower bound of the voxel's distance to the robot's capsules at the current ``q``
  (centre distance − radius − half diagonal), minimum by ``atomic_min``.

A hit is keyed ``sample·16 + capsule`` (``atomic_min``: the first sample, then the lowest capsule index), so
the result names the link that met the obstacle.
"""

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from cfw_learn import warp_module

from ._camera import finite_scalar
from ._geometry import RASTER_EPS, WorldCapsules, point_segment_dist2, segment_box_dist2
from ._grid import Occupancy
from ._swept import F_MARGIN, I_KCUR, I_KEND, KEY_CAPS, N_FSTATE, NO_INDEX, TrajectorySweep

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles

H_DYN, H_STATIC, H_COUNT = range(3)
N_HITS = 4
_FAR = 1.0e9


@dataclass(frozen=True)
class SSMZones:
    """Speed & separation zones: the closest obstacle within ``distance_m[i]`` limits the speed to ``scale[i]``.

    Zones are sorted by distance; beyond the last zone the scale is 1. A scale of 0 is a protective stop.
    The distance is a lower bound of the gap between an occupied voxel's cube and the robot's capsules.

    Attributes:
        distance_m: Zone outer radii (m), strictly increasing, each in ``(0, 10]``.
        scale: Speed scale inside each zone, each in ``[0, 1]``, non-decreasing outward.
    """

    distance_m: tuple[float, ...] = (0.5, 1.0)
    scale: tuple[float, ...] = (0.25, 0.5)

    def __post_init__(self) -> None:
        d, s = tuple(self.distance_m), tuple(self.scale)
        if len(d) != len(s) or len(d) > 8:
            raise ValueError(f"ssm zones: distance_m and scale must have the same length <= 8, got {d}, {s}")
        d = tuple(_real_or_nan(x) for x in d)
        ok = all(0 < x <= 10 for x in d)
        if not ok or any(b <= a for a, b in zip(d, d[1:], strict=False)):
            raise ValueError(f"ssm zones: distance_m = {d}: expected strictly increasing radii in (0, 10] m")
        s = tuple(_real_or_nan(x) for x in s)
        ok = all(0 <= x <= 1 for x in s)
        if not ok or any(b < a for a, b in zip(s, s[1:], strict=False)):
            raise ValueError(f"ssm zones: scale = {s}: expected non-decreasing scales in [0, 1]")
        object.__setattr__(self, "distance_m", tuple(float(x) for x in d))
        object.__setattr__(self, "scale", tuple(float(x) for x in s))

    @property
    def reach_m(self) -> float:
        """The outermost zone radius (0 without zones)."""
        return self.distance_m[-1] if self.distance_m else 0.0

    def speed_scale(self, distance: float) -> float:
        """Scale for the closest-obstacle distance ``distance`` (m); NaN → 0 (stop)."""
        if not isinstance(distance, int | float) or math.isnan(distance):
            return 0.0
        for d, s in zip(self.distance_m, self.scale, strict=True):
            if distance < d:
                return s
        return 1.0


def _real_or_nan(x) -> float:
    try:
        return finite_scalar(x, "zone value")
    except ValueError:
        return float("nan")


@wp.func
def _box_hits_capsule(c: wp.vec3, h: wp.vec3, a: wp.vec3, b: wp.vec3, radius: float) -> bool:
    d2 = point_segment_dist2(c, a, b)
    r_in = radius + wp.min(h[0], wp.min(h[1], h[2]))
    if d2 <= r_in * r_in:
        return True
    r_out = radius + wp.length(h)
    if d2 > r_out * r_out:
        return False
    return segment_box_dist2(a - c, b - c, h) <= radius * radius


@wp.func
def _axis_span(m: wp.uint32) -> wp.vec2:
    lo = wp.float32(8.0)
    hi = wp.float32(0.0)
    for e in range(8):
        if (m >> wp.uint32(e)) & wp.uint32(1) != wp.uint32(0):
            lo = wp.min(lo, float(e))
            hi = float(e + 1)
    return wp.vec2(lo, hi)


@wp.func
def _first_exact(
    k_from: int,
    k_to: int,
    c: wp.vec3,
    h: wp.vec3,
    inst_a: wp.array(dtype=wp.vec3),
    inst_b: wp.array(dtype=wp.vec3),
    inst_r: wp.array(dtype=float),
    seg_begin: wp.array(dtype=wp.int32),
    n_caps: int,
) -> int:
    for k in range(k_from, k_to + 1):
        i0 = seg_begin[k]
        for i in range(i0, seg_begin[k + 1]):
            if _box_hits_capsule(c, h, inst_a[i], inst_b[i], inst_r[i]):
                return k * KEY_CAPS + (i - i0) % n_caps
    return NO_INDEX


@wp.func
def _half_travel(seg_travel: wp.array(dtype=float), k: int, n_samples: int) -> float:
    # Every configuration between samples k and k±1 is within half that segment's lever-arm travel of one of them.
    l_prev = wp.float32(0.0)
    l_next = wp.float32(0.0)
    if k > 0:
        l_prev = seg_travel[k - 1]
    if k < n_samples - 1:
        l_next = seg_travel[k]
    return 0.5 * wp.max(l_prev, l_next)


@wp.func
def _first_margin(
    k0: int,
    k_to: int,
    n_samples: int,
    c: wp.vec3,
    h: wp.vec3,
    cap: int,
    n_caps: int,
    sample_a: wp.array(dtype=wp.vec3),
    sample_b: wp.array(dtype=wp.vec3),
    sample_r: wp.array(dtype=float),
    seg_travel: wp.array(dtype=float),
    extra: float,
) -> int:
    # The first envelope sample at which capsule ``cap`` (+ half the adjacent segments' travel) is within the
    # margin of the box.
    for k in range(k0, k_to + 1):
        i = k * n_caps + cap
        if _box_hits_capsule(
            c, h, sample_a[i], sample_b[i], sample_r[i] + _half_travel(seg_travel, k, n_samples) + extra
        ):
            return k * KEY_CAPS + cap
    return NO_INDEX


@wp.kernel
def _envelope_aabb_kernel(
    # Model:
    n_samples: int,
    sample_a: wp.array(dtype=wp.vec3),
    sample_b: wp.array(dtype=wp.vec3),
    sample_r: wp.array(dtype=float),
    seg_travel: wp.array(dtype=float),
    n_caps: int,
    # Data in:
    istate_in: wp.array(dtype=wp.int32),
    # Data out:
    env_lo_out: wp.array(dtype=wp.vec3),
    env_hi_out: wp.array(dtype=wp.vec3),
):
    # Per capsule: the box around its sample capsules at every envelope sample, each grown by its radius and
    # half the adjacent segments' travel (what the margin test inflates by, before the margin itself).
    c = wp.tid()
    k0 = istate_in[I_KCUR]
    kb = wp.min(istate_in[I_KEND], n_samples - 1)
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    for k in range(k0, kb + 1):
        i = k * n_caps + c
        r = wp.vec3(sample_r[i] + _half_travel(seg_travel, k, n_samples))
        lo = wp.min(lo, wp.min(sample_a[i], sample_b[i]) - r)
        hi = wp.max(hi, wp.max(sample_a[i], sample_b[i]) + r)
    env_lo_out[c] = lo
    env_hi_out[c] = hi


@wp.kernel
def _collision_kernel(
    # Model:
    head: wp.array(dtype=wp.int32),
    runs: wp.array(dtype=wp.vec3i),
    n_samples: int,
    origin: wp.vec3,
    voxel: float,
    dims: wp.vec3i,
    inst_a: wp.array(dtype=wp.vec3),
    inst_b: wp.array(dtype=wp.vec3),
    inst_r: wp.array(dtype=float),
    seg_begin: wp.array(dtype=wp.int32),
    sample_a: wp.array(dtype=wp.vec3),
    sample_b: wp.array(dtype=wp.vec3),
    sample_r: wp.array(dtype=float),
    seg_travel: wp.array(dtype=float),
    env_lo: wp.array(dtype=wp.vec3),
    env_hi: wp.array(dtype=wp.vec3),
    narrow: int,
    robot: int,
    pad: float,
    # Data in:
    bits_in: wp.array2d(dtype=wp.uint32),
    extent_in: wp.array2d(dtype=wp.uint32),
    istate_in: wp.array(dtype=wp.int32),
    fstate_in: wp.array(dtype=float),
    cap_a_in: wp.array(dtype=wp.vec3),
    cap_b_in: wp.array(dtype=wp.vec3),
    cap_r_in: wp.array(dtype=float),
    cap_lo_in: wp.array(dtype=wp.vec3),
    cap_hi_in: wp.array(dtype=wp.vec3),
    n_caps: int,
    ssm_reach: float,
    write_hits: int,
    # Data out:
    hits_out: wp.array(dtype=wp.int32),
    min_dist_out: wp.array(dtype=float),
    hit_bits_out: wp.array(dtype=wp.uint32),
):
    w = wp.tid()
    word = wp.uint32(0)
    for s in range(bits_in.shape[0]):
        word = word | bits_in[s, w]
    if word == wp.uint32(0):
        return
    k0 = istate_in[I_KCUR]
    kb = wp.min(istate_in[I_KEND], n_samples - 1)
    k1 = kb - 1
    half = 0.5 * voxel
    hdiag = half * 1.7320508
    lo = cap_lo_in[0] - wp.vec3(ssm_reach + hdiag)
    hi = cap_hi_in[0] + wp.vec3(ssm_reach + hdiag)
    # Margin test (robot): a capsule is tested only where the voxel meets its envelope box grown by the margin.
    extra = pad + RASTER_EPS + fstate_in[F_MARGIN]
    n_vox = dims[0] * dims[1] * dims[2]
    for bit in range(32):
        if (word >> wp.uint32(bit)) & wp.uint32(1) != wp.uint32(0):
            v = w * 32 + bit
            if v < n_vox:
                best_dyn = int(NO_INDEX)
                best_static = int(NO_INDEX)
                ix = v % dims[0]
                iy = (v // dims[0]) % dims[1]
                iz = v // (dims[0] * dims[1])
                cell = origin + wp.vec3(float(ix), float(iy), float(iz)) * voxel
                bc = cell + wp.vec3(half)
                bh = wp.vec3(half)
                if narrow != 0:
                    m = wp.uint32(0)
                    for s in range(bits_in.shape[0]):
                        if (bits_in[s, w] >> wp.uint32(bit)) & wp.uint32(1) != wp.uint32(0):
                            m = m | extent_in[s, v]
                    sx = _axis_span(m & wp.uint32(0xFF))
                    sy = _axis_span((m >> wp.uint32(8)) & wp.uint32(0xFF))
                    sz = _axis_span((m >> wp.uint32(16)) & wp.uint32(0xFF))
                    blo = cell + wp.vec3(sx[0], sy[0], sz[0]) * (voxel / 8.0)
                    bhi = cell + wp.vec3(sx[1], sy[1], sz[1]) * (voxel / 8.0)
                    bc = 0.5 * (blo + bhi)
                    bh = 0.5 * (bhi - blo)
                r = head[v]
                while r >= 0:
                    run = runs[r]
                    if run[1] >= k0:
                        cand = wp.max(run[0], k0)
                        best_static = wp.min(best_static, cand)
                        if cand <= k1 and cand * KEY_CAPS < best_dyn:
                            if narrow != 0:
                                k_to = wp.min(wp.min(run[1], k1), best_dyn // KEY_CAPS)
                                e = _first_exact(cand, k_to, bc, bh, inst_a, inst_b, inst_r, seg_begin, n_caps)
                                best_dyn = wp.min(best_dyn, e)
                            else:
                                best_dyn = wp.min(best_dyn, cand * KEY_CAPS + (KEY_CAPS - 1))
                    r = run[2]
                if robot != 0:
                    blo2 = bc - bh
                    bhi2 = bc + bh
                    for ci in range(n_caps):
                        lo_c = env_lo[ci] - wp.vec3(extra)
                        hi_c = env_hi[ci] + wp.vec3(extra)
                        near = blo2[0] <= hi_c[0] and bhi2[0] >= lo_c[0] and blo2[1] <= hi_c[1]
                        near = near and bhi2[1] >= lo_c[1] and blo2[2] <= hi_c[2] and bhi2[2] >= lo_c[2]
                        if near:
                            k_to = wp.min(kb, best_dyn // KEY_CAPS)
                            e = _first_margin(k0, k_to, n_samples, bc, bh, ci, n_caps, sample_a, sample_b, sample_r,
                                              seg_travel, extra)  # fmt: skip
                            best_dyn = wp.min(best_dyn, e)
                if best_static < NO_INDEX:
                    wp.atomic_min(hits_out, H_STATIC, best_static)
                if best_dyn < NO_INDEX:
                    wp.atomic_min(hits_out, H_DYN, best_dyn)
                    wp.atomic_add(hits_out, H_COUNT, 1)
                    if write_hits != 0:
                        wp.atomic_or(hit_bits_out, w, wp.uint32(1) << wp.uint32(bit))
                if ssm_reach > 0.0:
                    c = cell + wp.vec3(half)
                    inside = c[0] >= lo[0] and c[1] >= lo[1] and c[2] >= lo[2]
                    inside = inside and c[0] <= hi[0] and c[1] <= hi[1] and c[2] <= hi[2]
                    if inside:
                        dmin = float(_FAR)
                        for k in range(n_caps):
                            dk = wp.sqrt(point_segment_dist2(c, cap_a_in[k], cap_b_in[k])) - cap_r_in[k] - hdiag
                            dmin = wp.min(dmin, dk)
                        wp.atomic_min(min_dist_out, 0, wp.max(dmin, 0.0))


class CollisionBuffers:
    """Device outputs of one collision check: hits ``(4,)`` int32, min distance ``(1,)``, hit bitmap."""

    def __init__(self, n_words: int, device: str):
        warp_module()  # Warp is initialized (quietly) at first use, never at import
        self.hits = wp.zeros(N_HITS, dtype=wp.int32, device=device)
        self.min_dist = wp.zeros(1, dtype=float, device=device)
        self.hit_bits = wp.zeros(n_words, dtype=wp.uint32, device=device)
        self._init_hits = wp.array(np.array([NO_INDEX, NO_INDEX, 0, 0], np.int32), dtype=wp.int32, device=device)
        self._init_dist = wp.array(np.array([_FAR], np.float32), dtype=float, device=device)
        self.no_margin = wp.zeros(N_FSTATE, dtype=float, device=device)  # for calls without a window state
        self.env_lo = wp.zeros(KEY_CAPS, dtype=wp.vec3, device=device)
        self.env_hi = wp.zeros(KEY_CAPS, dtype=wp.vec3, device=device)

    def reset(self, hit_bits: bool = False) -> None:
        """Initialize for a new check (capturable: device-to-device copies and a memset)."""
        wp.copy(self.hits, self._init_hits)
        wp.copy(self.min_dist, self._init_dist)
        if hit_bits:
            self.hit_bits.zero_()


def check_collision(
    sweep: TrajectorySweep,
    occ: Occupancy,
    istate: wp.array,
    capsules: WorldCapsules,
    out: CollisionBuffers,
    ssm_reach: float = 0.0,
    record_hits: bool = False,
    narrow: bool = True,
    fstate: wp.array | None = None,
    robot: bool | None = None,
    pad: float | None = None,
) -> None:
    """Launch the collision + separation check (no host synchronization; results stay in ``out``).

    Args:
        sweep: The trajectory sweep (run lists, sample capsules).
        occ: World occupancy (all sensors are OR-ed).
        istate: The window state of :mod:`._swept` (``k_cur``, ``k_end`` set by the window kernels).
        capsules: Capsules at the current ``q`` (row 0 is used).
        out: Result buffers (reset here).
        ssm_reach: Outermost SSM zone radius (m); 0 skips the separation distance.
        record_hits: Also mark the colliding voxels in ``out.hit_bits``.
        narrow: Refine candidates with the exact capsule test against the voxels' sub-voxel boxes.
        fstate: The window's float state (its spatial margin); needed for the margin test.
        robot: ``protect="robot"``: the window is the braking envelope and the margin test runs (default:
            when ``fstate`` is given).
        pad: How far the robot may be from its path (m; default the sweep's ``path_tolerance``).

    Raises:
        ValueError: Mismatched grids/devices, a bad ``ssm_reach``/``pad``, or ``robot`` without ``fstate``.
    """
    if occ.grid != sweep.grid:
        raise ValueError("occupancy and sweep must use the same VoxelGrid")
    robot = fstate is not None if robot is None else bool(robot)
    if robot and fstate is None:
        raise ValueError("the margin test (robot=True) needs the window's fstate")
    if fstate is None:
        fstate = out.no_margin
    if not 0 <= finite_scalar(ssm_reach, "ssm_reach", "a distance in [0, 10] m") <= 10:
        raise ValueError(f"ssm_reach = {ssm_reach!r}: expected a distance in [0, 10] m")
    pad = sweep.path_tolerance if pad is None else pad
    if not 0 <= finite_scalar(pad, "pad", "a path deviation in [0, 1] m") <= 1:
        raise ValueError(f"pad = {pad!r}: expected a path deviation in [0, 1] m")
    d = sweep.device.warp
    out.reset(record_hits)
    origin, voxel, dims = sweep.grid.wp_params()
    sc = sweep.sample_capsules
    if robot:
        wp.launch(_envelope_aabb_kernel, dim=capsules.n_caps,
                  inputs=[sweep.n_samples, sc.a, sc.b, sc.r, sweep.seg_travel_dev, capsules.n_caps, istate],
                  outputs=[out.env_lo, out.env_hi], device=d)  # fmt: skip
    wp.launch(
        _collision_kernel,
        dim=sweep.grid.n_words,
        inputs=[sweep.head, sweep.runs, sweep.n_samples, origin, voxel, dims, sweep.inst_a, sweep.inst_b, sweep.inst_r,
                sweep.seg_begin_dev, sc.a, sc.b, sc.r, sweep.seg_travel_dev, out.env_lo, out.env_hi, int(narrow),
                int(robot), float(pad), occ.bits, occ.extent, istate, fstate, capsules.a, capsules.b, capsules.r,
                capsules.lo, capsules.hi, capsules.n_caps, float(ssm_reach), int(record_hits)],
        outputs=[out.hits, out.min_dist, out.hit_bits],
        device=d,
    )  # fmt: skip
