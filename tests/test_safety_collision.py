"""Collision check vs a brute force: every world voxel vs every capsule at every sub-sample of every segment.

The brute force recomputes everything the monitor decides, independently of the kernels: the window
(Eq 5.2 + path length, or the braking envelope), the sub-voxel boxes of the occupied voxels from the raw
points, and for every (voxel, capsule instance) pair the exact segment–box distance by ternary search in
float64; for ``protect="robot"`` also every (voxel, capsule, envelope sample) against the ``S_d`` margin (no
culling). Scenes with a pair within 1e-5 m of a decision threshold (float32 ties) are redrawn.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cfw_learn import load_kr10
from safety_gpu import (
    RASTER_EPS,
    MonitorConfig,
    RobotVolume,
    SafetyMonitor,
    SeparationParams,
    SSMZones,
    TrajectorySweep,
    VoxelGrid,
)

GRID = VoxelGrid((-1.6, -1.6, -0.2), 0.03, (107, 107, 74))
SEP = SeparationParams(separation_m=0.10, reaction_time_s=0.02, stopping_time_s=0.1, protect="tcp", accel_bound_mps2=0)
SEP_ROBOT = SeparationParams(separation_m=0.10, reaction_time_s=0.02, stopping_time_s=0.1, accel_bound_mps2=0)
TOL, PAD = 0.01, 0.002


@pytest.fixture(scope="module")
def setup():
    model = load_kr10("drill")
    vol = RobotVolume(model, "cpu")
    rng = np.random.default_rng(11)
    q0 = np.array([-0.5, -1.3, 1.5, 0.0, 1.2, 0.0])
    steps = rng.uniform(-0.06, 0.06, (9, 6)) + np.array([0.12, 0.0, 0.0, 0.0, 0.0, 0.05])
    path = np.concatenate([[q0], q0 + np.cumsum(steps, axis=0)])
    sweep = TrajectorySweep(GRID, vol, path, tol=TOL, path_tolerance=PAD)
    return model, vol, sweep


def _box_dist(a, b, lo, hi):
    """Exact (ternary search, float64) distance between segments a–b and boxes [lo, hi]: broadcasting."""
    c, h = (lo + hi) / 2, (hi - lo) / 2
    u0, u1 = np.zeros(np.broadcast_shapes(a.shape[:-1], c.shape[:-1])), None
    u1 = np.ones_like(u0)

    def f(u):
        p = a + u[..., None] * (b - a)
        return np.linalg.norm(np.maximum(np.abs(p - c) - h, 0), axis=-1)

    lo_u, hi_u = u0, u1
    for _ in range(55):
        m1, m2 = lo_u + (hi_u - lo_u) / 3, hi_u - (hi_u - lo_u) / 3
        left = f(m1) <= f(m2)
        hi_u, lo_u = np.where(left, m2, hi_u), np.where(left, lo_u, m1)
    return np.minimum(f((lo_u + hi_u) / 2), np.minimum(f(u0), f(u1)))


def _voxel_boxes(points):
    """Occupied voxels and the boxes of their points at 1/8 voxel (float32 mirror of the kernel)."""
    o, s = np.array(GRID.origin, np.float32), np.float32(GRID.voxel_size)
    t = (points - o) / s
    f = np.floor(t)
    inside = np.all((f >= 0) & (f < np.array(GRID.dims)), axis=1)
    t, f = t[inside], f[inside]
    e = np.minimum(((t - f) * np.float32(8)).astype(int), 7)
    fi = f.astype(np.int64)
    v = fi[:, 0] + GRID.dims[0] * (fi[:, 1] + GRID.dims[1] * fi[:, 2])
    uv, inv = np.unique(v, return_inverse=True)
    lo8 = np.full((len(uv), 3), 8)
    hi8 = np.full((len(uv), 3), -1)
    np.minimum.at(lo8, inv, e)
    np.maximum.at(hi8, inv, e)
    corner = np.array(GRID.origin) + GRID.voxel_size * np.stack(
        [uv % GRID.dims[0], (uv // GRID.dims[0]) % GRID.dims[1], uv // (GRID.dims[0] * GRID.dims[1])], 1
    )
    return uv, corner + lo8 * GRID.voxel_size / 8, corner + (hi8 + 1) * GRID.voxel_size / 8, corner


def _instances(vol, q0, q1):
    """Sub-sample capsules of one segment (the bound of docs/SAFETY.md, recomputed here)."""
    L = float(np.abs(q1 - q0) @ vol.lever_arms)
    m = max(1, math.ceil(L / (2 * TOL) - 1e-12))
    delta = L / (2 * m)
    cfg = q0 + (np.arange(m + 1) / m)[:, None] * (q1 - q0)
    a, b, _ = vol.world_capsules_q(cfg).numpy()
    r = np.tile(vol.radius, m + 1) + delta + PAD + RASTER_EPS
    return a.reshape(-1, 3).astype(np.float64), b.reshape(-1, 3).astype(np.float64), r


def _window(model, vol, sweep, q, qd, robot: bool = False):
    """Locate (nearest segment by the lever-arm deviation), Eq 5.2 and the path-length window / envelope."""
    P = sweep.q_path
    dq = P[1:] - P[:-1]
    lam = np.clip(((q - P[:-1]) * dq).sum(1) / (dq * dq).sum(1), 0, 1)
    dev = (np.abs(q - (P[:-1] + lam[:, None] * dq)) * vol.lever_arms).sum(1)
    key = np.floor(np.minimum(dev, 2000.0) * 1e6)  # the kernel's 1 µm quantization; ties → first segment
    k = int(np.flatnonzero(key == key.min())[0])
    if np.sort(key)[1] - key.min() < 3 and np.argsort(key)[1] != k:  # float32 could pick the neighbour
        return None
    s_cur = sweep.s[k] + lam[k] * (sweep.s[k + 1] - sweep.s[k])
    _, J = vol.kin.fk_jacobian(q)
    v = float(np.linalg.norm(J.numpy()[:3] @ qd))
    T = SEP.reaction_time_s + SEP.stopping_time_s
    S_v = v * T + SEP.separation_m
    if robot:
        ahead = (i for i in range(k + 1, sweep.n_samples) if sweep.s[i] - s_cur > v * T)
        k_end = next(ahead, sweep.n_samples - 1)
        near = [abs(sweep.s[i] - s_cur - v * T) < 1e-5 for i in range(k + 1, sweep.n_samples)]
        if any(near):  # float32 tie at the envelope end
            return None
    else:
        k_end = next((i for i in range(k + 1, sweep.n_samples) if sweep.s[i] - s_cur >= S_v), sweep.n_samples - 1)
    return k, k_end, s_cur, S_v, v


def test_collision_equals_brute_force(setup):
    model, vol, sweep = setup
    cfg = MonitorConfig(separation=SEP, ssm=SSMZones((1.0,), (0.5,)), self_filter=False, max_sensor_age_s=1.0)
    mon = SafetyMonitor(sweep, 1, cfg)
    inst = [_instances(vol, sweep.q_path[k], sweep.q_path[k + 1]) for k in range(sweep.n_segments)]
    rng = np.random.default_rng(5)
    outcomes, scenes = {"hit": 0, "clear": 0}, 0
    while scenes < 24:
        k = int(rng.integers(0, sweep.n_segments - 2))
        lam = float(rng.uniform(0, 1))
        q = sweep.q_path[k] + lam * (sweep.q_path[k + 1] - sweep.q_path[k])
        qd = (sweep.q_path[k + 1] - sweep.q_path[k]) * rng.uniform(0, 8)
        # Points around the robot's capsules further along the path, some inside, most outside.
        j = int(rng.integers(k, sweep.n_samples))
        a, b, r = vol.world_capsules_q(sweep.q_path[j]).numpy()
        c = int(rng.integers(0, vol.n_caps))
        centre = a[0, c] + rng.uniform(0, 1) * (b[0, c] - a[0, c]) + rng.normal(0, 0.25 * (scenes % 2), 3)
        pts = (centre + rng.normal(0, 0.08, (int(rng.integers(5, 40)), 3))).astype(np.float32)
        pts = np.concatenate([pts, rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 1.8], (20, 3)).astype(np.float32)])
        uv, blo, bhi, corner = _voxel_boxes(pts)
        w = _window(model, vol, sweep, q, qd)
        if w is None:
            continue
        k0, k_end, s_cur, S_v, v = w
        # Brute force: first segment (window and static) whose capsules meet a voxel's point box / cube.
        first_dyn = first_static = None
        ties = False
        for kk in range(k0, sweep.n_segments):
            A, B, R = inst[kk]
            d_box = _box_dist(A[None], B[None], blo[:, None], bhi[:, None]) - R[None]
            d_cube = _box_dist(A[None], B[None], corner[:, None], corner[:, None] + GRID.voxel_size) - R[None]
            ties |= bool((np.abs(d_box) < 1e-5).any() or (np.abs(d_cube) < 1e-5).any())
            if first_dyn is None and kk < k_end and (d_box <= 0).any():
                first_dyn = kk
            if first_static is None and (d_cube <= 0).any():
                first_static = kk
            if first_static is not None and (first_dyn is not None or kk >= k_end):
                break
        if ties:
            continue
        t = 0.1 * scenes
        mon.reset()  # the scenes jump along the path; the monitor otherwise never searches behind itself
        assert mon.update_points(0, pts, np.eye(4), t, q)
        res = mon.check(q, qd, t)
        err = f"scene {scenes}: window {res.window} vs {(k0, k_end)}, S_v {res.S_v} vs {S_v}"
        assert res.window == (k0, k_end), err
        np.testing.assert_allclose(res.S_v, S_v, rtol=1e-5, atol=1e-6, err_msg=err)
        np.testing.assert_allclose(res.v_R, v, rtol=1e-4, atol=1e-6, err_msg=err)
        np.testing.assert_allclose(res.path_position_m, s_cur, atol=2e-6, err_msg=err)
        assert res.first_hit_sample == first_dyn, err + f", hit {res.first_hit_sample} vs {first_dyn}"
        assert res.static_hit_sample == first_static, err + f", static {res.static_hit_sample} vs {first_static}"
        assert res.stop == (first_dyn is not None) and res.reason.value == ("collision_predicted" if first_dyn
                                                                           is not None else "clear"), err  # fmt: skip
        if first_dyn is not None:
            np.testing.assert_allclose(res.hit_distance_m, max(sweep.s[first_dyn] - s_cur, 0.0), atol=2e-6)
        # Separation: lower bound (centre distance − radius − half diagonal), clipped at 0.
        A, B, R = (x[0].astype(np.float64) for x in vol.world_capsules_q(q).numpy())
        centres = corner + GRID.voxel_size / 2
        ab = B - A
        u = np.clip(((centres[:, None] - A) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        dist = np.linalg.norm(centres[:, None] - (A + u[..., None] * ab), axis=-1) - R
        expect = max(float(dist.min()) - GRID.half_diagonal, 0.0)
        if expect < 1.0 - 0.02:
            np.testing.assert_allclose(res.min_separation_m, expect, atol=2e-5, err_msg=err)
        outcomes["hit" if first_dyn is not None else "clear"] += 1
        scenes += 1
    assert outcomes["hit"] >= 4 and outcomes["clear"] >= 4, outcomes


def test_robot_envelope_and_margin_equal_brute_force(setup):
    """protect="robot": the first envelope segment that meets a point box, or the first envelope sample at which
    any capsule (+ half its adjacent segments' lever-arm travel, the path pad, RASTER_EPS) comes within S_d of
    one — every voxel × every capsule × every sample, no culling."""
    model, vol, sweep = setup
    cfg = MonitorConfig(separation=SEP_ROBOT, ssm_enabled=False, self_filter=False, max_sensor_age_s=1.0)
    mon = SafetyMonitor(sweep, 1, cfg)
    inst = [_instances(vol, sweep.q_path[k], sweep.q_path[k + 1]) for k in range(sweep.n_segments)]
    A, B, R = (x.astype(np.float64) for x in vol.world_capsules_q(sweep.q_path).numpy())  # (N, K, 3), (N, K)
    L = np.abs(np.diff(sweep.q_path, axis=0)) @ vol.lever_arms
    h = 0.5 * np.maximum(np.r_[0.0, L], np.r_[L, 0.0])
    rng = np.random.default_rng(8)
    outcomes, scenes = {"envelope": 0, "margin": 0, "clear": 0}, 0
    while scenes < 16:
        k = int(rng.integers(0, sweep.n_segments - 3))
        lam = float(rng.uniform(0, 1))
        q = sweep.q_path[k] + lam * (sweep.q_path[k + 1] - sweep.q_path[k])
        qd = (sweep.q_path[k + 1] - sweep.q_path[k]) * rng.uniform(0, 8)
        j = int(rng.integers(k, sweep.n_samples))
        c = int(rng.integers(0, vol.n_caps))
        centre = 0.5 * (A[j, c] + B[j, c]) + rng.normal(0, 0.06 + 0.12 * (scenes % 3), 3)
        pts = (centre + rng.normal(0, 0.03, (int(rng.integers(3, 20)), 3))).astype(np.float32)
        uv, blo, bhi, corner = _voxel_boxes(pts)
        w = _window(model, vol, sweep, q, qd, robot=True)
        if w is None:
            continue
        k0, kb, s_cur, S_v, v = w
        env, ties = None, False
        for kk in range(k0, kb):
            Ai, Bi, Ri = inst[kk]
            d_box = _box_dist(Ai[None], Bi[None], blo[:, None], bhi[:, None]) - Ri[None]
            ties |= bool((np.abs(d_box) < 1e-5).any())
            if (d_box <= 0).any():
                env = kk
                break
        ks = np.arange(k0, kb + 1)
        d_m = _box_dist(A[ks][None], B[ks][None], blo[:, None, None], bhi[:, None, None])  # (V, S, K)
        d_m = d_m - (R[ks] + h[ks][:, None] + PAD + RASTER_EPS + SEP_ROBOT.separation_m)[None]
        ties |= bool((np.abs(d_m) < 1e-5).any())
        hit_s = np.flatnonzero((d_m <= 0).any(axis=(0, 2)))
        margin = int(ks[hit_s[0]]) if hit_s.size else None
        if ties:
            continue
        first = min(x for x in (env, margin, 10**9) if x is not None)
        first = None if first == 10**9 else first
        t = 0.1 * scenes
        mon.reset()
        assert mon.update_points(0, pts, np.eye(4), t, q)
        res = mon.check(q, qd, t)
        err = f"scene {scenes}: window {res.window} vs {(k0, kb)}, hit {res.first_hit_sample} vs {env} / {margin}"
        assert res.window == (k0, kb), err
        assert res.first_hit_sample == first, err
        assert res.stop == (first is not None), err
        if first is not None:
            assert res.hit_capsule in vol.names, err
        outcomes["clear" if first is None else "envelope" if first == env else "margin"] += 1
        scenes += 1
    assert min(outcomes.values()) >= 2, outcomes
