"""Dynamic movement primitives in the form of the thesis (THESIS_MAP §4.4, Eq 4.21–4.23), batched, N-D.

Per dimension (``d`` the position, ``g`` the goal, ``d_0`` the start)::

    τ v̇ = K (g - d) - D v - K (g - d_0) s + K f(s)        τ ḋ = v        τ ṡ = -α s
    f(s) = Σ ψ_i(s) Θ_i s / Σ ψ_i(s),   ψ_i(s) = exp(-h_i (s - c_i)²)

The weights ``Θ`` are fitted by linear least squares to ``f_target`` computed from a demonstration; a
rollout may change the goal, the start and the duration ``τ`` (one per batch element). Because the
forcing term is not scaled by ``g - d_0``, a changed goal adds a goal-independent transient
``e(t)`` with ``τ² ë + D τ ė + K e = K (g' - g)(1 - s)`` to the demonstrated path (the shape is kept);
changing ``τ`` time-scales the whole solution (same path, speed ``∝ 1/τ``).

The drilling DMP of §6.2 used ``K = 10 000``, ``D = 400``, ``N_b = 4`` (those are the defaults here, with
more basis functions for general use).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, NamedTuple

import numpy as np

__all__ = ["DMP", "DMPRollout", "dmp_forcing", "dmp_rollout", "fit_dmp", "peck_drilling_demo"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DMP:
    """A fitted DMP (Eq 4.21–4.23).

    Attributes:
        weights: ``Θ`` per dimension ``(D, N_b)``.
        centers: Basis centres ``c_i`` in phase ``(N_b,)``.
        widths: Basis widths ``h_i`` ``(N_b,)``.
        stiffness: ``K_D``.
        damping: ``D_D``.
        alpha: Canonical-system rate ``α``.
        tau: Demonstration duration [s] (the temporal scale the weights were fitted with).
        start: Demonstration start ``d_0`` ``(D,)``.
        goal: Demonstration goal ``g`` ``(D,)``.
    """

    weights: np.ndarray
    centers: np.ndarray
    widths: np.ndarray
    stiffness: float
    damping: float
    alpha: float
    tau: float
    start: np.ndarray
    goal: np.ndarray

    @property
    def n_dims(self) -> int:
        """Number of dimensions ``D``."""
        return self.weights.shape[0]

    @property
    def n_basis(self) -> int:
        """Number of basis functions ``N_b``."""
        return self.weights.shape[1]


def _basis(alpha: float, n_basis: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres equally spaced in time (``c_i = exp(-α t_i)``, ``t_i`` in [0, 1]) and overlapping widths."""
    c = np.exp(-alpha * np.linspace(0.0, 1.0, n_basis))
    gaps = np.abs(np.diff(c)) if n_basis > 1 else np.array([1.0])
    gaps = np.concatenate([gaps, gaps[-1:]])
    return c, 1.0 / (2.0 * (0.55 * gaps) ** 2)


def _features(dmp_centers: np.ndarray, dmp_widths: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``s ψ_i(s) / Σ ψ(s)`` with shape ``(*s.shape, N_b)``."""
    psi = np.exp(-dmp_widths * (s[..., None] - dmp_centers) ** 2)
    return s[..., None] * psi / np.maximum(psi.sum(-1, keepdims=True), 1e-300)


def dmp_forcing(dmp: DMP, s: Any) -> np.ndarray:
    """``f(s)`` (Eq 4.22) for phases ``s (...)``: ``(..., D)``."""
    s = np.asarray(s, float)
    return _features(dmp.centers, dmp.widths, s) @ dmp.weights.T


def fit_dmp(
    t: Any,
    y: Any,
    n_basis: int = 30,
    stiffness: float = 10_000.0,
    damping: float = 400.0,
    alpha: float = 6.0,
    ridge: float = 1e-10,
) -> DMP:
    """Fit ``Θ`` to a demonstration by linear regression on ``f_target`` (Eq 4.21 solved for ``f``).

    Args:
        t: Sample times ``(N,)`` (increasing; uniform is not required).
        y: Demonstration ``(N,)`` (1-D, e.g. drilling depth) or ``(N, D)``; filter noisy data first.
        n_basis: ``N_b``.
        stiffness: ``K_D``.
        damping: ``D_D``.
        alpha: ``α`` (the phase falls to ``exp(-α)`` at the end of the demonstration).
        ridge: Tikhonov weight relative to the mean diagonal of the normal matrix.

    Returns:
        :class:`DMP` with ``tau`` = the demonstration's duration.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if y.ndim == 1:
        y = y[:, None]
    if t.ndim != 1 or y.ndim != 2 or y.shape[0] != t.size or t.size < max(4, n_basis):
        raise ValueError(f"t {t.shape}, y {np.shape(y)}: expected t (N,), y (N,) or (N, D) with N >= max(4, n_basis)")
    if np.any(np.diff(t) <= 0) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("t must increase strictly and t, y must be finite")
    if not (isinstance(n_basis, int) and n_basis >= 1):
        raise ValueError(f"n_basis = {n_basis!r}: expected an integer >= 1")
    for name, v in (("stiffness", stiffness), ("damping", damping), ("alpha", alpha)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: expected a finite number > 0")
    tau = float(t[-1] - t[0])
    tt = t - t[0]
    yd = np.gradient(y, tt, axis=0, edge_order=2)
    ydd = np.gradient(yd, tt, axis=0, edge_order=2)
    s = np.exp(-alpha * tt / tau)
    d0, g = y[0], y[-1]
    # τ v̇ = τ² ÿ ; v = τ ẏ  →  f = (τ² ÿ + D τ ẏ)/K - (g - y) + (g - d0) s
    f_target = (tau**2 * ydd + damping * tau * yd) / stiffness - (g - y) + (g - d0) * s[:, None]
    c, h = _basis(alpha, n_basis)
    X = _features(c, h, s)
    A = X.T @ X
    A += ridge * (np.trace(A) / n_basis) * np.eye(n_basis)
    W = np.linalg.solve(A, X.T @ f_target).T
    fit_rms = float(np.sqrt(np.mean((X @ W.T - f_target) ** 2)))
    log.debug("DMP fit: %d basis, forcing RMS error %.3g", n_basis, fit_rms)
    return DMP(W, c, h, float(stiffness), float(damping), float(alpha), tau, d0.copy(), g.copy())


class DMPRollout(NamedTuple):
    """Rollout samples: ``t (B, N)``, ``y (B, N, D)``, ``yd (B, N, D)`` [units/s], phase ``s (B, N)``."""

    t: np.ndarray
    y: np.ndarray
    yd: np.ndarray
    s: np.ndarray


def dmp_rollout(
    dmp: DMP,
    goal: Any = None,
    start: Any = None,
    tau: Any = None,
    n_samples: int = 1000,
    t_end: float = 1.0,
    max_step: float = 0.1,
) -> DMPRollout:
    """Integrate Eq 4.21–4.23 (RK4, batched) from rest at ``start`` towards ``goal`` over ``t_end · τ``.

    Args:
        dmp: The fitted primitive.
        goal: Goals ``(D,)`` or ``(B, D)`` (default: the demonstration's).
        start: Starts ``(D,)`` or ``(B, D)`` (default: the demonstration's).
        tau: Durations ``()`` or ``(B,)`` [s] (default: the demonstration's).
        n_samples: Output samples per rollout (uniform over ``[0, t_end · τ_b]``).
        t_end: Rollout length in units of ``τ`` (> 1 lets the system settle after the phase).
        max_step: RK4 step bound as a fraction of the fastest time constant ``τ / |λ_fast|``.

    Returns:
        :class:`DMPRollout` with a leading batch axis ``B`` (1 when nothing is batched).
    """
    D = dmp.n_dims
    g = np.atleast_2d(dmp.goal if goal is None else np.asarray(goal, float))
    d0 = np.atleast_2d(dmp.start if start is None else np.asarray(start, float))
    if D == 1 and g.shape[-1] != 1:
        g = g.reshape(-1, 1)
    if D == 1 and d0.shape[-1] != 1:
        d0 = d0.reshape(-1, 1)
    tau_b = np.atleast_1d(dmp.tau if tau is None else np.asarray(tau, float))
    if g.shape[-1] != D or d0.shape[-1] != D or g.ndim != 2 or d0.ndim != 2 or tau_b.ndim != 1:
        raise ValueError(
            f"goal {g.shape}, start {d0.shape}, tau {tau_b.shape}: expected (D,)|(B, D) with D = {D}, tau ()|(B,)"
        )
    if np.any(tau_b <= 0) or not np.all(np.isfinite(tau_b)):
        raise ValueError(f"tau = {tau!r}: expected durations > 0")
    if not (t_end > 0 and n_samples >= 2):
        raise ValueError(f"t_end = {t_end!r}, n_samples = {n_samples!r}: expected t_end > 0, n_samples >= 2")
    B = int(np.broadcast_shapes((g.shape[0],), (d0.shape[0],), tau_b.shape)[0])
    g, d0 = np.broadcast_to(g, (B, D)), np.broadcast_to(d0, (B, D))
    tau_b = np.broadcast_to(tau_b, (B,))
    K, Dd, a = dmp.stiffness, dmp.damping, dmp.alpha
    # The fastest eigenvalue of the linear part, in units of 1/τ; steps are uniform in t/τ for all B.
    lam = (Dd + math.sqrt(max(Dd * Dd - 4 * K, 0.0))) / 2 if Dd * Dd >= 4 * K else math.sqrt(K)
    out_step = t_end / (n_samples - 1)
    sub = max(1, int(math.ceil(out_step * lam / max_step)))
    h = out_step / sub  # in units of τ (the equations in x = t/τ do not depend on τ)

    n_steps = (n_samples - 1) * sub
    s_half = np.exp(-a * h / 2 * np.arange(2 * n_steps + 1))  # phase at every RK4 stage time
    f_half = K * dmp_forcing(dmp, s_half)  # (2 n_steps + 1, D)
    gd = K * (g - d0)

    def acc(j: int, d: np.ndarray, v: np.ndarray) -> np.ndarray:
        return K * (g - d) - Dd * v - gd * s_half[j] + f_half[j]

    d, v = d0.copy(), np.zeros((B, D))
    Y = np.empty((B, n_samples, D))
    V = np.empty((B, n_samples, D))
    Y[:, 0], V[:, 0] = d, v
    j = 0  # index of the current time in half steps
    for k in range(1, n_samples):
        for _ in range(sub):
            k1d, k1v = v, acc(j, d, v)
            k2d = v + h / 2 * k1v
            k2v = acc(j + 1, d + h / 2 * k1d, k2d)
            k3d = v + h / 2 * k2v
            k3v = acc(j + 1, d + h / 2 * k2d, k3d)
            k4d = v + h * k3v
            k4v = acc(j + 2, d + h * k3d, k4d)
            d = d + h / 6 * (k1d + 2 * k2d + 2 * k3d + k4d)
            v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            j += 2
        Y[:, k], V[:, k] = d, v
    xs = np.linspace(0.0, t_end, n_samples)
    t = xs[None, :] * tau_b[:, None]
    return DMPRollout(t, Y, V / tau_b[:, None, None], np.broadcast_to(np.exp(-a * xs), (B, n_samples)).copy())


def peck_drilling_demo(
    depths: tuple[float, ...] = (0.005, 0.010, 0.015),
    retract: float = 0.002,
    duration: float = 8.0,
    n: int = 2001,
) -> tuple[np.ndarray, np.ndarray]:
    """A peck-drilling-like depth demonstration: feed to each depth, retract, feed deeper, dwell at the end.

    Minimum-jerk segments between the via depths ``0 → d1 → d1 - r → d2 → d2 - r → ... → d_last``
    (equal segment durations, a final dwell of one segment); returns ``(t, depth)`` [s, m].
    """
    if not depths or any(b <= a for a, b in zip((0.0, *depths), depths, strict=False)):
        raise ValueError(f"depths = {depths!r}: expected increasing positive depths")
    if not (0 <= retract < depths[0]):
        raise ValueError(f"retract = {retract!r}: expected 0 <= retract < first depth")
    via = [0.0]
    for i, dpt in enumerate(depths):
        via.append(dpt)
        if i < len(depths) - 1:
            via.append(dpt - retract)
    via.append(depths[-1])  # dwell
    t = np.linspace(0.0, duration, n)
    seg = duration / (len(via) - 1)
    k = np.minimum((t // seg).astype(int), len(via) - 2)
    x = (t - k * seg) / seg
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    v = np.asarray(via)
    return t, v[k] + (v[k + 1] - v[k]) * mj
