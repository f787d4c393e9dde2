"""Labels from a depth image — the thesis's point-cloud pipeline (§6.3.2), usable on real RealSense recordings.

depth (uint16 mm) + intrinsics + ``T_mount_cam`` → point cloud in the mount frame → vertical slice within a patch
around the blade centreline → filter by knife length → knife start from the z discontinuity at the clamp edge →
polynomial fit of the back-face profile ``z(x)`` (3rd order by default) → offset by half the blade thickness to the
mid-surface (the camera sees the back face) → tip where the arc length from the start reaches ``L`` → tip angle
from the derivative. Only the intrinsics, the extrinsics and the knife's length and thickness are used.

The fit is in the start-relative coordinate ``u = x − x0`` and by default *clamped* (``z'(x0) = 0``: the blade
leaves the clamp along the clamp's top face), i.e. ``z = c0 + c2 u² + c3 u³ (+ …)``; a tip force plus tip moment
gives exactly this cubic in linear beam theory.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cfw_learn import Config

__all__ = ["LabelParams", "ProfileFit", "depth_to_points", "labels_from_depth", "labels_from_points"]


@dataclasses.dataclass
class LabelParams(Config):
    """Settings of the point-cloud label pipeline (mm).

    Attributes:
        patch_half_width_mm: half width ``|y_M|`` of the vertical slice around the centreline.
        order: polynomial order of the profile fit (≥ 2).
        clamped: impose ``z'(x0) = 0`` at the knife start.
        start_search_mm: ``(lo, hi)`` x-range in which the clamp edge (z discontinuity) is searched.
        min_jump_mm: smallest z drop from the clamp top to the blade that counts as the discontinuity.
        z_min_mm: points below this z (background, the plastered surface) are dropped.
        bin_mm: x-bin of the discontinuity search.
        min_points: fewest blade points for a fit.
        outlier_mad: drop fit residuals above this many MADs and refit once (0 = off).
        dequantize: integer depth → level-crossing samples (see ``depth_to_points``).
    """

    patch_half_width_mm: float = 10.0
    order: int = 5
    clamped: bool = True
    start_search_mm: tuple[float, float] = (-15.0, 15.0)
    min_jump_mm: float = 1.5
    z_min_mm: float = -8.0
    bin_mm: float = 1.0
    min_points: int = 30
    outlier_mad: float = 6.0
    dequantize: bool = True

    def validate(self) -> None:
        super().validate()
        if not (isinstance(self.order, int) and 2 <= self.order <= 8):
            raise ValueError(f"LabelParams.order must be an int in [2, 8], got {self.order!r}")
        for name in ("patch_half_width_mm", "min_jump_mm", "bin_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LabelParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.start_search_mm[0] < self.start_search_mm[1]:
            raise ValueError(f"LabelParams.start_search_mm must be (lo, hi) with lo < hi, got {self.start_search_mm}")
        if self.min_points < self.order + 2:
            raise ValueError(f"LabelParams.min_points must be >= order + 2, got {self.min_points}")


@dataclasses.dataclass(frozen=True)
class ProfileFit:
    """Result of one image: labels plus what the fit saw (for plots/debugging)."""

    dx_mm: float
    dz_mm: float
    dphi_deg: float
    x0_mm: float  # knife start (clamp edge) in the mount frame
    z0_mm: float  # mid-surface z at the start
    coef: np.ndarray  # back-face polynomial in u = x − x0, lowest order first
    n_points: int
    rms_mm: float  # fit residual

    @property
    def labels(self) -> np.ndarray:
        return np.array([self.dx_mm, self.dz_mm, self.dphi_deg])


def depth_to_points(
    depth: np.ndarray, K: np.ndarray, T_mount_cam: np.ndarray, depth_scale_mm: float = 1.0, dequantize: bool = True
) -> np.ndarray:
    """Back-project a depth image into the mount frame.

    Args:
        depth: ``(H, W)`` depth along the optical axis (uint16 or float), ``depth_scale_mm`` mm per unit; 0 = none.
        K: ``(3, 3)`` intrinsics at the depth resolution (OpenCV: pixel centres at integer ``u, v``).
        T_mount_cam: ``(4, 4)`` camera pose in the mount frame, translation in metres.
        depth_scale_mm: mm per depth unit.
        dequantize: for integer depth, use the level crossings between neighbouring pixels (see
            ``_level_crossings``) instead of the raw staircase.

    Returns:
        ``(n, 3)`` points ``(x, y, z)`` in mm in the mount frame (valid pixels only).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) image, got shape {depth.shape}")
    K = np.asarray(K, float)
    T = np.asarray(T_mount_cam, float)
    if K.shape != (3, 3) or T.shape != (4, 4) or not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
        raise ValueError(f"K must be finite (3, 3) and T_mount_cam finite (4, 4), got {K.shape}, {T.shape}")
    if dequantize and np.issubdtype(depth.dtype, np.integer):
        u, v, z = _level_crossings(depth.astype(np.int64))
    else:
        v, u = np.nonzero(depth > 0)
        u, v = u.astype(np.float64), v.astype(np.float64)
        z = depth[v.astype(int), u.astype(int)].astype(np.float64)
    z = z * depth_scale_mm
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pc @ T[:3, :3].T + T[:3, 3] * 1e3


def _level_crossings(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-quantum samples of an integer depth image.

    Where two 4-neighbours differ by exactly one unit, the surface passes the half level between them, so emit
    ``(midpoint, d + ½)``. A plateau of one integer depth is flat in the raw data (a ±½-unit staircase that biases a
    polynomial's end slope); its edges are not.
    """
    us, vs, zs = [], [], []
    for axis in (0, 1):
        a = d[:-1, :] if axis == 0 else d[:, :-1]
        b = d[1:, :] if axis == 0 else d[:, 1:]
        vv, uu = np.nonzero((a > 0) & (b > 0) & (np.abs(a - b) == 1))
        zs.append(0.5 * (a[vv, uu] + b[vv, uu]))
        us.append(uu + (0.5 if axis == 1 else 0.0))
        vs.append(vv + (0.5 if axis == 0 else 0.0))
    return np.concatenate(us).astype(float), np.concatenate(vs).astype(float), np.concatenate(zs).astype(float)


def _find_start(x: np.ndarray, z: np.ndarray, p: LabelParams) -> tuple[float, float]:
    """Clamp edge ``x0`` from the largest z drop between neighbouring x-bins; returns ``(x0, z_blade_top)``."""
    lo, hi = p.start_search_mm
    sel = (x >= lo) & (x <= hi)
    if sel.sum() < 4:
        raise ValueError(f"no points in the start search range x in [{lo}, {hi}] mm: cannot find the clamp edge")
    xs, zs = x[sel], z[sel]
    edges = np.arange(lo, hi + p.bin_mm, p.bin_mm)
    idx = np.digitize(xs, edges) - 1
    occ = np.unique(idx)
    med = np.array([np.median(zs[idx == i]) for i in occ])
    if len(occ) < 2:
        raise ValueError("too few occupied x-bins near the clamp to find the z discontinuity")
    drops = med[:-1] - med[1:]
    k = int(np.argmax(drops))
    if drops[k] < p.min_jump_mm:
        raise ValueError(
            f"no z discontinuity >= {p.min_jump_mm} mm found in x in [{lo}, {hi}] mm (largest drop {drops[k]:.2f} mm): "
            "is the clamp edge in view?"
        )
    z_hi, z_lo = med[k], med[k + 1]
    thr = 0.5 * (z_hi + z_lo)
    top = sel & (z > thr) & (x <= edges[occ[k] + 1] + p.bin_mm)
    xt = np.sort(x[top])
    # The last clamp-top sample lies on average half a sample spacing before the true edge.
    gap = float(np.median(np.diff(np.unique(np.round(xt, 3))))) if len(xt) > 2 else 0.0
    step = min(gap, p.bin_mm) if gap > 0 else 0.0
    return float(xt.max() + 0.5 * step), float(z_lo)


def _fit(u: np.ndarray, z: np.ndarray, p: LabelParams) -> np.ndarray:
    powers = [0] + list(range(2 if p.clamped else 1, p.order + 1))
    scale = max(float(np.max(np.abs(u))), 1.0)
    A = np.stack([(u / scale) ** k for k in powers], axis=1)
    keep = np.ones(len(u), bool)
    for _ in range(2 if p.outlier_mad > 0 else 1):
        c, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        r = z - A @ c
        mad = max(float(np.median(np.abs(r[keep] - np.median(r[keep])))), 0.02)
        keep = np.abs(r) <= p.outlier_mad * 1.4826 * mad
        if keep.sum() < p.min_points:
            break
    coef = np.zeros(p.order + 1)
    for k, ck in zip(powers, c, strict=True):
        coef[k] = ck / scale**k
    return coef


def labels_from_points(
    points_mm: np.ndarray,
    length_mm: float,
    thickness_mm: float,
    params: LabelParams | None = None,
    start_points_mm: np.ndarray | None = None,
) -> ProfileFit:
    """Labels from a mount-frame point cloud ``(n, 3)`` in mm (see module docstring).

    ``start_points_mm`` (default: ``points_mm``) is the cloud in which the clamp edge is searched; the depth
    entry point passes the raw pixel cloud there and the de-quantized one for the fit.
    """
    p = params or LabelParams()
    p.validate()
    pts = np.asarray(points_mm, float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm must be (n, 3), got shape {pts.shape}")
    if not (length_mm > 0 and thickness_mm >= 0):
        raise ValueError(f"length_mm must be > 0 and thickness_mm >= 0, got {length_mm}, {thickness_mm}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    sl = pts[(np.abs(pts[:, 1]) <= p.patch_half_width_mm) & (pts[:, 2] >= p.z_min_mm)]
    if len(sl) < p.min_points:
        raise ValueError(f"only {len(sl)} points in the slice |y| <= {p.patch_half_width_mm} mm (need {p.min_points})")
    x, z = sl[:, 0], sl[:, 2]
    if start_points_mm is None:
        x0, _ = _find_start(x, z, p)
    else:
        sp = np.asarray(start_points_mm, float)
        sp = sp[(np.abs(sp[:, 1]) <= p.patch_half_width_mm) & (sp[:, 2] >= p.z_min_mm)]
        x0, _ = _find_start(sp[:, 0], sp[:, 2], p)
    blade = (x > x0) & (x <= x0 + length_mm + 2.0)
    # Drop clamp-top points that may fall just past x0 (they sit well above the blade start).
    if blade.sum() < p.min_points:
        raise ValueError(f"only {int(blade.sum())} blade points between x0={x0:.1f} and x0+L (need {p.min_points})")
    u, zb = x[blade] - x0, z[blade]
    coef = _fit(u, zb, p)
    rms = float(np.sqrt(np.mean((np.polynomial.polynomial.polyval(u, coef) - zb) ** 2)))
    # Back face → mid-surface: offset by t/2 against the face normal n = (−sin θ, cos θ).
    uu = np.linspace(0.0, 1.6 * length_mm, 8001)
    zf = np.polynomial.polynomial.polyval(uu, coef)
    dz = np.polynomial.polynomial.polyval(uu, np.polynomial.polynomial.polyder(coef))
    th = np.arctan(dz)
    h = 0.5 * thickness_mm
    xm, zm = uu + h * np.sin(th), zf - h * np.cos(th)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xm), np.diff(zm)))])
    if s[-1] < length_mm:
        raise ValueError(f"fitted profile too short ({s[-1]:.1f} mm < L={length_mm} mm)")
    xt, zt, tt = (float(np.interp(length_mm, s, a)) for a in (xm, zm, th))
    return ProfileFit(
        dx_mm=length_mm - (xt - xm[0]),
        dz_mm=zt - zm[0],
        dphi_deg=math.degrees(tt),
        x0_mm=x0,
        z0_mm=float(zm[0]),
        coef=coef,
        n_points=int(blade.sum()),
        rms_mm=rms,
    )


def labels_from_depth(
    depth: np.ndarray,
    K: np.ndarray,
    T_mount_cam: np.ndarray,
    length_mm: float,
    thickness_mm: float,
    params: LabelParams | None = None,
    depth_scale_mm: float = 1.0,
) -> ProfileFit:
    """Labels ``(dx_mm, dz_mm, dphi_deg)`` of one depth image (``ProfileFit.labels``); raises ``ValueError``."""
    p = params or LabelParams()
    raw = depth_to_points(depth, K, T_mount_cam, depth_scale_mm, dequantize=False)
    if not (p.dequantize and np.issubdtype(np.asarray(depth).dtype, np.integer)):
        return labels_from_points(raw, length_mm, thickness_mm, p)
    pts = depth_to_points(depth, K, T_mount_cam, depth_scale_mm, dequantize=True)
    return labels_from_points(pts, length_mm, thickness_mm, p, start_points_mm=raw)
