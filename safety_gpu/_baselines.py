"""Reference implementations of one safety cycle in NumPy and in torch (benchmark baselines).

The same semantics as the Warp pipeline, written with whole-array operations: back-projection, self-removal,
floor voxelization with sub-voxel extents (min/max eighth per axis), the path location, Eq 5.2 window (or the
braking envelope and the ``S_d`` margin of every capsule at every envelope sample, ``protect="robot"``),
run-list broad phase and exact narrow phase, and the separation bound. A baseline keeps no history, so it runs
the steady state of a repeated cycle: the acceleration measured from the previous check is 0. One generic
implementation is written against a tiny array adapter (:class:`_NP` / :class:`_Torch`), so both baselines
compute the same thing; only the array library differs. Used by ``cfw safety bench`` (never in the safety path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ._camera import Intrinsics
from ._geometry import RASTER_EPS
from ._swept import TrajectorySweep

_INF = 2**31 - 1


class _NP:
    """NumPy adapter."""

    name = "numpy"
    f32, i64 = np.float32, np.int64

    def __init__(self, device=None):
        self.device = "cpu"

    def asarray(self, x, dtype=None):
        return np.asarray(x, dtype=dtype)

    def arange(self, n):
        return np.arange(n)

    def clip(self, x, lo, hi):
        return np.clip(x, lo, hi)

    def sort(self, x, axis=-1):
        return np.sort(x, axis=axis)

    def unique_inverse(self, x):
        return np.unique(x, return_inverse=True)

    def _reduce(self, ufunc, n, idx, val):
        order = np.argsort(idx, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(idx[order]) != 0])
        return ufunc.reduceat(val[order], starts) if n else val[:0]

    def scatter_min(self, n, idx, val):
        return self._reduce(np.minimum, n, idx, val)

    def scatter_max(self, n, idx, val):
        return self._reduce(np.maximum, n, idx, val)

    def numpy(self, x):
        return np.asarray(x)


class _Torch:
    """torch adapter (CPU or CUDA)."""

    name = "torch"
    f32, i64 = torch.float32, torch.int64

    def __init__(self, device="cpu"):
        self.device = torch.device(device)

    def asarray(self, x, dtype=None):
        return torch.as_tensor(x, dtype=dtype, device=self.device)

    def arange(self, n):
        return torch.arange(n, device=self.device)

    def clip(self, x, lo, hi):
        return torch.clamp(x, lo, hi)

    def sort(self, x, axis=-1):
        return torch.sort(x, dim=axis).values

    def unique_inverse(self, x):
        return torch.unique(x, return_inverse=True)

    def scatter_min(self, n, idx, val):
        out = torch.full((n,), 8, dtype=val.dtype, device=self.device)
        return out.scatter_reduce(0, idx, val, reduce="amin")

    def scatter_max(self, n, idx, val):
        out = torch.full((n,), -1, dtype=val.dtype, device=self.device)
        return out.scatter_reduce(0, idx, val, reduce="amax")

    def numpy(self, x):
        return x.detach().cpu().numpy()


def _seg_dist2(P, A, B):
    d = B - A
    L2 = (d * d).sum(-1)
    u = ((P - A) * d).sum(-1) / (L2 + (L2 == 0))
    u = u.clip(0, 1) if hasattr(u, "clip") else u
    q = A + u[..., None] * d
    return ((P - q) ** 2).sum(-1)


def _excess2(x, h):
    e = abs(x) - h
    return (e * (e > 0)) ** 2


def _segment_box_dist2(xp, a, b, h):
    """Exact squared segment–box distance, vectorized over leading dims (same algorithm as the kernel)."""
    d = b - a
    safe = abs(d) > 1e-20
    dd = d + (~safe) * 1.0
    bp = xp.clip(xp.sort(_cat(xp, [(h - a) / dd, (-h - a) / dd]) * _cat(xp, [safe, safe]), -1), 0.0, 1.0)
    zero = bp[..., :1] * 0
    t = xp.sort(_cat(xp, [zero, zero + 1.0, bp]), -1)

    def f(u):
        return _excess2(a + u[..., None] * d, h).sum(-1)

    best = f(t[..., 0]) + 0.0
    best = _min(best, f(t[..., -1]))
    for k in range(t.shape[-1] - 1):
        lo, hi = t[..., k], t[..., k + 1]
        m = 0.5 * (lo + hi)
        x = a + m[..., None] * d
        above, below = x > h, x < -h
        alpha = ((above | below) * d * d).sum(-1)
        beta = (above * (a - h) * d + below * (a + h) * d).sum(-1)
        u = xp.clip(-beta / (alpha + (alpha == 0)), 0.0, 1.0)
        u = _max(_min(u, hi), lo)
        u = m * (alpha == 0) + u * (alpha != 0)
        best = _min(best, f(u))
    return best


def _cat(xp, parts):
    return np.concatenate(parts, -1) if xp.name == "numpy" else torch.cat(parts, -1)


def _min(a, b):
    return np.minimum(a, b) if isinstance(a, np.ndarray) else torch.minimum(a, b)


def _max(a, b):
    return np.maximum(a, b) if isinstance(a, np.ndarray) else torch.maximum(a, b)


@dataclass
class BaselineResult:
    """What a baseline cycle decided (compared with the Warp monitor in the benchmark)."""

    stop: bool
    first_hit_sample: int | None
    n_occupied: int
    window: tuple[int, int]
    min_separation_m: float


class BaselineCycle:
    """A full safety cycle on whole arrays (NumPy or torch), sharing the sweep built by Warp.

    Args:
        sweep: The trajectory sweep (its run lists and instances are copied to the host/torch device).
        backend: ``"numpy"`` or ``"torch"``.
        device: torch device for the torch backend.
        config: The monitor config (separation, SSM, self-removal).
    """

    def __init__(self, sweep: TrajectorySweep, backend: str, device="cpu", config=None):
        from ._monitor import MonitorConfig

        self.xp = _NP() if backend == "numpy" else _Torch(device)
        self.cfg = config or MonitorConfig()
        xp, g = self.xp, sweep.grid
        self.sweep, self.grid = sweep, g
        self.head = xp.asarray(sweep.head.numpy().astype(np.int64))
        self.runs = xp.asarray(sweep.runs.numpy()[: max(sweep.n_runs, 1)].astype(np.int64))
        self.inst_a = xp.asarray(sweep.inst_a.numpy(), xp.f32)
        self.inst_b = xp.asarray(sweep.inst_b.numpy(), xp.f32)
        self.inst_r = xp.asarray(sweep.inst_r.numpy(), xp.f32)
        self.seg_begin = sweep.seg_begin_dev.numpy().astype(np.int64)
        self.q_path = sweep.q_path.astype(np.float32)
        self.s = sweep.s.astype(np.float32)
        self.lever = sweep.volume.lever_arms.astype(np.float32)
        sa, sb, sr = sweep.sample_capsules.numpy()  # (N, K, 3), (N, K, 3), (N, K)
        self.sample_a, self.sample_b, self.sample_r = (xp.asarray(x, xp.f32) for x in (sa, sb, sr))
        L = sweep.seg_travel.astype(np.float32)
        self.half_travel = 0.5 * np.maximum(np.r_[0.0, L], np.r_[L, 0.0]).astype(np.float32)  # per sample
        self.kin = sweep.volume.kin32
        self.volume = sweep.volume
        self.hint = 0

    def _capsules(self, frames: np.ndarray):
        v = self.volume
        T = frames[v.frame_index]
        a = np.einsum("kij,kj->ki", T[:, :3, :3], v.p0) + T[:, :3, 3]
        b = np.einsum("kij,kj->ki", T[:, :3, :3], v.p1) + T[:, :3, 3]
        return a.astype(np.float32), b.astype(np.float32), v.radius.astype(np.float32)

    def _points(self, depth, intr: Intrinsics, T, caps, depth_scale: float):
        xp = self.xp
        z = xp.asarray(depth).to(torch.float32) if xp.name == "torch" else np.asarray(depth, np.float32)
        z = z * np.float32(depth_scale)
        H, W = z.shape
        rows = xp.asarray(np.repeat(np.arange(H, dtype=np.float32), W))
        cols = xp.asarray(np.tile(np.arange(W, dtype=np.float32), H))
        z = z.reshape(-1)
        ok = (z > 0.05) & (z <= 10.0)
        z, rows, cols = z[ok], rows[ok], cols[ok]
        fx, fy, cx, cy = (np.float32(v) for v in intr.as_vec4())
        px, py = (cols - cx) * z / fx, (rows - cy) * z / fy
        T = np.asarray(T, np.float32)
        X = [T[i, 0] * px + T[i, 1] * py + T[i, 2] * z + T[i, 3] for i in range(3)]
        P = _stack(xp, X)
        a, b, r = (xp.asarray(x) for x in caps)
        keep = None
        for k in range(a.shape[0]):
            rr = r[k] + np.float32(self.cfg.self_margin_m)
            out = _seg_dist2(P, a[k], b[k]) > rr * rr
            keep = out if keep is None else keep & out
        return P[keep]

    def voxelize(self, P):
        """Unique occupied voxels and their sub-voxel boxes (min/max eighth per axis)."""
        xp, g = self.xp, self.grid
        o = xp.asarray(np.array(g.origin, np.float32))
        t = (P - o) / np.float32(g.voxel_size)
        f = t // 1.0
        dims = xp.asarray(np.array(g.dims))
        inside = ((f >= 0) & (f < dims)).all(-1)
        t, f = t[inside], f[inside]
        e = ((t - f) * 8.0).to(torch.int64) if xp.name == "torch" else ((t - f) * 8.0).astype(np.int64)
        e = e.clip(0, 7) if xp.name == "numpy" else e.clamp(0, 7)
        fi = f.to(torch.int64) if xp.name == "torch" else f.astype(np.int64)
        v = fi[:, 0] + g.dims[0] * (fi[:, 1] + g.dims[1] * fi[:, 2])
        uv, inv = xp.unique_inverse(v)
        n = uv.shape[0]
        lo = _stack(xp, [xp.scatter_min(n, inv, e[:, i]) for i in range(3)])
        hi = _stack(xp, [xp.scatter_max(n, inv, e[:, i]) for i in range(3)]) + 1
        return uv, lo, hi

    def cycle(self, images: list, intr: list[Intrinsics], poses: list, q, qd, depth_scale: float = 1.0):
        """One cycle over depth images; returns a :class:`BaselineResult`."""
        frames, jac = self.kin.fk_jacobian(np.asarray(q)[None])
        frames, jac = frames[0].cpu().numpy(), jac[0].cpu().numpy()
        caps = self._capsules(frames)
        pts = [self._points(img, it, T, caps, depth_scale) for img, it, T in zip(images, intr, poses, strict=True)]
        P = _cat0(self.xp, pts)
        return self._decide(P, np.asarray(q, np.float32), np.asarray(qd, np.float32), frames, jac, caps)

    def cycle_points(self, points, T, q, qd):
        """One cycle over a point cloud ``(N, 3)`` in the sensor frame ``T``."""
        xp = self.xp
        frames, jac = self.kin.fk_jacobian(np.asarray(q)[None])
        frames, jac = frames[0].cpu().numpy(), jac[0].cpu().numpy()
        caps = self._capsules(frames)
        p = xp.asarray(points, xp.f32)
        T = np.asarray(T, np.float32)
        P = _stack(xp, [T[i, 0] * p[:, 0] + T[i, 1] * p[:, 1] + T[i, 2] * p[:, 2] + T[i, 3] for i in range(3)])
        fin = (P == P).all(-1) & (abs(P) < 1e30).all(-1)
        P = P[fin]
        a, b, r = (xp.asarray(x) for x in caps)
        keep = None
        for k in range(a.shape[0]):
            rr = r[k] + np.float32(self.cfg.self_margin_m)
            out = _seg_dist2(P, a[k], b[k]) > rr * rr
            keep = out if keep is None else keep & out
        return self._decide(P[keep], np.asarray(q, np.float32), np.asarray(qd, np.float32), frames, jac, caps)

    def _decide(self, P, q, qd, frames, jac, caps) -> BaselineResult:
        xp, sw, g = self.xp, self.sweep, self.grid
        uv, lo, hi = self.voxelize(P)
        # Locate on the path (segments from the hint on) and the Eq 5.2 window.
        Q0, Q1 = self.q_path[:-1], self.q_path[1:]
        dq = Q1 - Q0
        den = (dq * dq).sum(1)
        lam = np.clip(((q - Q0) * dq).sum(1) / np.where(den > 0, den, 1), 0, 1) * (den > 0)
        dev = (np.abs(q - (Q0 + lam[:, None] * dq)) * self.lever).sum(1)
        dev[: self.hint] = np.inf
        key = np.floor(np.minimum(dev, 2000.0) * 1e6)
        k0 = int(np.flatnonzero(key == key.min())[0])
        s_cur = self.s[k0] + lam[k0] * (self.s[k0 + 1] - self.s[k0])
        v = float(np.linalg.norm(jac[:3] @ qd))
        sep = self.cfg.separation
        t_sum = sep.reaction_time_s + sep.stopping_time_s
        S_v = v * t_sum + sep.separation_m + sep.human_term_m
        robot = sep.protect == "robot"
        ahead = (self.s - s_cur > np.float32(v * t_sum)) if robot else (self.s - s_cur >= S_v)
        ahead = np.flatnonzero((np.arange(sw.n_samples) > k0) & ahead)
        k_end = int(ahead[0]) if ahead.size else sw.n_samples - 1
        k1 = k_end - 1
        if dev[k0] <= sw.path_tolerance:
            self.hint = max(k0 - self.cfg.backtrack_segments, 0)
        # Broad phase: follow every occupied voxel's run list.
        r = self.head[uv]
        vox = xp.arange(uv.shape[0])
        cand_v, cand_k, cand_e = [], [], []
        while r.shape[0]:
            live = r >= 0
            r, vox = r[live], vox[live]
            if not r.shape[0]:
                break
            run = self.runs[r]
            c = _max(run[:, 0], run[:, 0] * 0 + k0)
            ok = (run[:, 1] >= k0) & (c <= k1)
            cand_v.append(vox[ok]), cand_k.append(c[ok]), cand_e.append(_min(run[:, 1], run[:, 1] * 0 + k1)[ok])
            r = run[:, 2]
        # Narrow phase: exact capsule tests of the sub-voxel boxes, segment by segment from each candidate.
        if cand_v:
            cv, ck, ce = _cat0(xp, cand_v), _cat0(xp, cand_k), _cat0(xp, cand_e)
            o = xp.asarray(np.array(g.origin, np.float32))
            nx, ny = g.dims[0], g.dims[1]
            vv = uv[cv]
            ijk = _stack(xp, [vv % nx, (vv // nx) % ny, vv // (nx * ny)]).to(torch.float32) if xp.name == "torch" \
                else _stack(xp, [vv % nx, (vv // nx) % ny, vv // (nx * ny)]).astype(np.float32)  # fmt: skip
            s8 = np.float32(g.voxel_size / 8.0)
            blo, bhi = (
                o + ijk * np.float32(g.voxel_size) + lo[cv] * s8,
                o + ijk * np.float32(g.voxel_size) + hi[cv] * s8,
            )
            bc, bh = 0.5 * (blo + bhi), 0.5 * (bhi - blo)
            found = xp.asarray(np.full(cv.shape[0], _INF, np.int64))
            k = ck
            active = k <= ce
            while bool(active.any()):
                idx = xp.arange(cv.shape[0])[active]
                ks = xp.numpy(k[idx])
                i0, cnt = self.seg_begin[ks], self.seg_begin[ks + 1] - self.seg_begin[ks]
                rep = np.repeat(np.arange(len(ks)), cnt)
                inst = np.repeat(i0, cnt) + np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                rep_x, inst_x = xp.asarray(rep), xp.asarray(inst)
                c_, h_ = bc[idx][rep_x], bh[idx][rep_x]
                pair = _segment_box_dist2(xp, self.inst_a[inst_x] - c_, self.inst_b[inst_x] - c_, h_)
                pair = pair <= self.inst_r[inst_x] ** 2
                hit = xp.numpy(pair)
                any_hit = xp.asarray(np.bincount(rep, weights=hit, minlength=len(ks)) > 0)
                found[idx] = _min(found[idx], k[idx] * any_hit + _INF * (~any_hit))
                k = k + 1
                active = (k <= ce) & (found == _INF)
            k_hit = int(found.min()) if found.shape[0] else None
            k_hit = k_hit if k_hit is not None and k_hit < _INF else None
        else:
            k_hit = None
        if robot and uv.shape[0]:
            k_m = self._margin(uv, lo, hi, k0, k_end, sep.separation_m + sep.human_term_m, caps)
            k_hit = k_m if k_hit is None or (k_m is not None and k_m < k_hit) else k_hit
        mind = math.inf
        if self.cfg.ssm_enabled and uv.shape[0]:
            a, b, rr = (xp.asarray(x) for x in caps)
            nx, ny = g.dims[0], g.dims[1]
            ijk = _stack(xp, [uv % nx, (uv // nx) % ny, uv // (nx * ny)])
            ijk = ijk.to(torch.float32) if xp.name == "torch" else ijk.astype(np.float32)
            c = xp.asarray(np.array(g.origin, np.float32)) + (ijk + 0.5) * np.float32(g.voxel_size)
            d = None
            for kk in range(a.shape[0]):
                dk = _seg_dist2(c, a[kk], b[kk]) ** 0.5 - rr[kk]
                d = dk if d is None else _min(d, dk)
            mind = max(float(d.min()) - g.half_diagonal, 0.0)
        return BaselineResult(k_hit is not None, k_hit, int(uv.shape[0]), (k0, k_end), mind)

    def _margin(self, uv, lo, hi, k0: int, kb: int, margin: float, caps) -> int | None:
        """First envelope sample ``k0..kb`` at which a capsule comes within ``margin`` of a voxel's point box.

        The capsule radius grows by half the adjacent segments' lever-arm travel, the path pad and RASTER_EPS.
        Voxels farther from every current capsule than the margin plus the envelope's travel are skipped.
        """
        xp, g, sw = self.xp, self.grid, self.sweep
        nx, ny = g.dims[0], g.dims[1]
        ijk = _stack(xp, [uv % nx, (uv // nx) % ny, uv // (nx * ny)])
        ijk = ijk.to(torch.float32) if xp.name == "torch" else ijk.astype(np.float32)
        cell = xp.asarray(np.array(g.origin, np.float32)) + ijk * np.float32(g.voxel_size)
        s8 = np.float32(g.voxel_size / 8.0)
        blo, bhi = cell + lo * s8, cell + hi * s8
        bc, bh = 0.5 * (blo + bhi), 0.5 * (bhi - blo)
        travel = sw.sigma[kb] - sw.sigma[k0] + sw.seg_travel[min(k0, sw.n_segments - 1)] + 2 * sw.path_tolerance
        a, b, r = (xp.asarray(x) for x in caps)
        hl = (bh * bh).sum(-1) ** 0.5
        near = None
        for c in range(a.shape[0]):
            ok = _seg_dist2(bc, a[c], b[c]) ** 0.5 - hl - r[c] <= np.float32(margin + travel + RASTER_EPS)
            near = ok if near is None else near | ok
        idx_v = xp.arange(bc.shape[0])[near]
        if not idx_v.shape[0]:
            return None
        ks = np.arange(k0, kb + 1)
        A, B = self.sample_a[ks], self.sample_b[ks]  # (S, K, 3)
        R = self.sample_r[ks] + xp.asarray(self.half_travel[ks])[:, None]
        R = R + np.float32(sw.path_tolerance + RASTER_EPS + margin)
        hit = np.zeros(len(ks), bool)
        for i0 in range(0, idx_v.shape[0], 64):
            sel = idx_v[i0 : i0 + 64]
            c_, h_ = bc[sel][:, None, None], bh[sel][:, None, None]
            d2 = _segment_box_dist2(xp, A[None] - c_, B[None] - c_, h_)
            hit |= xp.numpy((d2 <= R[None] ** 2).any(-1).any(0))
        first = np.flatnonzero(hit)
        return int(ks[first[0]]) if first.size else None


def _stack(xp, parts):
    return np.stack(parts, -1) if xp.name == "numpy" else torch.stack(parts, -1)


def _cat0(xp, parts):
    return np.concatenate(parts, 0) if xp.name == "numpy" else torch.cat(parts, 0)


_ = RASTER_EPS  # the instance radii already include it
