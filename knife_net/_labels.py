"""Labels from a depth image — the thesis's point-cloud pipeline (§6.3.2), usable on real RealSense recordings.

depth (uint16 mm) + intrinsics + ``T_mount_cam`` → point cloud in the mount frame → vertical slice ``|y| ≤ w``
around the blade centreline → knife start from the z discontinuity at the clamp edge → cubic fit of the blade's
back face → filter by knife length (points whose foot point lies past arc length ``L`` are not blade) → tip where
the arc length from the start reaches ``L``, tip angle from the fitted tangent. Only what a recording has is used:
the depth image, the intrinsics, the calibrated ``T_mount_cam`` and the knife's length and thickness.

Two curve models (:attr:`LabelParams.model`):

* ``"arc"`` (default) — the mid-surface centreline in its intrinsic form, the tangent angle a cubic in the arc
  length ``σ = s/L``: ``θ = b2 (σ² − 2σ) + b3 (σ³ − 3σ)``, i.e. ``θ(0) = 0`` (the blade leaves the clamp along the
  clamp's top face) and ``θ'(L) = 0`` (no bending moment at a tip loaded by a contact force);
  ``r(s) = (x0, z0) + ∫ (cos θ, sin θ) ds`` and the back face ``r + (t/2) n`` is fitted to the points. Length is
  built in, the tip angle is ``θ(L)``, a steep depth profile costs nothing, and over the elastica's range (tip
  angles to 78°) this cubic stays within 0.2° of the exact shape. ``moment_free_tip=False`` frees ``θ'(L)``.
* ``"zx"`` — the thesis's literal form: a polynomial ``z(x)`` of the back face in ``u = x − x0`` (clamped:
  ``z = c0 + c2 u² + c3 u³ + …``), offset by ``t/2`` to the mid-surface, the tip where the arc length reaches
  ``L``. Its cubic is biased by up to 2.6° at large deflection (the elastica is not a cubic graph); it is kept to
  measure the thesis's pipeline.

Depth quantization: a uint16 depth says only that the surface lies within ±½ mm of the recorded value along the
pixel's ray. Where the blade faces the camera (tip angles near the camera's 35° tilt) tens of pixels share one
value; a least-squares fit to those plateaus, or one that drops them, tilts the tip by degrees. So the fit measures
each point's error along its ray and charges only the part beyond half a quantum (a quadratic hinge, plus a small
pull to the middle of what the quanta allow), Gauss–Newton with Huber weights and an outlier cut.

The knife start ``x0`` is bracketed by the rays of the camera: the last clamp-top sample lies before the clamp
edge, and the first blade sample's ray, traced back to the clamp-top height, passes after it (the camera looks
over the clamp at the blade, which the edge shadows); ``x0`` is the middle of that bracket (±½ pixel).

Limits: a tip moment (a blade pressed flat onto the surface) violates ``θ'(L) = 0`` and biases Δφ by about
``−8° · μ`` (``μ = M L / EI``) — the depth cannot tell it apart; the clamp edge and the tip must be in view (a tip
more than ``max_tip_gap_mm`` of arc beyond the last blade sample is refused); the blade is taken as planar (no
twist across the slice) and bent toward the camera side.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cfw_learn import Config

__all__ = [
    "LABEL_MODELS",
    "LabelParams",
    "ProfileFit",
    "depth_to_mount_points",
    "labels_from_depth",
    "labels_from_points",
]

LABEL_MODELS = ("arc", "zx")
"""Curve models of :class:`LabelParams` (see the module docstring)."""

_GRID = 500  # arc-length samples over [0, L] of the "arc" model
_MIDDLE_PULL = 1e-3  # weight of the squared depth error inside the quantum, against the hinge's outside it


@dataclasses.dataclass
class LabelParams(Config):
    """Settings of the point-cloud label pipeline (mm).

    Attributes:
        patch_half_width_mm: half width ``|y_M|`` of the vertical slice around the centreline.
        model: ``"arc"`` (cubic tangent angle in arc length) or ``"zx"`` (the thesis's polynomial ``z(x)``).
        order: polynomial order of the fit (``θ(s)`` for ``arc``, ``z(x)`` for ``zx``).
        clamped: impose a zero start slope (``θ(0) = 0``, ``z'(x0) = 0``).
        moment_free_tip: ``arc`` only: no bending moment at the tip, ``θ'(L) = 0`` — the knife is loaded by a
            contact force at its tip edge. Set it ``False`` for blades that carry a tip moment.
        start_search_mm: ``(lo, hi)`` x-range in which the clamp edge (z discontinuity) is searched.
        min_jump_mm: smallest z drop from the clamp top to the blade that counts as the discontinuity.
        z_min_mm: points below this z (background, the plastered surface) are dropped.
        bin_mm: x-bin of the discontinuity search.
        min_points: fewest blade points for a fit.
        max_tip_gap_mm: largest arc length between the farthest blade sample and the tip; beyond it the tip is
            taken as out of view and the frame is refused (the fit would extrapolate).
        huber_mm: smallest Huber scale of the robust fit (the scale is ``max(huber_mm, 1.4826 MAD)``).
        outlier_mad: points with residuals above this many robust scales get no weight (0: Huber only).
    """

    patch_half_width_mm: float = 10.0
    model: str = "arc"
    order: int = 3
    clamped: bool = True
    moment_free_tip: bool = True
    start_search_mm: tuple[float, float] = (-15.0, 15.0)
    min_jump_mm: float = 1.5
    z_min_mm: float = -8.0
    bin_mm: float = 1.0
    min_points: int = 30
    max_tip_gap_mm: float = 10.0
    huber_mm: float = 0.3
    outlier_mad: float = 6.0

    def validate(self) -> None:
        super().validate()
        if self.model not in LABEL_MODELS:
            raise ValueError(f"LabelParams.model must be one of {LABEL_MODELS}, got {self.model!r}")
        if not (isinstance(self.order, int) and 2 <= self.order <= 8):
            raise ValueError(f"LabelParams.order must be an int in [2, 8], got {self.order!r}")
        for name in ("patch_half_width_mm", "min_jump_mm", "bin_mm", "huber_mm", "max_tip_gap_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LabelParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.outlier_mad >= 0:
            raise ValueError(f"LabelParams.outlier_mad must be >= 0, got {self.outlier_mad!r}")
        if not (len(self.start_search_mm) == 2 and self.start_search_mm[0] < self.start_search_mm[1]):
            raise ValueError(f"LabelParams.start_search_mm must be (lo, hi) with lo < hi, got {self.start_search_mm}")
        if self.min_points < self.order + 2:
            raise ValueError(f"LabelParams.min_points must be >= order + 2, got {self.min_points}")


@dataclasses.dataclass(frozen=True)
class ProfileFit:
    """Result of one image: labels plus what the fit saw (for plots and quality gating).

    Attributes:
        dx_mm, dz_mm, dphi_deg: the labels (docs/DATASET.md).
        x0_mm: knife start (clamp edge) in the mount frame.
        z0_mm: mid-surface z at the start.
        model: the curve model (:data:`LABEL_MODELS`).
        coef: ``arc``: ``θ(s)`` coefficients in ``s`` (mm) from order 0 up; ``zx``: the back-face polynomial in
            ``u = x − x0``, lowest order first.
        n_points: blade points of the final fit.
        rms_mm: RMS of their residuals: depth along the pixel rays (``arc`` with a camera pose), orthogonal
            distance (``arc`` without), vertical (``zx``).
        excess_mm: RMS of the part of the residuals beyond half the depth quantum (what the quantization cannot
            explain; ``rms_mm`` without a quantum).
        tip_gap_mm: arc length between the farthest blade sample and the tip (at most ``max_tip_gap_mm``).
        length_mm, thickness_mm: the knife the labels are for.
    """

    dx_mm: float
    dz_mm: float
    dphi_deg: float
    x0_mm: float
    z0_mm: float
    model: str
    coef: np.ndarray
    n_points: int
    rms_mm: float
    excess_mm: float
    tip_gap_mm: float
    length_mm: float
    thickness_mm: float

    @property
    def labels(self) -> np.ndarray:
        """``(3,)`` ``[dx_mm, dz_mm, dphi_deg]``."""
        return np.array([self.dx_mm, self.dz_mm, self.dphi_deg])

    def centreline(self, n: int = 201) -> np.ndarray:
        """``(n, 2)`` mid-surface ``(x, z)`` in the mount frame at arc lengths ``linspace(0, L, n)``."""
        if self.model == "arc":
            s, x, z, _ = _arc_curve(self.coef, self.x0_mm, self.z0_mm, self.length_mm, 0.0)
        else:
            s, x, z, _ = _zx_midsurface(self.coef, self.x0_mm, self.length_mm, self.thickness_mm)
        sq = np.linspace(0.0, self.length_mm, n)
        return np.stack([np.interp(sq, s, x), np.interp(sq, s, z)], axis=1)


# ------------------------------------------------------------------------------------------------ the cloud
def depth_to_mount_points(
    depth: np.ndarray, K: np.ndarray, T_mount_cam: np.ndarray, depth_scale_mm: float = 1.0
) -> np.ndarray:
    """Back-project a depth image into the mount frame.

    Args:
        depth: ``(H, W)`` depth along the optical axis (uint16 or float), ``depth_scale_mm`` mm per unit; 0 = none.
        K: ``(3, 3)`` intrinsics at the depth resolution (OpenCV: pixel centres at integer ``u, v``).
        T_mount_cam: ``(4, 4)`` camera pose in the mount frame, translation in metres.
        depth_scale_mm: mm per depth unit.

    Returns:
        ``(n, 3)`` points ``(x, y, z)`` in mm in the mount frame (valid pixels only).
    """
    depth = _check_depth(depth)
    K, T = _check_camera(K, T_mount_cam)
    if not (math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
        raise ValueError(f"depth_scale_mm must be > 0, got {depth_scale_mm!r}")
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    u, v = u.astype(np.float64), v.astype(np.float64)
    z = z * depth_scale_mm
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pc @ T[:3, :3].T + T[:3, 3] * 1e3


def _check_depth(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or min(depth.shape) < 2:
        raise ValueError(f"depth must be a 2-D (H, W) image, got shape {depth.shape}")
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"depth must be an integer or float image, got dtype {depth.dtype}")
    if np.issubdtype(depth.dtype, np.floating) and not np.all(np.isfinite(depth)):
        raise ValueError("depth must be finite (0 = no return), got NaN or inf values")
    return depth


def _check_camera(K: np.ndarray, T_mount_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must be a finite (3, 3) camera matrix with fx, fy > 0, got shape {K.shape}")
    return K, _check_pose(T_mount_cam)


def _check_pose(T_mount_cam: np.ndarray) -> np.ndarray:
    T = np.asarray(T_mount_cam, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_mount_cam must be a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_mount_cam's rotation block must be a proper rotation (R^T R = I, det R = +1)")
    return T


# ------------------------------------------------------------------------------------------------ the start
def _find_start(
    x: np.ndarray, z: np.ndarray, p: LabelParams, camera_mm: np.ndarray | None
) -> tuple[float, float, float]:
    """Clamp edge from the largest z drop across a split; returns ``(x0, z_clamp_top, z_blade)``.

    Candidate splits are ``bin_mm`` apart; the drop is the median z over ``3 bin_mm`` before minus that after.

    ``x0`` is the middle between the last clamp-top sample and, with ``camera_mm``, the first blade sample's ray
    traced back to the clamp-top height (without it: the first blade sample itself), found as the threshold that
    best separates the two (a few noisy samples on the wrong side do not move it).
    """
    lo, hi = p.start_search_mm
    sel = (x >= lo) & (x <= hi)
    if sel.sum() < 4:
        raise ValueError(f"no points in the start search range x in [{lo}, {hi}] mm: cannot find the clamp edge")
    o = np.argsort(x[sel])
    xs, zs = x[sel][o], z[sel][o]
    w = 3.0 * p.bin_mm  # medians over this much x on either side of a candidate split
    drops = np.full(int(round((hi - lo) / p.bin_mm)) + 1, -np.inf)
    levels = np.zeros((len(drops), 2))
    for i, c in enumerate(lo + p.bin_mm * np.arange(len(drops))):
        a0, a1, a2 = np.searchsorted(xs, [c - w, c, c + w])
        if a1 - a0 >= 3 and a2 - a1 >= 3:
            levels[i] = np.median(zs[a0:a1]), np.median(zs[a1:a2])
            drops[i] = levels[i, 0] - levels[i, 1]
    k = int(np.argmax(drops))
    if not drops[k] >= p.min_jump_mm:
        raise ValueError(
            f"no z discontinuity >= {p.min_jump_mm} mm found in x in [{lo}, {hi}] mm (largest drop {drops[k]:.2f} mm): "
            "is the clamp edge in view?"
        )
    z_top, z_blade = float(levels[k, 0]), float(levels[k, 1])
    x_split = lo + p.bin_mm * k
    thr, jump = 0.5 * (z_top + z_blade), z_top - z_blade
    win = sel & (np.abs(x - x_split) <= 4.0 * p.bin_mm) & (np.abs(z - thr) < jump)
    xi, zi = x[win], z[win]
    top = zi > thr
    if camera_mm is not None and camera_mm[0] < x_split and camera_mm[2] > z_top:
        # blade samples → where their ray crosses the clamp-top height (the edge shadows the blade behind it)
        xi = np.where(top, xi, camera_mm[0] + (xi - camera_mm[0]) * (camera_mm[2] - z_top) / (camera_mm[2] - zi))
    # the edge: the threshold on xi that best separates clamp-top (before) from blade samples (after)
    o = np.argsort(xi)
    xs, up = xi[o], top[o]
    errors = np.concatenate([[0], np.cumsum(~up)]) + (up.sum() - np.concatenate([[0], np.cumsum(up)]))
    best = np.flatnonzero(errors == errors.min())
    kk = int(best[len(best) // 2])
    if kk == 0 or kk == len(xs):
        raise ValueError(f"the clamp edge near x = {x_split:.1f} mm has samples on one side only")
    x0 = 0.5 * (float(xs[kk - 1]) + float(xs[kk]))
    return x0, z_top, z_blade


# ------------------------------------------------------------------------------------------------ the "arc" model
def _arc_curve(
    coef: np.ndarray, x0: float, z0: float, length_mm: float, extra_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mid-surface samples ``(s, x, z, θ)`` over ``s`` in ``[0, L + extra]`` (``s = L`` is a sample)."""
    h = length_mm / _GRID
    n_extra = int(math.ceil(extra_mm / h))
    s = np.arange(_GRID + 1 + n_extra) * h
    th = np.polynomial.polynomial.polyval(s, coef)
    c, sn = np.cos(th), np.sin(th)
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * h * (c[1:] + c[:-1]))])
    z = z0 + np.concatenate([[0.0], np.cumsum(0.5 * h * (sn[1:] + sn[:-1]))])
    return s, x, z, th


def _arc_basis(p: LabelParams) -> np.ndarray:
    """``(order + 1, m)``: the ``m`` free parameters of ``θ`` → its coefficients in ``σ = s / L``, order 0 up.

    Basis: ``σ^k`` for ``k = 1…order`` (clamped, ``θ(0) = 0``; ``k = 0`` too when not clamped); with
    ``moment_free_tip`` ``σ^k − k σ`` for ``k ≥ 2``, so that ``θ'(L) = 0``.
    """
    cols = []
    if not p.clamped:
        cols.append(np.eye(p.order + 1)[0])
    if p.moment_free_tip:
        for k in range(2, p.order + 1):
            c = np.zeros(p.order + 1)
            c[k], c[1] = 1.0, -float(k)
            cols.append(c)
    else:
        cols += [np.eye(p.order + 1)[k] for k in range(1, p.order + 1)]
    return np.stack(cols, axis=1)


def _lerp(tab: np.ndarray, s: np.ndarray, h: float) -> np.ndarray:
    """Rows of ``tab`` (samples at ``s = 0, h, 2h, …``) linearly interpolated at ``s`` (clamped): ``(len(s), m)``."""
    t = np.clip(s / h, 0.0, len(tab) - 1.000001)
    i = t.astype(np.int64)
    f = (t - i)[:, None]
    return tab[i] * (1.0 - f) + tab[i + 1] * f


def _cumtrapz(f: np.ndarray, h: float) -> np.ndarray:
    """Cumulative trapezoid along axis 0 (equal steps ``h``), starting at 0."""
    out = np.zeros_like(f)
    out[1:] = np.cumsum(0.5 * h * (f[1:] + f[:-1]), axis=0)
    return out


def _fit_arc(
    x: np.ndarray,
    z: np.ndarray,
    ray: np.ndarray | None,
    x0: float,
    init: np.ndarray,
    length_mm: float,
    thickness_mm: float,
    p: LabelParams,
    quantum_mm: float,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss–Newton of ``(z0, θ parameters)`` to the back-face points.

    Returns ``(coef, z0, residuals, foot-point arc lengths, parameters)`` of the points on the blade.

    The residual of a point is its orthogonal distance to the back face, or with ``ray`` (``(n, 2)``: the x-z
    step of each point's pixel ray per unit of depth) its depth error ``e`` along the ray. Integer depth says only
    that the surface lies within ``±½`` quantum of the recorded value, so with ``quantum_mm > 0`` the loss is the
    quadratic hinge ``max(0, |e| − q/2)²`` plus ``_MIDDLE_PULL · e²`` (which picks the middle of what the quanta
    allow); the points get Huber weights and a cut at ``outlier_mad`` robust scales.
    """
    L, half = length_mm, 0.5 * thickness_mm
    M = _arc_basis(p)
    q = np.asarray(init, float).copy()  # [z0, basis parameters]
    to_s = 1.0 / L ** np.arange(p.order + 1)  # σ-coefficients → s-coefficients
    h = L / _GRID
    delta = 0.5 * quantum_mm
    eps = _MIDDLE_PULL if delta > 0 else 1.0
    s_foot = None
    keep = np.ones(len(x), bool)
    e = np.zeros(len(x))
    powers = np.arange(p.order + 1)
    for _ in range(40):
        s, xc, zc, th = _arc_curve((M @ q[1:]) * to_s, x0, q[0], L, 3.0)
        sn, cs = np.sin(th), np.cos(th)
        # per sample: back face (x, z), θ, and d r/d a_k = ∫ n σ^k dσ / L^k (x and z parts) of each parameter
        sk = (s[:, None] / L) ** powers[None, :] @ M
        tab = np.concatenate(
            [
                np.stack([xc - half * sn, zc + half * cs, th], 1),
                _cumtrapz(-sn[:, None] * sk, h),
                _cumtrapz(cs[:, None] * sk, h),
            ],
            axis=1,
        )
        if s_foot is None:
            from scipy.spatial import cKDTree

            s_foot = s[cKDTree(tab[:, :2]).query(np.stack([x, z], 1))[1]]
        for _ in range(2):  # Newton on the foot point (the curve is nearly straight over a step)
            bx, bz, ti = _lerp(tab[:, :3], s_foot, h).T
            s_foot = np.clip(s_foot + (x - bx) * np.cos(ti) + (z - bz) * np.sin(ti), -1.0, s[-1])
        at = _lerp(tab, s_foot, h)
        nx, nz = -np.sin(at[:, 2]), np.cos(at[:, 2])
        r = (x - at[:, 0]) * nx + (z - at[:, 1]) * nz
        m = M.shape[1]
        J = np.empty((len(x), len(q)))  # d r / d q = -n . d r(s)/d q, with d r/d z0 = (0, 1)
        J[:, 0] = -nz
        J[:, 1:] = -(nx[:, None] * at[:, 3 : 3 + m] + nz[:, None] * at[:, 3 + m :])
        if ray is not None:
            g = ray[:, 0] * nx + ray[:, 1] * nz  # normal distance per unit of depth along the ray
            g = np.where(np.abs(g) < 0.1, np.copysign(0.1, g), g)
            e, J = r / g, J / g[:, None]
        else:
            e = r
        keep = (s_foot >= 0.0) & (s_foot <= L)
        if keep.sum() < p.min_points:
            raise ValueError(f"only {int(keep.sum())} points lie on the fitted blade (need {p.min_points})")
        hinge = e - np.clip(e, -delta, delta)
        hk = hinge[keep]
        sig = max(p.huber_mm, 1.4826 * float(np.median(np.abs(hk - np.median(hk)))))
        a = np.abs(hinge) / sig
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12)) * keep
        if p.outlier_mad > 0:
            w = np.where(a > p.outlier_mad, 0.0, w)
        act = (np.abs(e) > delta) * w
        A = (J * act[:, None]).T @ J + eps * (J * w[:, None]).T @ J
        b = (J * act[:, None]).T @ hinge + eps * (J * w[:, None]).T @ e
        step = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(len(q)), b)
        q = q + step
        if np.max(np.abs(step[1:])) < 1e-6 and abs(step[0]) < 1e-4:
            break
    else:
        if np.max(np.abs(step[1:])) > 1e-4 or abs(step[0]) > 1e-2:  # what weight switching leaves is below that
            raise ValueError(f"the profile fit did not converge in 40 Gauss-Newton steps (last step {step})")
    return (M @ q[1:]) * to_s, float(q[0]), e[keep], s_foot[keep], q


def _arc_init(zx_coef: np.ndarray, length_mm: float, thickness_mm: float, p: LabelParams) -> np.ndarray:
    """Start values ``[z0, basis parameters]`` of the arc fit from a ``z(x)`` fit (its tangent angle in ``s``)."""
    s, _x, z, th = _zx_midsurface(zx_coef, 0.0, length_mm, thickness_mm)
    m = s <= length_mm
    A = (s[m, None] / length_mm) ** np.arange(p.order + 1)[None, :] @ _arc_basis(p)
    a, *_ = np.linalg.lstsq(A, th[m], rcond=None)
    return np.concatenate([[z[0]], a])


# ------------------------------------------------------------------------------------------------ the "zx" model
def _fit_zx(u: np.ndarray, z: np.ndarray, order: int, clamped: bool, p: LabelParams) -> np.ndarray:
    powers = [0] + list(range(2 if clamped else 1, order + 1))
    scale = max(float(np.max(np.abs(u))), 1.0)
    A = np.stack([(u / scale) ** k for k in powers], axis=1)
    keep = np.ones(len(u), bool)
    for _ in range(3):
        c, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        r = z - A @ c
        mad = max(float(np.median(np.abs(r[keep] - np.median(r[keep])))), 0.02)
        new = np.abs(r) <= max(p.outlier_mad, 3.0) * 1.4826 * mad
        if new.sum() < p.min_points or np.array_equal(new, keep):
            break
        keep = new
    coef = np.zeros(order + 1)
    for k, ck in zip(powers, c, strict=True):
        coef[k] = ck / scale**k
    return coef


def _zx_midsurface(
    coef: np.ndarray, x0: float, length_mm: float, thickness_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mid-surface of a back-face polynomial ``z(u)``: ``(s, x, z, θ)``, offset by ``t/2`` against the normal."""
    uu = np.linspace(0.0, 1.6 * length_mm, 8001)
    zf = np.polynomial.polynomial.polyval(uu, coef)
    th = np.arctan(np.polynomial.polynomial.polyval(uu, np.polynomial.polynomial.polyder(coef)))
    h = 0.5 * thickness_mm
    xm, zm = x0 + uu + h * np.sin(th), zf - h * np.cos(th)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xm), np.diff(zm)))])
    if s[-1] < length_mm:
        raise ValueError(f"fitted profile too short ({s[-1]:.1f} mm < L={length_mm} mm)")
    return s, xm, zm, th


# ------------------------------------------------------------------------------------------------ entry points
def labels_from_points(
    points_mm: np.ndarray,
    length_mm: float,
    thickness_mm: float,
    params: LabelParams | None = None,
    T_mount_cam: np.ndarray | None = None,
    depth_quantum_mm: float = 0.0,
) -> ProfileFit:
    """Labels from a mount-frame point cloud ``(n, 3)`` in mm (see the module docstring).

    Args:
        points_mm: the back-projected depth (or any cloud of the blade's back face and the clamp top).
        length_mm: the knife's free length ``L``.
        thickness_mm: its thickness ``t`` (the camera sees the back face, ``t/2`` above the mid-surface).
        params: pipeline settings.
        T_mount_cam: ``(4, 4)`` pose of the camera that saw the points (metres). It brackets the clamp edge between
            pixel rays and lets the fit weigh each point's error along its ray. Without it the start is the middle
            between the last clamp-top and the first blade sample (which the edge's shadow on the blade biases
            toward the tip) and the fit uses orthogonal distances.
        depth_quantum_mm: the depth's resolution (1 for uint16 millimetres); needs ``T_mount_cam``.

    Raises:
        ValueError: bad input, or a frame the pipeline cannot label (no clamp edge, too few blade points).
    """
    p = params or LabelParams()
    p.validate()
    pts = np.asarray(points_mm, float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm must be (n, 3), got shape {pts.shape}")
    if not (math.isfinite(length_mm) and length_mm > 0):
        raise ValueError(f"length_mm must be a finite value > 0, got {length_mm!r}")
    if not (math.isfinite(thickness_mm) and 0 <= thickness_mm < 0.2 * length_mm):
        raise ValueError(f"thickness_mm must be in [0, 0.2 * length_mm), got {thickness_mm!r}")
    if not (math.isfinite(depth_quantum_mm) and depth_quantum_mm >= 0):
        raise ValueError(f"depth_quantum_mm must be >= 0, got {depth_quantum_mm!r}")
    cam = None
    if T_mount_cam is not None:
        T = _check_pose(T_mount_cam)
        cam, axis = T[:3, 3] * 1e3, T[:3, 2]
    elif depth_quantum_mm > 0:
        raise ValueError("depth_quantum_mm > 0 needs T_mount_cam (the error lies along each point's ray)")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    sl = pts[(np.abs(pts[:, 1]) <= p.patch_half_width_mm) & (pts[:, 2] >= p.z_min_mm)]
    if len(sl) < p.min_points:
        raise ValueError(f"only {len(sl)} points in the slice |y| <= {p.patch_half_width_mm} mm (need {p.min_points})")
    x, z = sl[:, 0], sl[:, 2]
    x0, z_top, z_blade = _find_start(x, z, p, cam)
    # blade candidates: past the edge, not on the clamp top, within the knife's length (x_tip <= x0 + L)
    blade = (x > x0) & (x <= x0 + length_mm + 2.0)
    blade &= ~((x < x0 + 2.0 * p.bin_mm) & (z > 0.5 * (z_top + z_blade)))
    if blade.sum() < p.min_points:
        raise ValueError(f"only {int(blade.sum())} blade points between x0={x0:.1f} and x0+L (need {p.min_points})")
    xb, zb = x[blade], z[blade]
    zx_order = p.order if p.model == "zx" else 3
    zx = _fit_zx(xb - x0, zb, zx_order, p.clamped, p)
    if p.model == "zx":
        s, xm, zm, th = _zx_midsurface(zx, x0, length_mm, thickness_mm)
        rms = float(np.sqrt(np.mean((np.polynomial.polynomial.polyval(xb - x0, zx) - zb) ** 2)))
        gap = length_mm - float(np.interp(xb.max(), xm, s))
        _check_tip_seen(gap, p)
        xt, zt, tt = (float(np.interp(length_mm, s, a)) for a in (xm, zm, th))
        return ProfileFit(
            length_mm - (xt - xm[0]), zt - zm[0], math.degrees(tt), x0, float(zm[0]), "zx", zx, len(xb), rms, rms,
            gap, float(length_mm), float(thickness_mm),
        )  # fmt: skip
    ray = None
    if cam is not None:
        d = sl[blade] - cam
        ray = (d / (d @ axis)[:, None])[:, [0, 2]]
    q = _arc_init(zx, length_mm, thickness_mm, p)
    if depth_quantum_mm > 0:  # least squares first: the hinge's flat bottom needs a start inside it
        q = _fit_arc(xb, zb, ray, x0, q, length_mm, thickness_mm, p, 0.0)[4]
    coef, z0, res, s_on, _ = _fit_arc(xb, zb, ray, x0, q, length_mm, thickness_mm, p, depth_quantum_mm)
    _check_tip_seen(length_mm - float(s_on.max()), p)
    s, xc, zc, th = _arc_curve(coef, x0, z0, length_mm, 0.0)
    excess = res - np.clip(res, -0.5 * depth_quantum_mm, 0.5 * depth_quantum_mm)
    return ProfileFit(
        length_mm - (xc[-1] - x0), zc[-1] - z0, math.degrees(th[-1]), x0, z0, "arc", coef, len(res),
        float(np.sqrt(np.mean(res**2))), float(np.sqrt(np.mean(excess**2))), length_mm - float(s_on.max()),
        float(length_mm), float(thickness_mm),
    )  # fmt: skip


def _check_tip_seen(gap_mm: float, p: LabelParams) -> None:
    if gap_mm > p.max_tip_gap_mm:
        raise ValueError(
            f"the last blade sample lies {gap_mm:.1f} mm of arc before the tip (max_tip_gap_mm = {p.max_tip_gap_mm}): "
            "the tip is out of view or hidden"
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
    """Labels ``(dx_mm, dz_mm, dphi_deg)`` of one depth image (``ProfileFit.labels``); raises ``ValueError``.

    Args:
        depth: ``(H, W)`` depth along the optical axis, ``depth_scale_mm`` mm per unit, 0 = no return. Integer
            depth is treated as quantized to one unit (see ``_fit_arc``); float depth as exact up to noise.
        K: ``(3, 3)`` intrinsics at the depth resolution.
        T_mount_cam: ``(4, 4)`` calibrated camera pose in the mount frame (metres).
        length_mm: the knife's free length.
        thickness_mm: the knife's thickness.
        params: pipeline settings.
        depth_scale_mm: mm per depth unit.
    """
    p = params or LabelParams()
    p.validate()
    pts = depth_to_mount_points(depth, K, T_mount_cam, depth_scale_mm)
    quantum = depth_scale_mm if np.issubdtype(np.asarray(depth).dtype, np.integer) else 0.0
    return labels_from_points(pts, length_mm, thickness_mm, p, T_mount_cam, quantum)
