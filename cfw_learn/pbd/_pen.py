"""Virtual-pen calibration (thesis §4.2.1): pivot (Eq 4.4), orientation (Eq 4.5) and line pen (Eq 4.6–4.8).

The motion-capture system reports the pose ``T_0^I`` of the marker centroid; the pen tip is
``T_0^P = T_0^I · T_I^P`` (Eq 4.3) and a measured point is ``[x y z qx qy qz qw]`` (Eq 4.9).
Every function here works on recorded arrays of marker poses, ``(N, 4, 4)`` transforms or ``(N, 7)``
poses, metres and radians; the statistics are reported in millimetres and degrees as in Tables 4.2–4.5.

* :func:`pivot_calibration` — the tip is held in a fixed point while the markers move. Eq 4.4 is
  minimized with Nelder–Mead (as in the thesis) from the closed-form linear least-squares pivot solution
  ``R_i p + t_i = c`` (which is also returned as a cross-check), with optional robust outlier rejection.
  Its conditioning is reported (:attr:`PivotResult.condition`, the condition number of that linear system, about
  ``2 / θ`` for an RMS tilt ``θ`` (rad) about the least-excited axis) and a poorly conditioned spread warns: a
  tilt of ±3° gives ~46 and tip errors of several mm with mocap-like noise (they grow about as ``condition²``).
* :func:`orientation_calibration` — the tip is placed in holes of known inclination; Eq 4.5 is maximized
  over yaw-pitch-roll of ``R_I^P`` with Nelder–Mead; the closed-form optimum of the tip axis (normalized
  mean of ``R_ijᵀ z_ref,i``) is the cross-check. Only the tip axis is observable (the tip is axially
  symmetric); the spin about it is left as found.
* :func:`line_pen_calibration` — phase 1 = two independent pivot calibrations (:func:`line_pen_phase1`);
  phase 2 re-optimizes both tips on the 1 cm hole tool with ``α f_c1 + β f_c2`` (Eq 4.6). ``f_c1`` (Eq 4.7)
  is the distance of the slave tip at position ``i`` to the master tip at ``i + offset``; ``f_c2`` (Eq 4.8)
  scores the alignment of each measured line with the mean line. Eq 4.8 as printed (a sum of scalar
  products to be *minimized*) would push the lines to be perpendicular; it is implemented as the sine of
  the deviation, ``‖v_avg × v_meas‖``, which vanishes when aligned.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
import scipy.spatial.distance

from .._spatial import make_transform, matrix_to_pose7, matrix_to_rpy, pose7_to_matrix, rpy_to_matrix

log = logging.getLogger(__name__)

__all__ = [
    "PivotResult",
    "OrientationResult",
    "LinePenResult",
    "as_poses",
    "tip_poses",
    "tip_points",
    "pivot_lstsq",
    "pivot_calibration",
    "orientation_calibration",
    "line_pen_phase1",
    "line_pen_calibration",
    "error_stats",
]


# ------------------------------------------------------------------------------------------------ helpers
def as_poses(T, name: str = "T_0_I", min_count: int = 1, tol: float = 1e-6) -> np.ndarray:
    """Validate marker poses: ``(..., 4, 4)`` rigid transforms or ``(..., 7)`` ``[x y z qx qy qz qw]`` (Eq 4.9).

    Returns:
        ``float64`` transforms ``(..., 4, 4)``.

    Raises:
        ValueError: naming ``name``: wrong shape, too few poses, non-finite values, non-rigid matrices.
    """
    try:
        a = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of (N, 4, 4) transforms or (N, 7) poses") from None
    if a.ndim >= 1 and a.shape[-1] == 7:
        if not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite")
        if (np.linalg.norm(a[..., 3:], axis=-1) < 1e-12).any():
            raise ValueError(f"{name} contains a zero quaternion; expected [x y z qx qy qz qw] poses")
        a = pose7_to_matrix(a)
    if a.ndim < 2 or a.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4) or (..., 7), got {a.shape}")
    n = int(np.prod(a.shape[:-2]))
    if n < min_count:
        raise ValueError(f"{name} holds {n} poses; expected at least {min_count}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    R = a[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    if err > tol or (np.linalg.det(R) < 0).any() or np.abs(a[..., 3, :] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{name} must hold rigid transforms (orthonormal rotation, det +1, last row 0 0 0 1)")
    return a


def _vec3(v, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 finite numbers (m)") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be 3 finite numbers (m), got {v!r}")
    return a


def tip_poses(T_0_I, T_I_P) -> np.ndarray:
    """Tip poses ``T_0^P = T_0^I · T_I^P`` (Eq 4.3) ``(..., 4, 4)``."""
    return as_poses(T_0_I) @ as_poses(T_I_P, "T_I_P")


def tip_points(T_0_I, T_I_P) -> np.ndarray:
    """Measured points ``[x y z qx qy qz qw]`` (Eq 4.9) ``(..., 7)`` of the tip for recorded marker poses."""
    return matrix_to_pose7(tip_poses(T_0_I, T_I_P))


def error_stats(values) -> dict[str, float]:
    """``mean, std, rms, min, max`` of a set of errors (the rows of Tables 4.2–4.5)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("values is empty: expected at least one error value")
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "rms": float(np.sqrt(np.mean(v**2))),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) between vectors ``(..., 3)``, robust near 0 and π (atan2 of sine and cosine)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    s = np.linalg.norm(np.cross(a, b), axis=-1)
    c = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(s, c))


# ------------------------------------------------------------------------------------------ pivot (Eq 4.4)
@dataclass(frozen=True)
class PivotResult:
    """Pivot calibration of a point tip.

    Attributes:
        p_I: Tip position in the marker frame ``P*`` (m), the translation of ``T_I^P``.
        p_0: The fixed pivot point in the mocap frame (m).
        T_I_P: ``(4, 4)`` with identity rotation (only the translation is calibrated here).
        residuals_mm: Distance of each transformed point to their mean (mm), inliers only (Table 4.2).
        stats_mm: :func:`error_stats` of ``residuals_mm``.
        inliers: Mask of the samples used ``(N,)``.
        p_I_lstsq: Closed-form linear least-squares tip position (m), the cross-check.
        excursion_deg: RMS rotation excursion about the least-excited axis (deg; 0 = degenerate).
        condition: Condition number of the linear pivot system ``[R_i  −I] [p; c] = −t_i`` over the inliers
            (≈ ``2 / excursion`` in rad; ~5 for a ±30° tilt cone, ~46 for ±3°): how much the tip error is amplified.
        method: ``"nelder-mead"`` or ``"lstsq"``.
        nm_iterations: Nelder–Mead iterations (0 for ``lstsq``).
    """

    p_I: np.ndarray
    p_0: np.ndarray
    T_I_P: np.ndarray = field(repr=False)
    residuals_mm: np.ndarray = field(repr=False)
    stats_mm: dict[str, float]
    inliers: np.ndarray = field(repr=False)
    p_I_lstsq: np.ndarray
    excursion_deg: float
    condition: float
    method: str
    nm_iterations: int = 0


def _excursion(R: np.ndarray) -> float:
    """RMS rotation excursion (rad) about the least-excited axis: σ_min of the stacked ``R_i − R̄``, / √N."""
    B = (R - R.mean(axis=0)).reshape(-1, 3)
    return float(np.linalg.svd(B, compute_uv=False)[-1] / np.sqrt(len(R)))


def _pivot_system(R: np.ndarray) -> np.ndarray:
    """The matrix ``[R_i  −I]`` stacked ``(3N, 6)`` of the linear pivot system over ``(p, c)``."""
    return np.concatenate([R, -np.broadcast_to(np.eye(3), R.shape)], axis=2).reshape(-1, 6)


def _condition(R: np.ndarray) -> float:
    sv = np.linalg.svd(_pivot_system(R), compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")


def pivot_lstsq(T_0_I, min_excursion_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form pivot calibration: least squares of ``R_i p + t_i = c`` over ``(p, c)``.

    Args:
        T_0_I: Marker poses ``(N, 4, 4)`` or ``(N, 7)`` recorded with the tip held in a fixed point.
        min_excursion_deg: Reject data whose RMS rotation about some axis is below this (deg).

    Returns:
        ``(p_I, p_0)``: the tip in the marker frame and the pivot point in the mocap frame (m).

    Raises:
        ValueError: Degenerate data (no rotation, or rotation about a single axis only).
    """
    T = as_poses(T_0_I, "T_0_I", min_count=3).reshape(-1, 4, 4)
    R, t = T[:, :3, :3], T[:, :3, 3]
    exc = np.degrees(_excursion(R))
    if not exc >= min_excursion_deg:
        raise ValueError(
            f"T_0_I: degenerate pivot data, the rotation excursion about the least-excited axis is {exc:.3g} deg; "
            f"expected >= {min_excursion_deg} deg (rotate the pen about at least two axes around its fixed tip)"
        )
    x = np.linalg.lstsq(_pivot_system(R), -t.reshape(-1), rcond=None)[0]
    return x[:3], x[3:]


def _pivot_residuals(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    X = T[:, :3, :3] @ p + T[:, :3, 3]
    return np.linalg.norm(X - X.mean(axis=0), axis=1)


def _eq44(p: np.ndarray, R: np.ndarray, t: np.ndarray) -> float:
    """Eq 4.4 normalized: mean over ordered pairs ``(i, j)`` of ``‖T_i P − T_j P‖`` (m)."""
    X = R @ p + t
    n = len(X)
    return float(2.0 * scipy.spatial.distance.pdist(X).sum() / (n * n))


def _nelder_mead(fun, x0: np.ndarray, step: float, xatol: float, fatol: float, maxiter: int, restarts: int = 2):
    """Nelder–Mead with an axis-aligned initial simplex of edge ``step``, restarted from its own optimum."""
    x, nit = np.asarray(x0, float), 0
    fx = fun(x)
    for _ in range(restarts + 1):
        simplex = np.vstack([x, x + step * np.eye(len(x))])
        opts = {"xatol": xatol, "fatol": fatol, "maxiter": maxiter, "maxfev": 4 * maxiter, "initial_simplex": simplex}
        r = scipy.optimize.minimize(fun, x, method="Nelder-Mead", options={**opts, "adaptive": len(x) > 3})
        nit += int(r.nit)
        improved = r.fun < fx - fatol
        if r.fun <= fx:
            x, fx = r.x, float(r.fun)
        if not improved:
            break
        step = max(step * 0.1, 10 * xatol)
    return x, fx, nit


def pivot_calibration(
    T_0_I,
    method: str = "nelder-mead",
    init: str | np.ndarray = "lstsq",
    outlier_k: float | None = 4.0,
    min_excursion_deg: float = 1.0,
    max_condition: float | None = 20.0,
    xatol: float = 1e-11,
    maxiter: int = 4000,
) -> PivotResult:
    """Point-tip pivot calibration (Eq 4.4).

    Args:
        T_0_I: Marker poses ``(N, 4, 4)`` / ``(N, 7)`` with the tip fixed (N ≥ 3).
        method: ``"nelder-mead"`` (Eq 4.4, the thesis) or ``"lstsq"`` (closed form only).
        init: Nelder–Mead start: ``"lstsq"`` (the closed form), ``"zero"`` (``P = 0``, no prior) or a ``(3,)`` guess.
        outlier_k: Reject samples whose residual exceeds ``outlier_k`` robust sigmas (MAD) of the closed-form
            fit (iterated); ``None`` keeps every sample.
        min_excursion_deg: Degeneracy threshold, see :func:`pivot_lstsq`.
        max_condition: Warn (``UserWarning``) when :attr:`PivotResult.condition` exceeds this (``None``: never).
            The default 20 is a tilt of about ±7° about the least-excited axis; with mocap-like noise
            (0.15 mm, 0.25°) the tip is then ~1 mm off, at ±3° (condition ~46) ~4 mm, at ±2° (~70) ~8 mm.
        xatol: Nelder–Mead position tolerance (m).
        maxiter: Nelder–Mead iteration cap per restart.

    Returns:
        :class:`PivotResult`.

    Raises:
        ValueError: Bad poses, degenerate data (no rotation), unknown ``method``/``init``, too many outliers.
    """
    if method not in ("nelder-mead", "lstsq"):
        raise ValueError(f"method = {method!r}: expected 'nelder-mead' or 'lstsq'")
    if outlier_k is not None and not (np.isfinite(outlier_k) and outlier_k > 1):
        raise ValueError(f"outlier_k = {outlier_k!r}: expected a factor > 1 or None")
    if max_condition is not None and not (np.isfinite(max_condition) and max_condition >= 1):
        raise ValueError(f"max_condition = {max_condition!r}: expected a condition number >= 1 or None")
    T = as_poses(T_0_I, "T_0_I", min_count=3).reshape(-1, 4, 4)
    keep = np.ones(len(T), bool)
    p_ls, c_ls = pivot_lstsq(T, min_excursion_deg)
    if outlier_k is not None:
        for _ in range(10):
            r = np.linalg.norm(T[:, :3, :3] @ p_ls + T[:, :3, 3] - c_ls, axis=1)
            scale = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + np.median(r[keep])
            new = r <= max(outlier_k * scale, 1e-7)
            if new.sum() < 3:
                raise ValueError(f"T_0_I: only {int(new.sum())} samples survive outlier rejection; expected >= 3")
            if np.array_equal(new, keep):
                break
            keep = new
            p_ls, c_ls = pivot_lstsq(T[keep], min_excursion_deg)
        if (~keep).any():
            log.info("pivot calibration: rejected %d of %d samples as outliers", int((~keep).sum()), len(T))
    Ti = T[keep]
    p, nit = p_ls, 0
    if method == "nelder-mead":
        if isinstance(init, str):
            if init not in ("lstsq", "zero"):
                raise ValueError(f"init = {init!r}: expected 'lstsq', 'zero' or a (3,) start")
            x0 = p_ls if init == "lstsq" else np.zeros(3)
        else:
            x0 = _vec3(init, "init")
        R, t = Ti[:, :3, :3], Ti[:, :3, 3]
        step = 1e-3 if isinstance(init, str) and init == "lstsq" else 0.02
        p, _, nit = _nelder_mead(lambda x: _eq44(x, R, t), x0, step, xatol, 1e-16, maxiter, restarts=3)
    X = Ti[:, :3, :3] @ p + Ti[:, :3, 3]
    res_mm = 1e3 * _pivot_residuals(Ti, p)
    exc, cond = float(np.degrees(_excursion(Ti[:, :3, :3]))), _condition(Ti[:, :3, :3])
    if max_condition is not None and cond > max_condition:
        warnings.warn(
            f"pivot calibration is poorly conditioned: condition number {cond:.3g} > {max_condition:g} (the pen "
            f"turned only {exc:.2g}° RMS about its least-excited axis), so the tip may be off by millimetres; "
            "tilt the pen further (±15° or more about two axes)",
            UserWarning,
            stacklevel=2,
        )
    return PivotResult(
        p_I=p,
        p_0=X.mean(axis=0),
        T_I_P=make_transform(np.eye(3), p),
        residuals_mm=res_mm,
        stats_mm=error_stats(res_mm),
        inliers=keep,
        p_I_lstsq=p_ls,
        excursion_deg=exc,
        condition=cond,
        method=method,
        nm_iterations=nit,
    )


# ------------------------------------------------------------------------------------ orientation (Eq 4.5)
@dataclass(frozen=True)
class OrientationResult:
    """Orientation calibration with the hole tool.

    Attributes:
        T_I_P: Calibrated ``(4, 4)``: rotation from Eq 4.5, translation kept from the input.
        rpy: The optimized ``[roll, pitch, yaw]`` of ``R_I^P`` (rad; ``R = Rz(yaw) Ry(pitch) Rx(roll)``).
        z_closed_form: Closed-form optimal tip axis in the marker frame (unit), the cross-check.
        before_deg: Angle errors of the tip axis vs ``z_ref`` per sample with the input ``T_I_P`` (deg).
        after_deg: The same with the calibrated ``T_I_P`` (deg).
        before_vs_mean_deg: Errors vs the mean measured axis per hole (the Table 4.4 definition), before.
        after_vs_mean_deg: The same, after.
        stats: ``{"before": ..., "after": ...}`` :func:`error_stats` of ``before_deg``/``after_deg``.
    """

    T_I_P: np.ndarray = field(repr=False)
    rpy: np.ndarray
    z_closed_form: np.ndarray
    before_deg: np.ndarray = field(repr=False)
    after_deg: np.ndarray = field(repr=False)
    before_vs_mean_deg: np.ndarray = field(repr=False)
    after_vs_mean_deg: np.ndarray = field(repr=False)
    stats: dict[str, dict[str, float]]


def _hole_axes(T: np.ndarray, R_I_P: np.ndarray) -> np.ndarray:
    """Tip axes in the mocap frame ``R_0^I R_I^P e_z`` ``(r, N, 3)``."""
    return (T[..., :3, :3] @ R_I_P)[..., :, 2]


def _vs_mean(z: np.ndarray) -> np.ndarray:
    m = z.mean(axis=1, keepdims=True)
    return _angle_deg(z, np.broadcast_to(m, z.shape))


def orientation_calibration(
    T_0_I,
    z_ref,
    T_I_P,
    signed: bool = True,
    xatol: float = 1e-12,
    maxiter: int = 4000,
) -> OrientationResult:
    """Calibrate the tip rotation ``R_I^P`` against holes of known inclination (Eq 4.5).

    Args:
        T_0_I: Marker poses ``(r, N, 4, 4)`` (or ``(r, N, 7)``): ``N`` samples in each of ``r`` holes.
        z_ref: Reference tip axes ``(r, 3)`` in the mocap frame (the hole axes, pointing into the hole).
        T_I_P: Current calibration ``(4, 4)`` (e.g. :attr:`PivotResult.T_I_P`); its rotation is the start.
        signed: Maximize the signed cosines (a flipped tip is no solution); ``False`` uses the absolute
            values of Eq 4.5 as printed.
        xatol: Nelder–Mead angle tolerance (rad).
        maxiter: Nelder–Mead iteration cap.

    Returns:
        :class:`OrientationResult`.

    Raises:
        ValueError: Bad shapes, zero reference axes, fewer than 2 holes with distinct axes.
    """
    T = as_poses(T_0_I, "T_0_I")
    if T.ndim != 4:
        raise ValueError(f"T_0_I must have shape (r, N, 4, 4) (holes × samples), got {T.shape}")
    z = np.asarray(z_ref, dtype=np.float64)
    if z.shape != (T.shape[0], 3) or not np.isfinite(z).all():
        raise ValueError(f"z_ref must have shape ({T.shape[0]}, 3) (one finite axis per hole), got {z.shape}")
    nz = np.linalg.norm(z, axis=1)
    if (nz < 1e-9).any():
        raise ValueError("z_ref contains a zero vector; expected the holes' axis directions")
    z = z / nz[:, None]
    if T.shape[0] < 2 or np.linalg.svd(z - z.mean(0), compute_uv=False)[0] < 1e-3:
        raise ValueError("z_ref: expected at least 2 holes with distinct inclinations")
    T_ip = as_poses(T_I_P, "T_I_P")
    if T_ip.shape != (4, 4):
        raise ValueError(f"T_I_P must be one (4, 4) transform, got {T_ip.shape}")
    R0 = T_ip[:3, :3]
    zr = np.broadcast_to(z[:, None, :], T.shape[:2] + (3,))

    def cost(rpy: np.ndarray) -> float:
        zz = _hole_axes(T, R0 @ rpy_to_matrix(rpy))
        c = np.sum(zz * zr, axis=-1)  # unit vectors: the normalization of Eq 4.5 is 1
        return -float(np.mean(c if signed else np.abs(c)))

    rpy, _, _ = _nelder_mead(cost, np.zeros(3), 0.2, xatol, 1e-16, maxiter, restarts=3)
    R = R0 @ rpy_to_matrix(rpy)
    d = np.einsum("rnji,rj->rni", T[..., :3, :3], z).reshape(-1, 3)  # R_ijᵀ z_ref,i: desired axis in I
    w = d.sum(0)
    w /= np.linalg.norm(w)
    before = _angle_deg(_hole_axes(T, R0), zr)
    after = _angle_deg(_hole_axes(T, R), zr)
    return OrientationResult(
        T_I_P=make_transform(R, T_ip[:3, 3]),
        rpy=np.asarray(matrix_to_rpy(R)),
        z_closed_form=w,
        before_deg=before.ravel(),
        after_deg=after.ravel(),
        before_vs_mean_deg=_vs_mean(_hole_axes(T, R0)).ravel(),
        after_vs_mean_deg=_vs_mean(_hole_axes(T, R)).ravel(),
        stats={"before": error_stats(before), "after": error_stats(after)},
    )


# ------------------------------------------------------------------------------- line pen (Eq 4.6–4.8)
@dataclass(frozen=True)
class LinePenResult:
    """Two-phase calibration of the line pen (master tip P1, slave tip P2).

    Attributes:
        p1: Master tip in the marker frame after phase 2 (m).
        p2: Slave tip after phase 2 (m).
        p1_phase1: Master tip after phase 1 (m).
        p2_phase1: Slave tip after phase 1 (m).
        p1_lstsq: Master tip of the linear cross-check (squared Eq 4.7 + weak pull to phase 1) (m).
        p2_lstsq: Slave tip of the linear cross-check (m).
        cost_phase1: ``α f_c1 + β f_c2`` at the phase-1 tips (mm).
        cost_phase2: The same at the phase-2 tips (mm).
        dir_err_deg: ``{"phase1", "phase2", "lstsq"}`` → per-sample angle of the measured line vs the
            reference line directions (deg), when those were given, else vs the mean line (Table 4.5).
        dir_err_vs_mean_deg: Per-sample angle vs the mean measured line of its tool line (the thesis' definition).
        stats: :func:`error_stats` of ``dir_err_deg`` per phase.
        nm_iterations: Nelder–Mead iterations of phase 2.
    """

    p1: np.ndarray
    p2: np.ndarray
    p1_phase1: np.ndarray
    p2_phase1: np.ndarray
    p1_lstsq: np.ndarray
    p2_lstsq: np.ndarray
    cost_phase1: float
    cost_phase2: float
    dir_err_deg: dict[str, np.ndarray] = field(repr=False)
    dir_err_vs_mean_deg: dict[str, np.ndarray] = field(repr=False)
    stats: dict[str, dict[str, float]]
    nm_iterations: int


def line_pen_phase1(T_master, T_slave, **kwargs) -> tuple[PivotResult, PivotResult]:
    """Phase 1: independent pivot calibrations of master and slave tip (``kwargs``: :func:`pivot_calibration`).

    The second pin limits the tilt toward it (a few degrees), so these pivots are poorly conditioned about one axis
    by construction (see :attr:`PivotResult.condition`); phase 2 (:func:`line_pen_calibration`) corrects them, so
    no conditioning warning is raised here unless ``max_condition`` is passed.
    """
    kwargs.setdefault("max_condition", None)
    return pivot_calibration(T_master, **kwargs), pivot_calibration(T_slave, **kwargs)


def _line_poses(T_0_I) -> np.ndarray:
    T = as_poses(T_0_I, "T_line")
    if T.ndim == 4:
        T = T[None]
    if T.ndim != 5:
        raise ValueError(f"T_line must have shape (L, r, N, 4, 4) (lines × positions × samples), got {T.shape}")
    return T


def _line_dirs(T: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    v = T[..., :3, :3] @ (p2 - p1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _line_cost(T, p1, p2, offset, alpha, beta, baseline_mm) -> float:
    """``α f_c1 + β f_c2`` (Eq 4.6), both as means in mm (``f_c2`` as ``baseline · sin`` of the deviation)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    S = (R[:, :-offset] @ p2 + t[:, :-offset]) * 1e3  # slave at i        (L, r-o, N, 3)
    M = (R[:, offset:] @ p1 + t[:, offset:]) * 1e3  # master at i+offset
    f1 = np.linalg.norm(S[..., :, None, :] - M[..., None, :, :], axis=-1).mean()  # all pairs j, k (Eq 4.7)
    v = _line_dirs(T, p1, p2)
    L = v.shape[0]
    avg = v.reshape(L, -1, 3).mean(axis=1)
    avg /= np.linalg.norm(avg, axis=-1, keepdims=True)
    f2 = np.linalg.norm(np.cross(v, avg[:, None, None, :]), axis=-1).mean() * baseline_mm  # Eq 4.8
    return float(alpha * f1 + beta * f2)


def _line_lstsq(T, p1_0, p2_0, offset, reg) -> tuple[np.ndarray, np.ndarray]:
    """Linear cross-check: squared Eq 4.7 over all pairs, plus ``reg``·‖P − P_phase1‖².

    The regularization fixes the common shift of both tips along the line, which the line tool cannot observe.
    """
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ls, r, N = T.shape[:3]
    Ra, ta = R[:, :-offset], t[:, :-offset]  # slave sample j at i
    Rb, tb = R[:, offset:], t[:, offset:]  # master sample k at i+offset
    # rows over (l, i, j, k): Ra_j P2 − Rb_k P1 = tb_k − ta_j
    A2 = np.broadcast_to(Ra[..., :, None, :, :], (Ls, r - offset, N, N, 3, 3))
    A1 = -np.broadcast_to(Rb[..., None, :, :, :], (Ls, r - offset, N, N, 3, 3))
    b = (tb[..., None, :, :] - ta[..., :, None, :]).reshape(-1)
    A = np.concatenate([A1, A2], axis=-1).reshape(-1, 6)
    w = np.sqrt(reg * len(b) / 3)
    A = np.vstack([A, w * np.eye(6)])
    b = np.concatenate([b, w * np.concatenate([p1_0, p2_0])])
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    return x[:3], x[3:]


def line_pen_calibration(
    T_line,
    p1_phase1,
    p2_phase1,
    line_dirs=None,
    offset: int = 3,
    alpha: float = 1.0,
    beta: float = 1.0,
    baseline_m: float = 0.03,
    xatol: float = 1e-10,
    maxiter: int = 20000,
) -> LinePenResult:
    """Phase 2 of the line-pen calibration on the line tool (Eq 4.6–4.8), Nelder–Mead from the phase-1 tips.

    Args:
        T_line: Marker poses ``(L, r, N, 4, 4)``: ``L`` tool lines, ``r`` positions moved one hole at a time
            (master in hole ``i``, slave in hole ``i + offset``), ``N`` samples each. ``(r, N, 4, 4)`` = one line.
        p1_phase1: Master tip from phase 1 (marker frame, m).
        p2_phase1: Slave tip from phase 1 (m).
        line_dirs: Optional reference directions ``(L, 3)`` of the tool lines (master → slave) to report the
            errors against; without them errors are vs the mean measured line.
        offset: Holes between master and slave (3 on the thesis' tool: 3 cm at 1 cm pitch).
        alpha: Weight of ``f_c1`` (Eq 4.7, mean tip distance, mm).
        beta: Weight of ``f_c2`` (Eq 4.8, mean ``sin`` deviation × ``baseline``, mm).
        baseline_m: Nominal tip distance, scales ``f_c2`` to mm.
        xatol: Nelder–Mead tolerance (m).
        maxiter: Nelder–Mead iteration cap per restart.

    Returns:
        :class:`LinePenResult`.

    Raises:
        ValueError: Bad shapes, ``r <= offset``, coincident tips, bad weights.
    """
    T = _line_poses(T_line)
    p1_0, p2_0 = _vec3(p1_phase1, "p1_phase1"), _vec3(p2_phase1, "p2_phase1")
    if not (isinstance(offset, int | np.integer) and offset >= 1) or T.shape[1] <= offset:
        raise ValueError(f"offset = {offset!r}: expected an integer >= 1 below the {T.shape[1]} positions per line")
    if np.linalg.norm(p2_0 - p1_0) < 1e-4:
        raise ValueError("p1_phase1 and p2_phase1 coincide; expected two tips (master, slave) apart")
    for name, val in (("alpha", alpha), ("beta", beta), ("baseline_m", baseline_m)):
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name} = {val!r}: expected a finite number >= 0")
    if alpha + beta <= 0:
        raise ValueError("alpha + beta must be > 0")
    ref = None
    if line_dirs is not None:
        ref = np.asarray(line_dirs, dtype=np.float64)
        if ref.shape != (T.shape[0], 3) or not np.isfinite(ref).all() or (np.linalg.norm(ref, axis=1) < 1e-9).any():
            raise ValueError(f"line_dirs must have shape ({T.shape[0]}, 3) with non-zero directions, got {ref.shape}")
        ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    base_mm = 1e3 * baseline_m

    def cost(x: np.ndarray) -> float:
        return _line_cost(T, x[:3], x[3:], offset, alpha, beta, base_mm)

    x0 = np.concatenate([p1_0, p2_0])
    x, f, nit = _nelder_mead(cost, x0, 1e-3, xatol, 1e-13, maxiter, restarts=4)
    p1_ls, p2_ls = _line_lstsq(T, p1_0, p2_0, offset, reg=1e-6)
    errs, errs_mean = {}, {}
    tips = {"phase1": (p1_0, p2_0), "phase2": (x[:3], x[3:]), "lstsq": (p1_ls, p2_ls)}
    for name, (a, b) in tips.items():
        v = _line_dirs(T, a, b)
        m = v.reshape(v.shape[0], -1, 3).mean(1)
        errs_mean[name] = _angle_deg(v, np.broadcast_to(m[:, None, None, :], v.shape)).ravel()
        errs[name] = (
            _angle_deg(v, np.broadcast_to(ref[:, None, None, :], v.shape)).ravel()
            if ref is not None
            else errs_mean[name]
        )
    return LinePenResult(
        p1=x[:3],
        p2=x[3:],
        p1_phase1=p1_0,
        p2_phase1=p2_0,
        p1_lstsq=p1_ls,
        p2_lstsq=p2_ls,
        cost_phase1=cost(x0),
        cost_phase2=float(f),
        dir_err_deg=errs,
        dir_err_vs_mean_deg=errs_mean,
        stats={k: error_stats(v) for k, v in errs.items()},
        nm_iterations=nit,
    )
