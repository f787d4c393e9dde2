"""Voxelization (points and depth images) vs a NumPy brute force: occupancy bits, sub-voxel extents, counters.

The reference mirrors the kernel's float32 operation order, so on the CPU the comparison is bit-exact for
any rigid pose. On CUDA the compiler may fuse multiply-adds, so there the poses are restricted to axis
permutations with dyadic translations (every product exact, the transform exact) and stay bit-exact.
"""

from __future__ import annotations

import numpy as np
import pytest

from safety_gpu import COUNTERS, Intrinsics, Occupancy, RobotVolume, VoxelGrid, voxelize_depth, voxelize_points

GRID = VoxelGrid(origin=(-0.6, -0.4, -0.2), voxel_size=0.02, dims=(60, 40, 30))


def _pose(rng, exact: bool) -> np.ndarray:
    T = np.eye(4)
    if exact:
        P = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], 3)
        T[:3, :3] = P * np.sign(np.linalg.det(P))
        T[:3, 3] = rng.integers(-8, 8, 3) / 16.0
    else:
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        T[:3, :3] = q * np.sign(np.linalg.det(q))
        T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def ref_mark(grid: VoxelGrid, x: np.ndarray):
    """World points (float32) → (sorted occupied voxels, extent words per voxel, in-grid mask)."""
    o = np.array(grid.origin, np.float32)
    s = np.float32(grid.voxel_size)
    t = (x - o) / s
    f = np.floor(t)
    inside = np.all((f >= 0) & (f < np.array(grid.dims, np.float32)), axis=1)
    fi = f[inside].astype(np.int64)
    v = fi[:, 0] + grid.dims[0] * (fi[:, 1] + grid.dims[1] * fi[:, 2])
    e = np.minimum(((t[inside] - f[inside]) * np.float32(8.0)).astype(np.int64), 7)
    words = np.zeros(grid.n_voxels, np.uint32)
    np.bitwise_or.at(words, v, ((1 << e[:, 0]) | (1 << (8 + e[:, 1])) | (1 << (16 + e[:, 2]))).astype(np.uint32))
    return np.unique(v), words, inside


def transform32(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The kernel's float32 transform, left to right."""
    T = T.astype(np.float32)
    return np.stack([T[i, 0] * p[:, 0] + T[i, 1] * p[:, 1] + T[i, 2] * p[:, 2] + T[i, 3] for i in range(3)], axis=1)


def _cloud(rng, n: int) -> np.ndarray:
    g = GRID
    lo, hi = np.array(g.origin), np.array(g.upper)
    p = rng.uniform(lo - 0.1, hi + 0.1, (n, 3))
    # Exact lattice planes, the origin, the upper corner, just below the origin (floor → -1: out of grid).
    k = rng.integers(0, 60, (n // 4, 3))
    p[: n // 4] = np.float32(lo) + k.astype(np.float32) * np.float32(g.voxel_size)
    p[n // 4 : n // 4 + 3] = [lo, hi, lo - 1e-7]
    p[-200:-100] = np.nan
    p[-100:-50] = np.inf
    p[-50:, 1] = -np.inf
    return p.astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_points_bit_exact(device, seed):
    rng = np.random.default_rng(seed)
    p = _cloud(rng, 20000)
    T = _pose(rng, exact=device.is_cuda or seed == 0)
    occ = Occupancy(GRID, 2, device)
    voxelize_points(occ, p, T, sensor=1)
    finite = np.isfinite(p).all(1)
    vox, words, inside = ref_mark(GRID, transform32(T, p[finite]))
    np.testing.assert_array_equal(occ.occupied(1), vox, err_msg="occupied voxels differ from the brute force")
    np.testing.assert_array_equal(occ.extent.numpy()[1], words, err_msg="sub-voxel extents differ")
    assert occ.occupied(0).size == 0, "sensor rows must stay separate"
    c = occ.counts(1)
    assert c["rejected_nonfinite"] == int((~finite).sum()) == 200, c
    assert c["out_of_grid"] == int((~inside).sum()) and c["voxelized"] == int(inside.sum()), c
    assert sum(c.values()) == len(p), c


def test_points_exact_boundaries_and_negative(device):
    g = GRID
    o = np.array(g.origin, np.float32)
    s = np.float32(g.voxel_size)
    up = np.array(g.upper, np.float32)
    pts = np.array([o, o - np.float32(1e-6), up, up - np.float32(1e-6), o + s, [np.nan, 0, 0], [0, 0, np.inf]],
                   np.float32)  # fmt: skip
    occ = Occupancy(g, 1, device)
    voxelize_points(occ, pts)
    vox, _, inside = ref_mark(g, pts[:5])
    np.testing.assert_array_equal(occ.occupied(0), vox)
    np.testing.assert_array_equal(inside, [True, False, False, True, True], err_msg="floor, not truncation")
    assert occ.counts(0)["rejected_nonfinite"] == 2 and occ.counts(0)["out_of_grid"] == 2


@pytest.mark.parametrize("dtype", ["float32", "uint16"])
def test_depth_bit_exact(device, dtype):
    rng = np.random.default_rng(7)
    intr = Intrinsics(64, 48, 50.0, 52.0, 31.5, 23.25)
    T = _pose(rng, exact=device.is_cuda)
    T[:3, 3] = [0.125, -0.0625, 0.0]
    z = rng.uniform(0.0, 1.2, (48, 64)).astype(np.float32)
    if dtype == "uint16":
        depth, scale = (z * 1000).astype(np.uint16), 0.001
        depth[0, :5], depth[4, :6] = 0, 20
    else:
        depth, scale = z.copy(), 1.0
        depth[0, :5], depth[1, :4], depth[2, :3], depth[3, :2], depth[4, :6] = 0.0, np.nan, np.inf, -0.5, 0.02
    zf = depth.astype(np.float32) * np.float32(scale)
    occ = Occupancy(GRID, 1, device)
    voxelize_depth(occ, depth, intr, T, depth_scale=scale, min_range=0.05, max_range=1.1)
    rows, cols = np.mgrid[0:48, 0:64]
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(zf) | (zf < 0)
        zero = zf == 0
        out_rng = ~bad & ~zero & ((zf < np.float32(0.05)) | (zf > np.float32(1.1)))
    ok = ~bad & ~zero & ~out_rng
    zz, rr, cc = zf[ok], rows[ok].astype(np.float32), cols[ok].astype(np.float32)
    fx, fy, cx, cy = (np.float32(v) for v in intr.as_vec4())
    p = np.stack([(cc - cx) * zz / fx, (rr - cy) * zz / fy, zz], axis=1)
    vox, words, inside = ref_mark(GRID, transform32(T, p))
    np.testing.assert_array_equal(occ.occupied(0), vox, err_msg="depth voxelization differs from the brute force")
    np.testing.assert_array_equal(occ.extent.numpy()[0], words, err_msg="depth sub-voxel extents differ")
    expect = {"voxelized": int(inside.sum()), "rejected_nonfinite": int(bad.sum()), "out_of_grid": int((~inside).sum()),
              "self_removed": 0, "no_return": int(zero.sum()), "out_of_range": int(out_rng.sum())}  # fmt: skip
    assert occ.counts(0) == expect
    assert expect["no_return"] >= 5 and expect["out_of_range"] >= 6


def test_self_removal_matches_brute_force(device, kr10):
    rng = np.random.default_rng(3)
    vol = RobotVolume(kr10, device)
    caps = vol.world_capsules_q(np.array([0.3, -1.2, 1.5, 0.2, 1.0, 0.4]))
    a, b, r = (x[0].astype(np.float64) for x in caps.numpy())
    grid = VoxelGrid((-1.6, -1.6, -0.2), 0.02, (160, 160, 110))
    lo, hi = np.minimum(a, b).min(0) - 0.2, np.maximum(a, b).max(0) + 0.2
    pts = rng.uniform(lo, hi, (40000, 3)).astype(np.float32)
    margin = 0.01
    occ = Occupancy(grid, 1, device)
    voxelize_points(occ, pts, self_capsules=caps, margin=margin)
    p = pts.astype(np.float64)
    d = np.full(len(p), np.inf)
    for k in range(len(r)):
        ab = b[k] - a[k]
        u = np.clip(((p - a[k]) @ ab) / max(ab @ ab, 1e-300), 0, 1)
        d = np.minimum(d, np.linalg.norm(p - (a[k] + u[:, None] * ab), axis=1) - r[k] - margin)
    tie = np.abs(d) < 1e-5  # float32 rounding band, stated tolerance
    assert tie.sum() < 5 and (d <= 0).sum() > 1000
    keep, _, _ = ref_mark(grid, pts[(d > 0) & ~tie])
    maybe, _, _ = ref_mark(grid, pts[tie])
    got = occ.occupied(0)
    np.testing.assert_array_equal(np.setdiff1d(keep, got), [], err_msg="kept points missing")
    np.testing.assert_array_equal(np.setdiff1d(got, np.union1d(keep, maybe)), [], err_msg="robot points not removed")
    assert abs(occ.counts(0)["self_removed"] - int((d <= 0).sum())) <= int(tie.sum())


def test_clear_one_sensor_keeps_the_other(device):
    rng = np.random.default_rng(4)
    occ = Occupancy(GRID, 2, device)
    a = rng.uniform(-0.5, 0.5, (500, 3)).astype(np.float32)
    voxelize_points(occ, a, sensor=0)
    voxelize_points(occ, a + 0.1, sensor=1)
    before, ext1 = occ.occupied(1), occ.extent.numpy()[1].copy()
    occ.clear(0)
    assert occ.occupied(0).size == 0 and not occ.extent.numpy()[0].any()
    np.testing.assert_array_equal(occ.occupied(1), before)
    np.testing.assert_array_equal(occ.extent.numpy()[1], ext1)
    assert sum(occ.counts(0).values()) == 0 and set(occ.counts(1)) == set(COUNTERS)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((5, 2))}, r"points must be a numeric \(N, 3\)"),
        ({"points": "abc"}, "points must be a numeric"),
        ({"T_world_sensor": np.ones((4, 4))}, "T_world_sensor"),
        ({"T_world_sensor": np.diag([1, 1, -1, 1.0])}, r"det \+1"),
        ({"sensor": 3}, "sensor = 3"),
        ({"self_capsules": "x"}, "self_capsules must be WorldCapsules"),
    ],
)
def test_bad_points_raise(kwargs, match):
    occ = Occupancy(GRID, 1, "cpu")
    args = {"points": np.zeros((5, 3), np.float32), **kwargs}
    pts = args.pop("points")
    with pytest.raises(ValueError, match=match):
        voxelize_points(occ, pts, **args)


def test_bad_depth_grid_intrinsics_raise():
    occ = Occupancy(GRID, 1, "cpu")
    intr = Intrinsics(8, 6, 5.0, 5.0, 4.0, 3.0)
    with pytest.raises(ValueError, match=r"shape \(height, width\) = \(6, 8\)"):
        voxelize_depth(occ, np.zeros((8, 6), np.float32), intr, np.eye(4))
    with pytest.raises(ValueError, match="dtype int32"):
        voxelize_depth(occ, np.zeros((6, 8), np.int32), intr, np.eye(4))
    with pytest.raises(ValueError, match="max_range > min_range"):
        voxelize_depth(occ, np.zeros((6, 8), np.float32), intr, np.eye(4), min_range=2.0, max_range=1.0)
    with pytest.raises(ValueError, match="grid.voxel_size"):
        VoxelGrid((0, 0, 0), -1.0, (2, 2, 2))
    with pytest.raises(ValueError, match="grid.dims"):
        VoxelGrid((0, 0, 0), 0.1, (2, 0, 2))
    with pytest.raises(ValueError, match="intrinsics.fx"):
        Intrinsics(8, 6, 0.0, 5.0, 4.0, 3.0)


def _box_excess(grid: VoxelGrid, occ: Occupancy, x64: np.ndarray) -> float:
    """Largest distance (m, float64) from a true point to the nearest occupied sub-voxel box.

    The collision narrow phase tests these boxes with capsules inflated by RASTER_EPS, so every true point must
    lie within RASTER_EPS of some box (the kernel may put a point that sits on a voxel face into its neighbour).
    """
    from safety_gpu import subvoxel_box

    o, s, dims = np.asarray(grid.origin), grid.voxel_size, np.array(grid.dims)
    ijk = np.floor((x64 - o) / s).astype(np.int64)
    occupied = occ.occupied(0)
    words = occ.extent.numpy()[0]
    best = np.full(len(x64), np.inf)
    for shift in np.ndindex(3, 3, 3):
        w3 = ijk + np.array(shift) - 1
        ok = np.all((w3 >= 0) & (w3 < dims), axis=1)
        w = w3[:, 0] + dims[0] * (w3[:, 1] + dims[1] * w3[:, 2])
        ok &= np.isin(w, occupied)
        lo, hi = subvoxel_box(grid, w[ok], words[w[ok]])
        e = np.maximum(np.maximum(lo - x64[ok], x64[ok] - hi), 0.0).max(axis=1)
        best[ok] = np.minimum(best[ok], e)
    return float(best.max())


def _far_trial(rng, corner: float) -> float:
    g = VoxelGrid(origin=(corner - 0.8, -0.4, -0.2), voxel_size=0.02, dims=(40, 40, 30))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = (corner - 0.4, 0.0, 0.1)
    x_world = rng.uniform(np.array(g.origin) + 1e-3, np.array(g.upper) - 1e-3, (20000, 3))
    p32 = ((x_world - T[:3, 3]) @ T[:3, :3]).astype(np.float32)  # sensor-frame points as a sensor sends them
    x64 = p32.astype(np.float64) @ T[:3, :3].T + T[:3, 3]  # their true world positions
    occ = Occupancy(g, 1, "cpu")
    voxelize_points(occ, p32, T)
    return _box_excess(g, occ, x64)


def test_far_grid_rejected_and_float32_within_margin_at_the_limit(monkeypatch):
    """A grid is accepted only where float32 rounding keeps every point inside its sub-voxel box + RASTER_EPS.

    Reference: the true (float64) world position of each float32 sensor point under the float64 pose, against
    the float64 box of the voxel the kernel put it in.
    """
    from safety_gpu import RASTER_EPS

    with pytest.raises(ValueError, match="float32 rounding"):
        VoxelGrid(origin=(2000.0, 0.0, 0.0), voxel_size=0.02, dims=(50, 50, 50))  # the 2 km origin
    with pytest.raises(ValueError, match="float32 rounding"):
        VoxelGrid(origin=(-1.0, -1.0, 0.0), voxel_size=0.02, dims=(2000, 100, 100))  # extent 39 m
    rng = np.random.default_rng(7)
    worst = max(_far_trial(rng, corner) for corner in (2.0, 10.0, 19.5))  # grids up to just inside the limit
    assert worst <= RASTER_EPS, f"a point lies {worst:.3g} m outside its sub-voxel box (margin {RASTER_EPS:g} m)"
    # The check has teeth: with the limit lifted, a 2 km grid puts points farther than the margin from every box.
    import safety_gpu._grid as _grid

    monkeypatch.setattr(_grid, "RASTER_EPS", 1.0)
    assert _far_trial(rng, 2000.0) > RASTER_EPS
    monkeypatch.undo()
    far = np.eye(4)
    far[:3, 3] = (500.0, 0.0, 0.0)  # a sensor pose off by 500 m: its own rounding breaks the margin
    with pytest.raises(ValueError, match="translation"):
        voxelize_points(Occupancy(GRID, 1, "cpu"), np.zeros((3, 3), np.float32), far)
