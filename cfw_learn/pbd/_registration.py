"""Registration of a scan to a known model (thesis §4.2.3.3; also behind ``safety_gpu.calibrate_sensor``, §5.1.1).

Pipeline of :func:`register` (scan = *source*, known model = *target*; the result maps source points into
the target frame, as the thesis' "transformation that transforms the scanned point cloud to the known model"):

1. **filtration** — non-finite points dropped, statistical outlier removal, voxel downsampling;
2. **normals** — PCA of the ``k`` nearest neighbours (model normals may be given exactly);
3. **global registration**, one of
   * ``"open3d"`` — FPFH features + RANSAC on feature correspondences (Open3D, the optional ``pbd`` extra);
   * ``"multistart"`` — no features: ``n_rotations`` super-Fibonacci rotations × 7 translation starts, each
     refined by batched trimmed point-to-point ICP in torch against a nearest-model-point lookup grid, ranked
     by a truncated-quadratic score. It needs no normals on the scan, so it also works on sparse pen strokes;
4. **fine registration** — point-to-plane ICP with exact nearest neighbours: ``"torch"`` (this module, on the
   chosen device; k-d tree queries on the CPU, chunked ``cdist`` on CUDA) or ``"open3d"``; while the result is
   not accepted the next-best multistart hypotheses are refined too;
5. **acceptance** — the fitness gate (``min_fitness``) and, with oriented model normals, the penetration check: a scan
   of a solid's surface never lies inside the solid, so a pose that puts more than ``max_penetration`` of the scan
   deep inside the model (:func:`penetration`) is wrong however well the rest fits. It catches the 180° flips of a
   nearly symmetric part whose mismatched strokes (a cavity, a pocket) end up inside it; lifted-pen outliers and
   clutter lie outside and do not count. A result that is not accepted is returned with ``accepted=False`` and a
   ``UserWarning``.

``"auto"`` picks Open3D for both stages when it imports (and falls back to ``multistart`` when the FPFH result is
not accepted), else ``multistart`` + ``torch``; the result names the path that produced it
(:attr:`RegistrationResult.path`).
"""

from __future__ import annotations

import functools
import logging
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import torch

from .._device import resolve_device
from .._spatial import axis_angle_to_matrix, invert_transform, matrix_to_axis_angle, quat_to_matrix

log = logging.getLogger(__name__)

__all__ = [
    "RegistrationResult",
    "ICPResult",
    "open3d_available",
    "check_cloud",
    "remove_statistical_outliers",
    "voxel_downsample",
    "estimate_normals",
    "segment_plane",
    "euclidean_clusters",
    "remove_planar_patches",
    "rotation_grid",
    "icp",
    "global_multistart",
    "penetration",
    "register",
    "localize",
    "transform_error",
]


@functools.cache
def open3d_available() -> bool:
    """True when ``open3d`` imports (the optional ``pbd`` extra, plus its system libraries)."""
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as e:
        log.info("open3d is not usable (%s); registration uses the torch path", e)
        return False
    return True


def _o3d():
    if not open3d_available():
        raise ValueError("method 'open3d' needs the optional extra: pip install 'cfw-learn[pbd]' (open3d>=0.18)")
    import open3d

    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)  # its warnings go to stdout
    return open3d


# --------------------------------------------------------------------------------------- preprocessing
def check_cloud(points, name: str = "points", min_points: int = 1) -> np.ndarray:
    """Validate a cloud ``(N, 3)``: drop non-finite rows (logged); raise if fewer than ``min_points`` remain.

    Raises:
        ValueError: naming ``name``: not ``(N, 3)``, empty, or too few finite points.
    """
    try:
        p = np.asarray(points.detach().cpu().numpy() if hasattr(points, "detach") else points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric (N, 3) point cloud") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    ok = np.isfinite(p).all(axis=1)
    if not ok.all():
        log.info("%s: dropped %d non-finite points of %d", name, int((~ok).sum()), len(p))
        p = p[ok]
    if len(p) < min_points:
        what = "is empty" if len(p) == 0 else f"has {len(p)} finite points"
        raise ValueError(f"{name} {what}; expected a (N, 3) cloud with at least {min_points} finite points")
    return p


def remove_statistical_outliers(points, k: int = 16, std_ratio: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Keep points whose mean distance to their ``k`` neighbours is within ``μ + std_ratio·σ`` of all such means.

    Returns:
        ``(kept_points, mask)``.
    """
    p = check_cloud(points)
    if len(p) <= k:
        return p, np.ones(len(p), bool)
    d, _ = scipy.spatial.cKDTree(p).query(p, k + 1, workers=-1)
    m = d[:, 1:].mean(axis=1)
    keep = m <= m.mean() + std_ratio * m.std()
    return p[keep], keep


def voxel_downsample(points, voxel: float, normals=None):
    """Centroid of the points in each occupied voxel (and the normalized mean normal when ``normals`` given)."""
    p = check_cloud(points)
    if not (math.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel = {voxel!r}: expected a voxel size > 0 m")
    key = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = np.zeros((len(cnt), 3))
    np.add.at(out, inv, p)
    out /= cnt[:, None]
    if normals is None:
        return out
    n = np.zeros((len(cnt), 3))
    np.add.at(n, inv, np.asarray(normals, dtype=np.float64))
    return out, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def estimate_normals(points, k: int = 16, viewpoint=None) -> np.ndarray:
    """Unit normals ``(N, 3)``: smallest principal axis of the ``k`` nearest neighbours, oriented to ``viewpoint``."""
    p = check_cloud(points, min_points=3)
    k = min(k, len(p))
    _, idx = scipy.spatial.cKDTree(p).query(p, k, workers=-1)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    n = vec[:, :, 0]
    if viewpoint is not None:
        flip = np.sum(n * (np.asarray(viewpoint, float) - p), axis=1) < 0
        n[flip] *= -1
    return n


def segment_plane(points, threshold: float, iterations: int = 300, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane: ``(plane [a b c d] with unit normal, inlier mask)`` for distance ``threshold`` (m)."""
    p = check_cloud(points, min_points=3)
    rng = np.random.default_rng(seed)
    best, best_n = np.array([0.0, 0.0, 1.0, 0.0]), -1
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            continue
        n /= nn
        cnt = int((np.abs((p - a) @ n) < threshold).sum())
        if cnt > best_n:
            best, best_n = np.append(n, -n @ a), cnt
    inl = np.abs(p @ best[:3] + best[3]) < threshold
    if inl.sum() >= 3:  # least-squares refit on the inliers
        c = p[inl].mean(axis=0)
        n = np.linalg.svd(p[inl] - c, full_matrices=False)[2][-1]
        best = np.append(n, -n @ c)
        inl = np.abs(p @ best[:3] + best[3]) < threshold
    return best, inl


def remove_planar_patches(
    points, threshold: float, min_width: float, max_planes: int = 6, min_points: int = 200, seed=0
) -> tuple[np.ndarray, int]:
    """Remove large flat patches (floor, walls, tables, box faces).

    RANSAC planes whose connected inlier patches are at least ``min_width`` wide in both in-plane directions are
    removed; curved robot links only ever give narrow strips.

    Returns:
        ``(remaining points, number of patches removed)``.
    """
    p = check_cloud(points)
    removed = 0
    for k in range(max_planes):
        if len(p) < max(3, min_points):
            break
        plane, inl = segment_plane(p, threshold, seed=seed + k)
        if inl.sum() < min_points:
            break
        idx = np.flatnonzero(inl)
        drop = np.zeros(len(p), bool)
        for c in euclidean_clusters(p[idx], 3 * threshold, min_points):
            q = p[idx[c]] - p[idx[c]].mean(axis=0)
            axes = np.linalg.svd(q, full_matrices=False)[2][:2]
            width = np.ptp(q @ axes.T, axis=0)
            if width.min() >= min_width:
                drop[idx[c]] = True
        if not drop.any():
            break
        p, removed = p[~drop], removed + 1
    return p, removed


def euclidean_clusters(points, radius: float, min_points: int = 1) -> list[np.ndarray]:
    """Connected components of the ``radius``-neighbour graph: index arrays, largest first (≥ ``min_points``)."""
    p = check_cloud(points)
    pairs = scipy.spatial.cKDTree(p).query_pairs(radius, output_type="ndarray")
    g = scipy.sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    _, labels = scipy.sparse.csgraph.connected_components(g, directed=False)
    counts = np.bincount(labels)
    order = np.argsort(-counts)
    return [np.flatnonzero(labels == c) for c in order if counts[c] >= min_points]


def rotation_grid(n: int) -> np.ndarray:
    """``n`` near-uniform rotations ``(n, 3, 3)`` (super-Fibonacci spiral on the unit quaternions, Alexa 2022)."""
    i = np.arange(n) + 0.5
    s = i / n
    r, R = np.sqrt(s), np.sqrt(1 - s)
    a, b = 2 * np.pi * i / math.sqrt(2), 2 * np.pi * i / 1.533751168755204288118041
    return quat_to_matrix(np.stack([r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)], -1))


def transform_error(T_est, T_true) -> tuple[float, float]:
    """``(translation error (m), rotation error (deg))`` between two rigid transforms."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    dT = invert_transform(T_true) @ T_est
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(
        np.degrees(np.linalg.norm(matrix_to_axis_angle(dT[:3, :3])))
    )


# ---------------------------------------------------------------------------------------------- ICP
@dataclass(frozen=True)
class ICPResult:
    """ICP outcome: ``T`` (target ← source), inlier ``rmse`` (m), ``fitness`` (inlier fraction), ``iterations``."""

    T: np.ndarray = field(repr=False)
    rmse: float
    fitness: float
    iterations: int


class _Nearest:
    """Exact nearest target point: a k-d tree on the CPU, chunked ``torch.cdist`` on CUDA."""

    def __init__(self, target: np.ndarray, device: torch.device, bound: float = np.inf):
        self.device, self.bound, self.n = device, float(bound), len(target)
        if device.type == "cpu":
            self.tree = scipy.spatial.cKDTree(target)
        else:
            self.tgt = torch.as_tensor(target, dtype=torch.float32, device=device)

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distances and indices; beyond ``bound`` the distance is ``inf`` and the index is clipped (unused)."""
        if self.device.type == "cpu":
            d, i = self.tree.query(x.detach().numpy(), workers=-1, distance_upper_bound=self.bound)
            return torch.as_tensor(d, dtype=x.dtype), torch.as_tensor(np.minimum(i, self.n - 1), dtype=torch.long)
        chunk = max(1, int(2e7 // len(self.tgt)))
        ds, js = [], []
        for x_c in x.float().split(chunk):
            d, j = torch.cdist(x_c, self.tgt).min(dim=1)
            ds.append(d)
            js.append(j)
        return torch.cat(ds).to(x.dtype), torch.cat(js)


def _kabsch(S: torch.Tensor, Y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted least-squares rigid transforms ``(..., 4, 4)`` mapping ``S (..., M, 3)`` onto ``Y`` (Kabsch/Umeyama)."""
    ws = w.sum(-1, keepdim=True).clamp_min(1e-12)
    wS = w[..., None] * S
    cs = wS.sum(-2) / ws
    cy = (w[..., None] * Y).sum(-2) / ws
    H = wS.transpose(-1, -2) @ Y - ws[..., None] * (cs[..., :, None] @ cy[..., None, :])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = cy - (R @ cs[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def icp(
    source,
    target,
    target_normals=None,
    T_init=None,
    max_correspondence_distance: float = 0.01,
    max_iterations: int = 50,
    method: str = "point_to_plane",
    tolerance: float = 1e-7,
    device="cpu",
) -> ICPResult:
    """Iterative closest point (torch, on ``device``): source → target.

    Args:
        source: ``(N, 3)``.
        target: ``(M, 3)``.
        target_normals: ``(M, 3)`` unit normals; required for ``point_to_plane``.
        T_init: Initial target ← source ``(4, 4)``.
        max_correspondence_distance: Pairs farther apart are ignored (m).
        max_iterations: Iteration cap.
        method: ``"point_to_plane"`` (linearized, Gauss–Newton) or ``"point_to_point"`` (Kabsch).
        tolerance: Stop when the update is below this (rad and m).
        device: ``cpu`` / ``cuda[:N]``.

    Raises:
        ValueError: Empty clouds, bad method, missing normals, fewer than 6 correspondences.
    """
    src, tgt = check_cloud(source, "source"), check_cloud(target, "target")
    if method not in ("point_to_plane", "point_to_point"):
        raise ValueError(f"method = {method!r}: expected 'point_to_plane' or 'point_to_point'")
    if not (math.isfinite(max_correspondence_distance) and max_correspondence_distance > 0):
        raise ValueError(f"max_correspondence_distance = {max_correspondence_distance!r}: expected > 0 m")
    dev = resolve_device(device).torch
    if method == "point_to_plane":
        if target_normals is None:
            raise ValueError("target_normals are required for point_to_plane ICP")
        nrm = np.asarray(target_normals, dtype=np.float64)
        if nrm.shape != tgt.shape:
            raise ValueError(f"target_normals must have shape {tgt.shape}, got {nrm.shape}")
        N_t = torch.as_tensor(nrm, dtype=torch.float64, device=dev)
    nearest = _Nearest(tgt, dev, bound=max_correspondence_distance)
    S = torch.as_tensor(src, dtype=torch.float64, device=dev)
    Y_all = torch.as_tensor(tgt, dtype=torch.float64, device=dev)
    T = torch.as_tensor(np.eye(4) if T_init is None else np.asarray(T_init, float), dtype=torch.float64, device=dev)
    it = 0
    while it < max_iterations:
        it += 1
        X = S @ T[:3, :3].T + T[:3, 3]
        d, j = nearest(X)
        d, j = d.to(dev), j.to(dev)
        m = d < max_correspondence_distance
        if int(m.sum()) < 6:
            raise ValueError(
                f"icp: {int(m.sum())} correspondences within {max_correspondence_distance} m; expected >= 6 "
                "(is the initial pose close enough?)"
            )
        Xm, Ym = X[m], Y_all[j[m]]
        if method == "point_to_point":
            dT = _kabsch(Xm, Ym, torch.ones(len(Xm), dtype=X.dtype, device=dev))
        else:
            n = N_t[j[m]]
            J = torch.cat([torch.cross(Xm, n, dim=1), n], dim=1)
            r = ((Xm - Ym) * n).sum(1)
            delta = torch.linalg.solve(J.T @ J + 1e-9 * torch.eye(6, dtype=J.dtype, device=dev), -J.T @ r)
            dT = torch.eye(4, dtype=X.dtype, device=dev)
            dT[:3, :3] = axis_angle_to_matrix(delta[:3])
            dT[:3, 3] = delta[3:]
        T = dT @ T
        step = float(torch.linalg.vector_norm(dT[:3, 3])) + float(torch.linalg.vector_norm(dT[:3, :3] - torch.eye(3)))
        if step < tolerance:
            break
    X = S @ T[:3, :3].T + T[:3, 3]
    d = nearest(X)[0]
    m = d < max_correspondence_distance
    rmse = float(torch.sqrt((d[m] ** 2).mean())) if bool(m.any()) else float("inf")
    return ICPResult(T.cpu().numpy(), rmse, float(m.double().mean()), it)


# ---------------------------------------------------------------------------------- global (multistart)
class _LookupGrid:
    """Nearest target point per cell of a grid around the target (approximate NN, exact distance to that point)."""

    def __init__(self, target: np.ndarray, cell: float, pad: float, device: torch.device):
        lo, hi = target.min(0) - pad, target.max(0) + pad
        self.dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
        g = [lo[i] + cell * (np.arange(self.dims[i]) + 0.5) for i in range(3)]
        centers = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
        # cells farther than `pad` from the target point at a sentinel far away (always outliers)
        idx = scipy.spatial.cKDTree(target).query(centers, workers=-1, distance_upper_bound=pad)[1]
        target = np.vstack([target, np.full((1, 3), 1e6)])
        lut = np.minimum(idx, len(target) - 1)
        self.pts = torch.as_tensor(target[lut], dtype=torch.float32, device=device)  # nearest point per cell
        self.lo = torch.as_tensor(lo, dtype=torch.float32, device=device)
        self.inv = 1.0 / float(cell)
        self.top = torch.as_tensor(self.dims - 1, dtype=torch.float32, device=device)
        d1, d2 = float(self.dims[1]), float(self.dims[2])
        self.strides = torch.tensor([d1 * d2, d2, 1.0], dtype=torch.float32, device=device)

    def __call__(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = torch.minimum(((X - self.lo) * self.inv).clamp_min_(0.0), self.top).floor_()
        Y = self.pts[(u @ self.strides).long()]
        return Y, torch.linalg.vector_norm(X - Y, dim=-1)


def _trimmed_icp_batch(grid, S, T, taus, tau_score):
    """Batched trimmed point-to-point ICP of hypotheses ``T (H, 4, 4)`` for source ``S (M, 3)``; returns (T, score)."""
    for tau in taus:
        X = S @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
        Y, d = grid(X)
        w = (d < tau).float()
        ok = w.sum(1) >= 6
        dT = _kabsch(X, Y, w)
        T = torch.where(ok[:, None, None], dT @ T, T)
    X = S @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    d = grid(X)[1]
    return T, (torch.clamp(d, max=tau_score) ** 2).mean(1) / tau_score**2


def _farthest_points(p: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    idx = [int(rng.integers(len(p)))]
    d = np.linalg.norm(p - p[idx[0]], axis=1)
    for _ in range(k - 1):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(p - p[idx[-1]], axis=1))
    return p[idx]


def global_multistart(
    source,
    target,
    cell: float,
    n_rotations: int = 1024,
    n_source: int = 300,
    anchors: int = 0,
    keep: int = 32,
    device="cpu",
    seed=0,
    candidates: bool = False,
) -> tuple[np.ndarray, float]:
    """Feature-free global registration: rotations × translation starts, batched trimmed ICP, best truncated score.

    Translation starts put the source centroid on the target centroid, ± 15 % of the target size along each axis
    (7 starts); with ``anchors > 0`` (sources with clutter around the object) they put the centroid and each of
    ``anchors`` farthest-point samples of the source there instead. Round 1 runs 3 trimmed-ICP iterations on
    every hypothesis with ``n_source / 2`` points, round 2 the best quarter with ``n_source`` points, round 3 the
    best ``keep`` with ``2 n_source`` points and a finer trimming.

    Args:
        source: ``(N, 3)`` (preprocessed).
        target: ``(M, 3)``.
        cell: Lookup-grid cell (m; at least 1/64 of the target's diagonal); the final inlier scale is 2 cells.
        n_rotations: Rotation hypotheses (super-Fibonacci).
        n_source: Source points of round 2 (random subset).
        anchors: Extra translation starts from farthest-point samples of the source.
        keep: Hypotheses kept for round 3.
        device: ``cpu`` / ``cuda[:N]``.
        seed: Subset seed.
        candidates: Return all ``keep`` final hypotheses ``(keep, 4, 4)`` and their scores, best first.

    Returns:
        ``(T_target_source (4, 4), score)``; score in ``[0, 1]``, lower is better (1 = nothing within 2 cells).
    """
    src, tgt = check_cloud(source, "source", 6), check_cloud(target, "target", 6)
    dev = resolve_device(device).torch
    rng = np.random.default_rng(seed)
    sub = src[rng.permutation(len(src))[: 2 * n_source]]
    ext = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
    cell = max(cell, ext / 64)
    grid = _LookupGrid(tgt, cell, 0.3 * ext, dev)
    S_all = torch.as_tensor(sub, dtype=torch.float32, device=dev)
    R = torch.as_tensor(rotation_grid(n_rotations), dtype=torch.float32, device=dev)
    ct = torch.as_tensor(tgt.mean(0), dtype=torch.float32, device=dev)
    a = 0.15 * ext
    offs = np.array([[0, 0, 0], [a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0], [0, 0, a], [0, 0, -a]])
    starts = [(src.mean(0), o) for o in (offs if anchors == 0 else offs[:1])]  # (source point → centroid, offset)
    if anchors > 0:
        starts += [(q, np.zeros(3)) for q in _farthest_points(src, min(anchors, len(src)), rng)]
    src_pts = torch.as_tensor(np.array([s for s, _ in starts]), dtype=torch.float32, device=dev)
    off_t = torch.as_tensor(np.array([o for _, o in starts]), dtype=torch.float32, device=dev)
    Rh = R.repeat_interleave(len(starts), 0)
    T = torch.zeros(len(Rh), 4, 4, device=dev)
    T[:, :3, :3] = Rh
    T[:, :3, 3] = ct + off_t.repeat(len(R), 1) - (Rh @ src_pts.repeat(len(R), 1)[..., None])[..., 0]
    T[:, 3, 3] = 1.0
    taus = [max(0.3 * ext * 0.6**k, 3 * cell) for k in range(8)]

    def run(T, S, ts, tau_score):
        out = [_trimmed_icp_batch(grid, S, Tc, ts, tau_score) for Tc in T.split(2048)]
        return torch.cat([o[0] for o in out]), torch.cat([o[1] for o in out])

    T, score = run(T, S_all[: max(n_source // 2, 6)], taus[:3], taus[3])
    T = T[torch.argsort(score)[: max(keep, len(T) // 4)]]
    T, score = run(T, S_all[:n_source], taus[3:], 3 * cell)
    T = T[torch.argsort(score)[:keep]]
    T, score = run(T, S_all, [max(3 * cell * 0.7**k, 1.5 * cell) for k in range(10)], 2 * cell)
    order = torch.argsort(score)
    if candidates:
        return T[order].double().cpu().numpy(), score[order].double().cpu().numpy()
    return T[order[0]].double().cpu().numpy(), float(score[order[0]])


# --------------------------------------------------------------------------------------- registration
@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of :func:`register`.

    Attributes:
        T_target_source: ``(4, 4)`` mapping source (scan/sensor) points into the target (model) frame.
        fitness: Fraction of preprocessed source points within ``inlier_distance`` of the target.
        rmse: RMS distance of those inliers (m).
        path: Which implementation produced it, e.g. ``"multistart+torch-icp"`` or ``"open3d-fpfh-ransac+open3d-icp"``.
        timings: Seconds per stage (``filtration, normals, features, global, fine, total``; Table 5.1).
        n_source: Source points after preprocessing.
        global_score: Score of the global stage (multistart: truncated score, lower = better; Open3D: fitness).
        penetration: Fraction of those source points deep inside the target (:func:`penetration`; NaN without
            target normals, whose orientation is then unknown).
        accepted: ``fitness >= min_fitness`` and ``penetration <= max_penetration`` (where checked).
    """

    T_target_source: np.ndarray = field(repr=False)
    fitness: float
    rmse: float
    path: str
    timings: dict[str, float]
    n_source: int
    global_score: float
    penetration: float
    accepted: bool

    @property
    def T_source_target(self) -> np.ndarray:
        """The inverse: the target's (model's) pose in the source (scan) frame."""
        return invert_transform(self.T_target_source)


def penetration(points, target, target_normals, depth: float, k: int = 8, tree=None) -> float:
    """Fraction of ``points`` deep inside the solid whose surface samples are ``target`` (outward ``target_normals``).

    A point counts when it is farther than ``depth`` from every target point and behind the tangent plane of each
    of its ``k`` nearest ones (``(p − t_j)·n_j < 0``), so points off a convex edge or a thin rib, whose nearest
    samples face different ways, do not.

    Args:
        points: ``(N, 3)`` in the target's frame.
        target: ``(M, 3)`` surface samples.
        target_normals: ``(M, 3)`` outward unit normals.
        depth: Distance (m) below the surface that counts as inside (:func:`register`: its inlier distance).
        k: Nearest samples whose planes must all have the point behind them.
        tree: A ``scipy.spatial.cKDTree`` of ``target`` to reuse.
    """
    p = check_cloud(points)
    t = np.asarray(target, dtype=np.float64)
    n = np.asarray(target_normals, dtype=np.float64)
    if n.shape != t.shape:
        raise ValueError(f"target_normals must have shape {t.shape}, got {n.shape}")
    if not (math.isfinite(depth) and depth >= 0):
        raise ValueError(f"depth = {depth!r}: expected a distance >= 0 m")
    k = max(1, min(int(k), len(t)))
    d, i = (tree if tree is not None else scipy.spatial.cKDTree(t)).query(p, k, workers=-1)
    d, i = d.reshape(len(p), k), i.reshape(len(p), k)
    behind = np.einsum("nkj,nkj->nk", p[:, None, :] - t[i], n[i]) < 0
    return float(np.mean((d[:, 0] > depth) & behind.all(axis=1)))


def _o3d_cloud(points, normals=None):
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


def _o3d_global(src, src_n, tgt, tgt_n, voxel, seed, timings):
    o3d = _o3d()
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed))
    t0 = time.perf_counter()
    ps, pt = _o3d_cloud(src, src_n), _o3d_cloud(tgt, tgt_n)
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    fs, ft = reg.compute_fpfh_feature(ps, param), reg.compute_fpfh_feature(pt, param)
    t1 = time.perf_counter()
    timings["features"] = t1 - t0
    dist = 1.5 * voxel
    res = reg.registration_ransac_based_on_feature_matching(
        ps,
        pt,
        fs,
        ft,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(200000, 0.9999),
    )
    timings["global"] = time.perf_counter() - t1
    return np.asarray(res.transformation), float(res.fitness)


def register(
    source,
    target,
    target_normals=None,
    voxel: float = 0.005,
    global_method: str = "auto",
    refine: str = "auto",
    device="cpu",
    outlier_std: float | None = 2.0,
    viewpoint=None,
    n_rotations: int = 1024,
    anchors: int = 0,
    inlier_distance: float | None = None,
    min_fitness: float = 0.9,
    max_penetration: float | None = 0.02,
    n_refine: int = 4,
    seed=0,
) -> RegistrationResult:
    """Register a scan (``source``) to a known model (``target``): filtration, normals, global, fine ICP.

    Args:
        source: Scan ``(N, 3)`` (any acquisition: pen strokes, depth cameras, scanners).
        target: Model cloud ``(M, 3)`` (dense surface samples of the CAD model).
        target_normals: Model normals ``(M, 3)``, outward (then the penetration check runs); estimated when ``None``.
        voxel: Downsampling voxel (m) for the global stage; the fine stage uses ``voxel / 2``.
        global_method: ``"auto"``, ``"open3d"`` (FPFH + RANSAC) or ``"multistart"`` (torch).
        refine: ``"auto"``, ``"open3d"`` or ``"torch"`` (point-to-plane ICP).
        device: Torch device of the multistart and ICP stages.
        outlier_std: Statistical outlier removal ratio (``None`` = off).
        viewpoint: Sensor origin in the source frame, orients estimated source normals (Open3D features).
        n_rotations: Rotation hypotheses of ``multistart``.
        anchors: Extra ``multistart`` translation starts (for cluttered sources), see :func:`global_multistart`.
        inlier_distance: Fitness/RMSE distance (m), default ``voxel``.
        min_fitness: The fitness gate of acceptance. A result below it (or failing the penetration check) is not
            accepted: with ``multistart`` the next of the best global hypotheses are refined too (up to
            ``n_refine``); with ``global_method="auto"`` on Open3D the multistart search is run as well and the
            better result kept (FPFH needs surface patches; sparse pen strokes often defeat it).
        max_penetration: The penetration check of acceptance: most fraction of the scan deeper inside the model
            than the inlier distance (each point is an inlier, in front of the surface or behind it;
            :func:`penetration`). ``None``: not checked. Needs ``target_normals``.
        n_refine: Most ``multistart`` hypotheses refined by ICP.
        seed: RANSAC / subset seed.

    Raises:
        ValueError: Empty clouds (named ``source``/``target``), unknown methods, Open3D requested but missing.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    src, tgt = check_cloud(source, "source", 6), check_cloud(target, "target", 6)
    auto = open3d_available()
    gm = ("open3d" if auto else "multistart") if global_method == "auto" else global_method
    rf = ("open3d" if auto else "torch") if refine == "auto" else refine
    if gm not in ("open3d", "multistart"):
        raise ValueError(f"global_method = {global_method!r}: expected 'auto', 'open3d' or 'multistart'")
    if rf not in ("open3d", "torch"):
        raise ValueError(f"refine = {refine!r}: expected 'auto', 'open3d' or 'torch'")
    if "open3d" in (gm, rf):
        _o3d()
    if not (math.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel = {voxel!r}: expected a voxel size > 0 m")
    if max_penetration is not None and not (math.isfinite(max_penetration) and 0 <= max_penetration <= 1):
        raise ValueError(f"max_penetration = {max_penetration!r}: expected a fraction in [0, 1] or None")
    t = time.perf_counter()
    if outlier_std is not None:
        src = remove_statistical_outliers(src, 16, outlier_std)[0]
    src_fine = voxel_downsample(src, voxel / 2)
    src_c = voxel_downsample(src_fine, voxel)
    if target_normals is None:
        tgt_n = None
    else:
        tgt_n = np.asarray(target_normals, dtype=np.float64)
        if tgt_n.shape != tgt.shape:
            raise ValueError(f"target_normals must have shape {tgt.shape}, got {tgt_n.shape}")
    oriented = tgt_n is not None  # estimated normals have no consistent sign: no penetration check
    tgt_c, tgt_cn = voxel_downsample(tgt, voxel, tgt_n if tgt_n is not None else np.zeros_like(tgt))
    timings["filtration"] = time.perf_counter() - t
    t = time.perf_counter()
    if tgt_n is None:
        tgt_n = estimate_normals(tgt, 16)
        tgt_cn = estimate_normals(tgt_c, 16)
    src_cn = estimate_normals(src_c, 16, viewpoint) if gm == "open3d" else None
    timings["normals"] = time.perf_counter() - t
    tree = scipy.spatial.cKDTree(tgt)
    inl = inlier_distance if inlier_distance is not None else voxel

    def assess(T: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Nearest-target distances of the fine source points, their penetration, and acceptance."""
        x = src_fine @ T[:3, :3].T + T[:3, 3]
        d = tree.query(x, workers=-1)[0]
        pen = penetration(x, tgt, tgt_n, inl, tree=tree) if oriented else float("nan")
        ok = (d < inl).mean() >= min_fitness and (max_penetration is None or not oriented or pen <= max_penetration)
        return d, pen, bool(ok)

    def rank(c) -> tuple[bool, bool, float]:  # accepted first, then passing the penetration check, then fitness
        return (
            c[4],
            not (c[3] > (max_penetration if max_penetration is not None else np.inf)),
            float((c[2] < inl).mean()),
        )

    def fine(T: np.ndarray, rf: str) -> np.ndarray:
        if rf == "open3d":
            reg = _o3d().pipelines.registration
            ps, pt = _o3d_cloud(src_fine), _o3d_cloud(tgt, tgt_n)
            crit = reg.ICPConvergenceCriteria(1e-9, 1e-9, 60)
            for dist in (6 * voxel, 3 * voxel, voxel, voxel / 2):
                est = reg.TransformationEstimationPointToPlane()
                T = np.asarray(reg.registration_icp(ps, pt, dist, T, est, crit).transformation)
        else:
            for dist in (6 * voxel, 3 * voxel, voxel, voxel / 2):
                T = icp(src_fine, tgt, tgt_n, T, dist, 60, device=device).T
        return T

    def solve(gm: str, rf: str) -> tuple[np.ndarray, float, np.ndarray, float, bool]:
        if gm == "open3d":
            T0, gscore = _o3d_global(src_c, src_cn, tgt_c, tgt_cn, voxel, seed, timings)
            cands, scores = T0[None], np.array([gscore])
        else:
            timings.setdefault("features", 0.0)
            t = time.perf_counter()
            found = global_multistart(
                src_c, tgt_c, voxel, n_rotations, anchors=anchors, device=device, seed=seed, candidates=True
            )
            cands, scores = np.asarray(found[0]), np.atleast_1d(found[1])
            timings["global"] = timings.get("global", 0.0) + time.perf_counter() - t
        t = time.perf_counter()
        best = (T1 := fine(cands[0], rf), float(scores[0]), *assess(T1))
        for k in range(1, min(len(cands), n_refine)):  # refine the next candidate while none is accepted
            if best[4]:
                break
            T = fine(cands[k], rf)
            c = (T, float(scores[k]), *assess(T))
            if rank(c) > rank(best):
                best = c
        timings["fine"] = timings.get("fine", 0.0) + time.perf_counter() - t
        return best

    names = {"open3d": "open3d-fpfh-ransac", "multistart": "multistart"}
    best = solve(gm, rf)
    path = f"{names[gm]}+{'open3d-icp' if rf == 'open3d' else 'torch-icp'}"
    if global_method == "auto" and gm == "open3d" and not best[4]:
        other = solve("multistart", rf)
        log.info(
            "register: open3d result not accepted (fitness %.3f, penetration %.3f), multistart gives %.3f / %.3f",
            (best[2] < inl).mean(),
            best[3],
            (other[2] < inl).mean(),
            other[3],
        )
        if rank(other) > rank(best):
            best, path = other, path.replace(names["open3d"], "open3d-fpfh-ransac->multistart")
    T, gscore, d, pen, accepted = best
    m = d < inl
    timings["total"] = time.perf_counter() - t_start
    if not accepted:
        warnings.warn(
            f"register: result not accepted ({path}): fitness {m.mean():.3f} (gate {min_fitness:g}), "
            f"{pen:.1%} of the scan inside the model (limit {max_penetration})",
            UserWarning,
            stacklevel=2,
        )
    log.info(
        "register: %s fitness %.3f rmse %.2e m in %.2f s", path, m.mean(), np.sqrt(np.mean(d[m] ** 2)), timings["total"]
    )
    return RegistrationResult(
        T_target_source=T,
        fitness=float(m.mean()),
        rmse=float(np.sqrt(np.mean(d[m] ** 2))) if m.any() else float("inf"),
        path=path,
        timings=timings,
        n_source=len(src_fine),
        global_score=gscore,
        penetration=pen,
        accepted=accepted,
    )


def localize(
    scan, model_points, model_normals=None, voxel: float = 0.004, **kwargs
) -> tuple[np.ndarray, RegistrationResult]:
    """Pose ``T_scan_model`` of a known object in the scan's frame (e.g. the mocap frame), and the registration."""
    res = register(scan, model_points, model_normals, voxel=voxel, **kwargs)
    return res.T_source_target, res
