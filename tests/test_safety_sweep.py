"""Robot volume: lever-arm bound, exact conservative rasterization, gap-free sweeps, run lists vs bitmaps."""

from __future__ import annotations

import numpy as np
import pytest

from cfw_learn import load_kr10
from safety_gpu import RASTER_EPS, RobotVolume, TrajectorySweep, VoxelGrid, decode_bits, sweep_bits, sweep_instances
from safety_gpu._robot_volume import InstanceLayout, raster_launch

BIG = VoxelGrid((-1.8, -1.8, -1.3), 0.02, (180, 180, 170))


@pytest.fixture(scope="module")
def drill():
    return load_kr10("drill")


def _surface_samples(vol: RobotVolume, q0, q1, n: int, rng) -> np.ndarray:
    """``n`` random points on every capsule's surface at random τ of the joint line q0 → q1: ``(n·K, 3)``."""
    tau = rng.uniform(0.0, 1.0, n)
    cfg = q0 + tau[:, None] * (q1 - q0)
    a, b, r = vol.world_capsules_q(cfg).numpy()
    a, b, r = a.reshape(-1, 3).astype(np.float64), b.reshape(-1, 3).astype(np.float64), r.reshape(-1).astype(np.float64)
    m = len(r)
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    axis = b - a
    L = np.linalg.norm(axis, axis=1)
    ax = axis / np.where(L > 0, L, 1)[:, None]
    u = rng.uniform(0, 1, m)
    on_cyl = rng.uniform(size=m) < 0.7
    perp = d - (d * ax).sum(1, keepdims=True) * ax
    perp /= np.maximum(np.linalg.norm(perp, axis=1, keepdims=True), 1e-12)
    p_cyl = a + u[:, None] * axis + r[:, None] * perp
    # caps: a direction pointing away from the segment at its end
    s = np.sign((d * ax).sum(1))
    end = np.where((s >= 0)[:, None], b, a)
    p_cap = end + r[:, None] * d
    return np.where(on_cyl[:, None] & (L[:, None] > 0), p_cyl, p_cap)


def _index(grid: VoxelGrid, p: np.ndarray) -> np.ndarray:
    f = np.floor((p - np.array(grid.origin)) / grid.voxel_size).astype(np.int64)
    assert (f >= 0).all() and (f < np.array(grid.dims)).all(), "sample outside the test grid"
    return f[:, 0] + grid.dims[0] * (f[:, 1] + grid.dims[1] * f[:, 2])


def _bit(words: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (words[v >> 5] >> (v & 31).astype(np.uint32)) & 1


def test_lever_arm_bound_holds(drill):
    """``|Δx| ≤ Σ R_j |Δq_j|`` for every capsule end point, over random configurations and steps."""
    rng = np.random.default_rng(0)
    vol = RobotVolume(drill, "cpu")
    q0 = drill.random_q(3000, rng)
    dq = rng.uniform(-0.5, 0.5, q0.shape)
    a0, b0, _ = vol.world_capsules_q(q0).numpy()
    a1, b1, _ = vol.world_capsules_q(q0 + dq).numpy()
    bound = np.abs(dq) @ vol.lever_arms
    moved = np.maximum(np.linalg.norm(a1 - a0, axis=-1), np.linalg.norm(b1 - b0, axis=-1)).max(axis=1)
    assert (moved <= bound + 1e-6).all(), f"max ratio {np.max(moved / bound):.4f}"
    assert np.max(moved / bound) > 0.3, "the bound should not be absurdly loose"


def test_gap_free_sweep_1000_trajectories(drill):
    """1000 random one-segment trajectories × 100 random surface points per capsule: zero misses."""
    rng = np.random.default_rng(1)
    vol = RobotVolume(drill, "cpu")
    n_traj, chunk, misses, checked, tol = 1000, 100, 0, 0, 0.01
    for _ in range(0, n_traj, chunk):
        q0 = drill.random_q(chunk, rng, margin=0.1)
        q1 = q0 + rng.uniform(-0.05, 0.05, q0.shape)
        bits, inst, outside = sweep_bits(BIG, vol, np.stack([q0, q1], axis=1), tol=tol)
        assert not outside.any(), "choose a larger test grid"
        words = bits.numpy()
        for b in range(chunk):
            p = _surface_samples(vol, q0[b], q1[b], 100, rng)
            hit = _bit(words[b], _index(BIG, p))
            misses += int((hit == 0).sum())
            checked += hit.size
        assert inst.substeps.max() >= 5, "steps must be large enough that sub-stepping matters"
    assert checked == n_traj * 100 * vol.n_caps
    assert misses == 0, f"{misses} of {checked} surface samples outside the reserved voxels"


def test_without_substeps_the_check_finds_gaps(drill):
    """The same check on endpoint-only rasterization (no sub-steps, no inflation) does find misses."""
    rng = np.random.default_rng(2)
    vol = RobotVolume(drill, "cpu")
    q0 = drill.random_q(20, rng, margin=0.1)
    q1 = q0 + rng.uniform(-0.05, 0.05, q0.shape)
    inst = sweep_instances(vol, np.stack([q0, q1], axis=1), tol=1.0)  # L < 2 m: one sub-step, endpoints only
    import warp as wp

    assert (inst.substeps == 1).all()
    inst.r = wp.array(np.tile(vol.radius, 40).astype(np.float32) + np.float32(RASTER_EPS), dtype=float)
    lay = InstanceLayout(BIG, inst, "cpu")
    bits = wp.zeros((20, BIG.n_words), dtype=wp.uint32)
    d1 = wp.zeros(1, dtype=wp.int32)
    raster_launch(BIG, inst, lay, "bits", 0, inst.a.shape[0], "cpu",
                  [bits, d1, d1, wp.zeros(1, dtype=wp.vec3i), d1, d1, d1])  # fmt: skip
    words = bits.numpy()
    misses = sum(int((_bit(words[b], _index(BIG, _surface_samples(vol, q0[b], q1[b], 100, rng))) == 0).sum())
                 for b in range(20))  # fmt: skip
    assert misses > 0


def _seg_box_dist(a, b, c, half):
    """Exact-enough segment–cube distance by ternary search on the convex f(u) (independent of the kernel)."""
    lo, hi = np.zeros(len(c)), np.ones(len(c))

    def f(u):
        p = a + u[:, None] * (b - a)
        e = np.maximum(np.abs(p - c) - half, 0)
        return np.linalg.norm(e, axis=1)

    for _ in range(60):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = f(m1) <= f(m2)
        hi, lo = np.where(left, m2, hi), np.where(left, lo, m1)
    return np.minimum(f((lo + hi) / 2), np.minimum(f(lo * 0), f(lo * 0 + 1)))


def test_rasterization_equals_exact_cube_test(drill):
    """Reserved voxels = voxels whose cube meets a capsule (radius + δ + eps), up to a 1e-6 m tie band."""
    rng = np.random.default_rng(3)
    vol = RobotVolume(drill, "cpu")
    grid = VoxelGrid((-1.6, -1.6, -0.2), 0.04, (80, 80, 55))
    q = drill.random_q(2, rng, margin=0.3)
    q[:, 1], q[:, 2] = -1.2, 1.5  # keep it above the floor
    bits, inst, _ = sweep_bits(grid, vol, np.stack([q, q], axis=1), tol=0.01)
    words = bits.numpy()
    a, b, r = inst.a.numpy().astype(np.float64), inst.b.numpy().astype(np.float64), inst.r.numpy().astype(np.float64)
    batch = inst.batch.numpy()
    for t in range(2):
        got = set(decode_bits(words[t], grid.n_voxels).tolist())
        sel = np.flatnonzero(batch == t)
        lo = (np.minimum(a[sel], b[sel]) - r[sel, None]).min(0)
        hi = (np.maximum(a[sel], b[sel]) + r[sel, None]).max(0)
        ilo = np.floor((lo - grid.origin) / grid.voxel_size).astype(int)
        ihi = np.floor((hi - grid.origin) / grid.voxel_size).astype(int)
        ii = np.stack(np.meshgrid(*[np.arange(ilo[k], ihi[k] + 1) for k in range(3)], indexing="ij"), -1).reshape(-1, 3)
        v = ii[:, 0] + grid.dims[0] * (ii[:, 1] + grid.dims[1] * ii[:, 2])
        c = grid.centers(v)
        dmin = np.full(len(v), np.inf)
        for i in sel:
            dmin = np.minimum(dmin, _seg_box_dist(a[i], b[i], c, grid.voxel_size / 2) - r[i])
        want = set(v[dmin <= 0].tolist())
        ties = set(v[np.abs(dmin) < 1e-6].tolist())
        assert len(want) > 500
        assert (got ^ want) <= ties, f"{len(got - want)} extra, {len(want - got)} missing"


def test_trajectory_runs_equal_union_of_segment_bitmaps(drill):
    """The per-voxel run lists answer 'reserved by segments k0..k1' exactly like the union of bitmaps."""
    rng = np.random.default_rng(4)
    vol = RobotVolume(drill, "cpu")
    grid = VoxelGrid((-1.6, -1.6, -0.2), 0.04, (80, 80, 55))
    q0 = np.array([-0.6, -1.2, 1.5, 0.0, 1.1, 0.0])
    path = q0 + np.linspace(0, 1, 25)[:, None] * np.array([1.2, 0.2, -0.2, 0.5, 0.3, -1.0])
    path = np.concatenate([path, path[::-1][1:]])  # out and back: voxels with two runs
    sweep = TrajectorySweep(grid, vol, path, tol=0.01, path_tolerance=0.002)
    assert sweep.n_runs > sweep.n_swept, "the return leg must create second runs"
    segs = np.stack([path[:-1], path[1:]], axis=1)
    bits, _, _ = sweep_bits(grid, vol, segs, tol=0.01, pad=0.002)
    words = bits.numpy()
    for _ in range(12):
        k0 = int(rng.integers(0, sweep.n_segments))
        k1 = int(rng.integers(k0, sweep.n_segments))
        union = np.bitwise_or.reduce(words[k0 : k1 + 1], axis=0)
        np.testing.assert_array_equal(sweep.reserved_voxels(k0, k1), decode_bits(union, grid.n_voxels),
                                      err_msg=f"window {k0}..{k1}")  # fmt: skip
        assert sweep.reserved_count(k0, k1) == decode_bits(union, grid.n_voxels).size
    full = decode_bits(np.bitwise_or.reduce(words, axis=0), grid.n_voxels)
    assert full.size == sweep.n_swept
