"""Stability analysis of the 3-mass contact model (THESIS_MAP §3.3).

Root locus over the force gain K_f, the largest stable gain K_f,max, PT2 impedance design (Eq 3.34), the
adjusted model loop (Eq 3.35–3.37), step-response metrics and plots.

Everything is batched over the parameter batch of :class:`~controllers.ContactParams` (thousands of sets
in one vectorized call). The stable gain set of ``den(s) + K num(s)`` is found exactly: the gains where a
closed-loop root crosses the imaginary axis solve ``Re·Im`` cross conditions on ``s = jω`` (a polynomial
in ``ω²``, batched companion eigenvalues), and the stability of each interval between those gains is
then checked by the closed-loop roots at its midpoint. This catches conditional stability (several
stable intervals) that a coarse scan could miss.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import scipy.optimize

from ._contact_model import (
    BatchedTF,
    ContactParams,
    _polyadd,
    _polymul,
    _polyval,
    adjusted_transfer_functions,
    closed_loop_tf,
    environment_simulator,
    open_loop_tf,
    poly_roots,
)

__all__ = [
    "GainMargin",
    "RootLocus",
    "StepInfo",
    "adjusted_loop_tf",
    "closed_loop_poles",
    "dominant_pair",
    "gain_margin",
    "impedance_from_spec",
    "kf_max",
    "plot_root_locus",
    "plot_step_responses",
    "pt2_from_spec",
    "pt2_impedance",
    "pt2_settling_time",
    "root_locus",
    "sensor_stiffness_cases",
    "step_info",
    "thesis_contact_cases",
]

if TYPE_CHECKING:
    from ._sampled_loop import SampledLoop

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------- gain sets
class GainMargin(NamedTuple):
    """Stable gains of ``den + K num`` for ``K >= 0``, per batch element.

    Attributes:
        K_max: Upper end of the stable interval that starts at ``K = 0`` (``inf`` if unbounded, ``0`` if
            unstable for small ``K``), shape ``S``.
        omega: Imaginary-axis crossing frequency at ``K_max`` [rad/s] (``nan`` where ``K_max`` is inf/0).
        boundaries: Sorted positive gains where a root crosses the imaginary axis, ``(*S, m)`` padded with inf.
        stable: Stability of each interval between boundaries, ``(*S, m + 1)`` (False on padding).
        conditional: True where a further stable interval exists above ``K_max``.
    """

    K_max: np.ndarray
    omega: np.ndarray
    boundaries: np.ndarray
    stable: np.ndarray
    conditional: np.ndarray

    def intervals(self, index: int | tuple = ()) -> list[tuple[float, float]]:
        """The stable ``[lo, hi)`` gain intervals of one batch element."""
        b = np.asarray(self.boundaries[index])
        st = np.asarray(self.stable[index])
        edges = np.concatenate([[0.0], b[np.isfinite(b)], [np.inf]])
        return [(float(edges[i]), float(edges[i + 1])) for i in range(len(edges) - 1) if st[i]]


def _jw_parts(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split ``c(jω) = R(u) + j ω I(u)`` with ``u = ω²``; returns coefficient arrays in ``u`` (highest first)."""
    n = c.shape[-1] - 1
    a = c[..., ::-1]  # a[..., k] = coefficient of s^k
    R = [a[..., k] * (-1) ** (k // 2) for k in range(0, n + 1, 2)]
    I = [a[..., k] * (-1) ** ((k - 1) // 2) for k in range(1, n + 1, 2)]
    R = np.stack(R[::-1], -1)
    I = np.stack(I[::-1], -1) if I else np.zeros((*c.shape[:-1], 1))
    return R, I


def _real_positive_roots(g: np.ndarray, g_abs: np.ndarray, rtol: float = 1e-7) -> np.ndarray:
    """Real positive roots of batched polynomials ``g (B, d+1)`` of varying degree; ``(B, d)`` padded nan.

    ``g_abs`` holds the same polynomial computed with absolute values: a coefficient below ``1e-12`` of
    it is a cancellation to zero (structural degree drop), whatever the coefficient's magnitude.
    """
    B, d1 = g.shape
    out = np.full((B, max(d1 - 1, 1)), np.nan)
    scale = np.max(np.abs(g), -1, keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    gn = g / scale
    nz = np.abs(g) > 1e-12 * g_abs
    lead = np.where(nz.any(-1), nz.argmax(-1), d1 - 1)
    for first in np.unique(lead):
        deg = d1 - 1 - first
        if deg < 1:
            continue
        rows = np.nonzero(lead == first)[0]
        r = poly_roots(gn[rows, first:])
        ok = (np.abs(r.imag) <= rtol * np.abs(r)) & (r.real > 0)
        u = np.where(ok, r.real, np.nan)
        # Newton polish on the real polynomial (a few steps; keeps nan where not applicable).
        cc = gn[rows, first:]
        dc = cc[:, :-1] * np.arange(deg, 0, -1)
        for _ in range(3):
            f = _polyval(cc[:, None, :], u)
            fp = _polyval(dc[:, None, :], u)
            step = np.where(np.abs(fp) > 0, f / np.where(fp == 0, 1.0, fp), 0.0)
            u_new = u - step
            u = np.where(np.isfinite(u_new) & (u_new > 0) & (np.abs(step) < 1e-3 * np.abs(u)), u_new, u)
        out[rows, :deg] = u
    return out


def gain_margin(num: np.ndarray, den: np.ndarray) -> GainMargin:
    """Stable gain intervals of the characteristic polynomial ``den(s) + K num(s)``, ``K >= 0``.

    Args:
        num: Loop numerator ``(*S, m+1)``; ``deg num <= deg den``.
        den: Loop denominator ``(*S, n+1)`` with non-zero leading coefficient.

    Returns:
        :class:`GainMargin`.
    """
    num, den = np.asarray(num, float), np.asarray(den, float)
    if num.shape[-1] > den.shape[-1]:
        raise ValueError(f"num has degree {num.shape[-1] - 1} > den degree {den.shape[-1] - 1}: expected a proper loop")
    shape = np.broadcast_shapes(num.shape[:-1], den.shape[:-1])
    n1 = den.shape[-1]
    N = np.broadcast_to(_polyadd(np.zeros(n1), num), (*shape, n1)).reshape(-1, n1)
    D = np.broadcast_to(den, (*shape, n1)).reshape(-1, n1)
    B = N.shape[0]
    RD, ID = _jw_parts(D)
    RN, IN = _jw_parts(N)
    G = _polyadd(_polymul(RD, IN), -_polymul(ID, RN))  # R_D I_N - I_D R_N = 0 on a crossing (ω > 0)
    G_abs = _polyadd(_polymul(np.abs(RD), np.abs(IN)), _polymul(np.abs(ID), np.abs(RN)))
    u = _real_positive_roots(G, G_abs)
    w = np.sqrt(u)
    s = 1j * w
    with np.errstate(divide="ignore", invalid="ignore"):
        Kc = -_polyval(D[:, None, :], s) / _polyval(N[:, None, :], s)
        K0 = np.where(N[:, -1] != 0, -D[:, -1] / np.where(N[:, -1] == 0, 1.0, N[:, -1]), np.nan)
    good = np.isfinite(Kc) & (Kc.real > 0) & (np.abs(Kc.imag) <= 1e-6 * np.abs(Kc))
    Kb = np.where(good, Kc.real, np.inf)
    Wb = np.where(good, w, np.nan)
    Kb = np.concatenate([Kb, np.where(K0 > 0, K0, np.inf)[:, None]], 1)
    Wb = np.concatenate([Wb, np.zeros((B, 1))], 1)
    order = np.argsort(Kb, 1)
    Kb, Wb = np.take_along_axis(Kb, order, 1), np.take_along_axis(Wb, order, 1)
    # Merge near-duplicate boundaries (a double crossing, or the same gain from two frequencies).
    dup = np.zeros_like(Kb, dtype=bool)
    with np.errstate(invalid="ignore"):
        dup[:, 1:] = np.isfinite(Kb[:, 1:]) & (np.abs(Kb[:, 1:] - Kb[:, :-1]) <= 1e-9 * Kb[:, 1:])
    Kb = np.where(dup, np.inf, Kb)
    order = np.argsort(Kb, 1)
    Kb, Wb = np.take_along_axis(Kb, order, 1), np.take_along_axis(Wb, order, 1)
    m = Kb.shape[1]
    # Test gains: interior points of each interval [0, b1), [b1, b2), ..., [bm, inf).
    lo = np.concatenate([np.zeros((B, 1)), Kb], 1)
    hi = np.concatenate([Kb, np.full((B, 1), np.inf)], 1)
    fin_lo = np.isfinite(lo)
    test = np.where(np.isfinite(hi), 0.5 * (lo + hi), np.where(lo > 0, 2.0 * lo, 1.0))
    first = np.where(np.isfinite(Kb[:, 0]), 0.5 * Kb[:, 0], 1.0)
    test[:, 0] = np.minimum(first, 1e-6 * np.where(np.isfinite(Kb[:, 0]), Kb[:, 0], 1.0))
    cl = D[:, None, :] + np.where(fin_lo, test, 0.0)[:, :, None] * N[:, None, :]
    stable = np.max(poly_roots(cl).real, -1) < 0
    stable &= fin_lo
    # K_max: the boundary after the last interval of the unbroken stable run that starts at K = 0 (a
    # boundary with stability on both sides is a touching root, not a loss of stability).
    lost = ~stable
    lost[:, 0] = False
    j = np.where(lost.any(1), lost.argmax(1), m + 1)  # first unstable interval after the start
    run_ok = stable[:, 0]
    last = np.clip(j - 1, 0, m - 1)
    K_max = np.where(run_ok, np.where(j <= m, np.take_along_axis(Kb, last[:, None], 1)[:, 0], np.inf), 0.0)
    omega = np.where(run_ok & np.isfinite(K_max), np.take_along_axis(Wb, last[:, None], 1)[:, 0], np.nan)
    after = np.arange(m + 1)[None, :] > j[:, None]
    conditional = run_ok & np.any(stable & after, 1)
    if np.any(conditional):
        log.info("%d of %d parameter sets are conditionally stable (stable again above K_max)", conditional.sum(), B)
    return GainMargin(
        K_max.reshape(shape),
        omega.reshape(shape),
        Kb.reshape(*shape, m),
        stable.reshape(*shape, m + 1),
        conditional.reshape(shape),
    )


def kf_max(p: ContactParams, loop: SampledLoop | None = None, **scan) -> GainMargin:
    """Largest stable force gain ``K_f,max`` of the contact loop, continuous (the thesis) or as implemented.

    Args:
        p: Parameters, batch shape ``S`` (thousands of sets are fine).
        loop: ``None`` — the continuous 3-mass loop of Eq 3.33, the stable gains of ``D6 + K_f K_s (N3 − N2)``
            found exactly (§3.3, the thesis's analysis). A :class:`~controllers.SampledLoop` — the loop with its
            cycle time, interpolation delay, joint servos and filter (:func:`~controllers.sampled_gain_margin`).
        scan: ``k_range``/``per_decade`` of the sampled scan.

    Returns:
        :class:`GainMargin`; ``.K_max`` is ``K_f,max`` with shape ``S`` (broadcast with the loop's parameters).
    """
    if loop is not None:
        from ._sampled_loop import sampled_gain_margin  # the sampled loop builds on this module's servo helpers

        return sampled_gain_margin(p, loop, **scan)
    G = open_loop_tf(p)
    return gain_margin(G.num, G.den)


def closed_loop_poles(p: ContactParams, K_f: Any, loop: SampledLoop | None = None) -> np.ndarray:
    """Closed-loop poles of the contact loop.

    The s-plane roots of ``D6 + K_f K_s (N3 - N2)`` ``(*broadcast(S, K_f), 6)``, or with a
    :class:`~controllers.SampledLoop` the z-plane poles of its one-cycle map (by decreasing modulus).
    """
    if loop is not None:
        from ._sampled_loop import sampled_poles

        return sampled_poles(p, loop, K_f)
    return poly_roots(closed_loop_tf(p, K_f).den)


class RootLocus(NamedTuple):
    """Root locus over ``K_f``.

    Fields: ``gains (G,)``, ``poles (*S, G, 6)`` (branches tracked when requested), ``open_loop_poles
    (*S, 6)``, ``zeros (*S, 3)`` (nan-padded), ``K_f_max (*S)`` and the poles at ``K_f,max`` ``(*S, 6)``
    (nan where it is infinite).
    """

    gains: np.ndarray
    poles: np.ndarray
    open_loop_poles: np.ndarray
    zeros: np.ndarray
    K_f_max: np.ndarray
    poles_at_max: np.ndarray
    cycle: float | None = None


def root_locus(
    p: ContactParams,
    gains: np.ndarray | None = None,
    n: int = 300,
    track: bool | None = None,
    loop: SampledLoop | None = None,
) -> RootLocus:
    """Closed-loop poles over a gain grid: s-plane for the continuous 3-mass loop, z-plane with a ``loop``.

    Args:
        p: Parameters, batch shape ``S``.
        gains: Gains ``(G,)`` >= 0; default ``0`` plus ``n - 1`` log-spaced gains up to ``1.5 K_f,max``
            (the same grid for every element: from the smallest to the largest ``K_f,max`` of the batch).
        n: Number of gains when ``gains`` is not given.
        track: Order the poles into continuous branches (nearest assignment between consecutive gains);
            default only for batches of at most 64 sets.
        loop: ``None`` (continuous, Eq 3.33) or a :class:`~controllers.SampledLoop`; then the poles are in the
            z-plane, ``zeros`` are not computed (nan) and ``cycle`` is set.

    Returns:
        :class:`RootLocus`.
    """
    km = kf_max(p, loop).K_max
    if gains is None:
        finite = km[np.isfinite(km) & (km > 0)]
        top = 1.5 * (finite.max() if finite.size else 100.0)
        bottom = 1e-4 * (finite.min() if finite.size else 1.0)
        gains = np.concatenate([[0.0], np.geomspace(bottom, top, max(n - 1, 1))])
    gains = np.asarray(gains, float)
    if gains.ndim != 1 or np.any(gains < 0) or not np.all(np.isfinite(gains)):
        raise ValueError(f"gains has shape {gains.shape}: expected (G,) finite values >= 0")
    shape = km.shape
    poles = closed_loop_poles(p, np.broadcast_to(gains, (*shape, gains.size)).transpose(-1, *range(len(shape))), loop)
    poles = np.moveaxis(poles, 0, -2)  # (*S, G, n)
    if track is None:
        track = int(np.prod(shape)) <= 64
    if track:
        flat = poles.reshape(-1, gains.size, poles.shape[-1])
        for b in range(flat.shape[0]):
            for g in range(1, gains.size):
                cost = np.abs(flat[b, g - 1][:, None] - flat[b, g][None, :])
                _, col = scipy.optimize.linear_sum_assignment(cost)
                flat[b, g] = flat[b, g][col]
        poles = flat.reshape(poles.shape)
    finite = np.isfinite(km)
    at_max = closed_loop_poles(p, np.where(finite, km, 0.0), loop)
    at_max = np.where(finite[..., None], at_max, np.nan + 0j)
    if loop is not None:
        zeros = np.full((*shape, 1), np.nan + 0j)
        return RootLocus(gains, poles, closed_loop_poles(p, np.zeros(shape), loop), zeros, km, at_max, loop.cycle)
    G = open_loop_tf(p)
    return RootLocus(gains, poles, poly_roots(G.den), _roots_trimmed(G.num), km, at_max)


def _roots_trimmed(c: np.ndarray) -> np.ndarray:
    """Roots of batched polynomials whose leading coefficients may vanish; ``(..., n)`` padded with nan."""
    flat = c.reshape(-1, c.shape[-1])
    out = np.full((flat.shape[0], c.shape[-1] - 1), np.nan + 0j)
    for i, row in enumerate(flat):
        t = np.trim_zeros(row, "f")
        if t.size > 1:
            out[i, : t.size - 1] = np.roots(t)
    return out.reshape(*c.shape[:-1], c.shape[-1] - 1)


def dominant_pair(poles: np.ndarray) -> np.ndarray:
    """The complex pole of the least-damped-in-time pair: largest real part among poles with ``Im > 0``.

    Args:
        poles: ``(..., n)`` complex.

    Returns:
        ``(...,)`` complex (``nan`` where no complex pole exists).
    """
    poles = np.asarray(poles)
    cpx = np.abs(poles.imag) > 1e-9 * np.maximum(np.abs(poles), 1e-300)
    key = np.where(cpx & (poles.imag > 0), poles.real, -np.inf)
    i = np.argmax(key, -1)
    out = np.take_along_axis(poles, i[..., None], -1)[..., 0]
    return np.where(np.isfinite(np.max(key, -1)), out, np.nan + 0j)


# ----------------------------------------------------------------------------------------- PT2 design
def pt2_settling_time(zeta: float, omega_n: float = 1.0, band: float = 0.01) -> float:
    """Exact settling time of the unit-gain PT2 ``ω²/(s² + 2ζω s + ω²)``: last exit from ``1 ± band``."""
    if not (zeta > 0 and math.isfinite(zeta)):
        raise ValueError(f"zeta = {zeta!r}: expected a finite number > 0")
    if not (0 < band < 1):
        raise ValueError(f"band = {band!r}: expected 0 < band < 1")

    def err(t: float) -> float:
        if zeta < 1:
            wd = math.sqrt(1 - zeta * zeta)
            y = 1 - math.exp(-zeta * t) * (math.cos(wd * t) + zeta / wd * math.sin(wd * t))
        elif zeta == 1:
            y = 1 - math.exp(-t) * (1 + t)
        else:
            r = math.sqrt(zeta * zeta - 1)
            p1, p2 = -zeta + r, -zeta - r
            y = 1 + (p2 * math.exp(p1 * t) - p1 * math.exp(p2 * t)) / (p1 - p2)
        return abs(y - 1) - band

    if zeta < 1:
        t_env = math.log(1 / (band * math.sqrt(1 - zeta * zeta))) / zeta  # the envelope stays inside after this
    else:
        t_env = 50.0 / (zeta - math.sqrt(max(zeta * zeta - 1, 0.0))) + 50.0
    ts = np.linspace(0.0, t_env, 20001)
    e = np.array([err(x) for x in ts])
    outside = np.nonzero(e > 0)[0]
    if outside.size == 0:
        return 0.0
    k = outside[-1]
    if k + 1 >= ts.size:
        return float(ts[-1]) / omega_n
    return float(scipy.optimize.brentq(err, ts[k], ts[k + 1], xtol=1e-14)) / omega_n


def pt2_from_spec(overshoot: float, settling_time: float, band: float = 0.01) -> tuple[float, float]:
    """Damping ratio and natural frequency of a PT2 with a given overshoot and settling time.

    Args:
        overshoot: Peak overshoot as a fraction (``0.05`` = 5 %); ``0`` gives the aperiodic limit ``ζ = 1``.
        settling_time: Settling time into ``1 ± band`` [s] (exact, not the ``4/(ζω)`` rule).
        band: Settling band (``0.01`` for ``t_1%``).

    Returns:
        ``(zeta, omega_n)``.
    """
    if not (0 <= overshoot < 1):
        raise ValueError(f"overshoot = {overshoot!r}: expected a fraction 0 <= overshoot < 1 (0.05 = 5 %)")
    if not (settling_time > 0 and math.isfinite(settling_time)):
        raise ValueError(f"settling_time = {settling_time!r}: expected a finite number > 0 seconds")
    if overshoot == 0:
        zeta = 1.0
    else:
        L = math.log(overshoot)
        zeta = -L / math.sqrt(math.pi**2 + L * L)
    return zeta, pt2_settling_time(zeta, 1.0, band) / settling_time


def pt2_impedance(stiffness: Any, zeta: Any, omega_n: Any) -> tuple[np.ndarray, np.ndarray]:
    """Impedance mass and damping of Eq 3.34: ``1/(K (m/K s² + b/K s + 1)) = G_PT2(s)/K``.

    Returns:
        ``(mass, damping) = (K/ω², 2ζK/ω)``.
    """
    K, z, w = (np.asarray(x, float) for x in (stiffness, zeta, omega_n))
    if np.any(K <= 0) or np.any(z <= 0) or np.any(w <= 0):
        raise ValueError(f"stiffness, zeta, omega_n = {stiffness!r}, {zeta!r}, {omega_n!r}: expected values > 0")
    return K / w**2, 2 * z * K / w


def impedance_from_spec(
    stiffness: Any, overshoot: float, settling_time: float, band: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Eq 3.34 from step-response specs: mass and damping of a stiffness-``K`` impedance."""
    zeta, w = pt2_from_spec(overshoot, settling_time, band)
    return pt2_impedance(stiffness, zeta, w)


# ---------------------------------------------------------------------------------------- step metrics
class StepInfo(NamedTuple):
    """Step-response metrics, each ``(...)``.

    Overshoot (fraction of the final value), settling time into ``final ± band·|final|`` (linear
    interpolation between samples), peak time, 10–90 % rise time, final value.
    """

    overshoot: np.ndarray
    settling_time: np.ndarray
    peak_time: np.ndarray
    rise_time: np.ndarray
    final: np.ndarray


def step_info(t: np.ndarray, y: np.ndarray, final: Any = None, band: float = 0.01) -> StepInfo:
    """Metrics of step responses ``y (..., N)`` sampled at ``t (N,)``.

    Args:
        t: Sample times.
        y: Responses (last axis is time).
        final: Final value (default: the last sample).
        band: Settling band (fraction of ``|final|``).
    """
    t, y = np.asarray(t, float), np.asarray(y, float)
    if t.ndim != 1 or y.shape[-1] != t.size or t.size < 2:
        raise ValueError(f"t {t.shape} and y {y.shape}: expected t (N,) with N >= 2 and y (..., N)")
    yf = y[..., -1] if final is None else np.broadcast_to(np.asarray(final, float), y.shape[:-1])
    scale = np.where(np.abs(yf) > 0, np.abs(yf), 1.0)
    sgn = np.where(yf < 0, -1.0, 1.0)
    os_ = np.maximum(0.0, (np.max(sgn[..., None] * y, -1) - np.abs(yf)) / scale)
    e = np.abs(y - yf[..., None]) / scale[..., None] - band
    outside = e > 0
    any_out = outside.any(-1)
    last = y.shape[-1] - 1 - np.argmax(outside[..., ::-1], -1)
    nxt = np.minimum(last + 1, y.shape[-1] - 1)
    e0 = np.take_along_axis(e, last[..., None], -1)[..., 0]
    e1 = np.take_along_axis(e, nxt[..., None], -1)[..., 0]
    frac = np.where((nxt > last) & (e0 - e1 > 0), e0 / np.where(e0 - e1 > 0, e0 - e1, 1.0), 0.0)
    ts = np.where(any_out, t[last] + frac * (t[nxt] - t[last]), t[0])
    pk = t[np.argmax(sgn[..., None] * y, -1)]
    yn = sgn[..., None] * y / scale[..., None]
    t10 = t[np.argmax(yn >= 0.1, -1)]
    t90 = t[np.argmax(yn >= 0.9, -1)]
    return StepInfo(os_, ts, pk, t90 - t10, yf)


# ------------------------------------------------------------------------------------- adjusted model
def adjusted_loop_tf(p: ContactParams, K_f: Any = 1.0) -> BatchedTF:
    """Closed loop of the adjusted model (Fig 3.12) from ``F_d`` to the contact force ``F_c = -F_s``.

    The compliance-controlled robot moves as its impedance ``X_r = K_f (F_d - F_c) / (m_r s² + (b_r +
    b_1) s + K_r)`` and drives the sensor–environment part of Eq 3.36–3.37:
    ``F_c/X_r = K_s (m_e s² + b_e s + K_e) / (m_e s² + (b_s + b_e) s + K_s + K_e)``.
    """
    K_f = np.asarray(K_f, float)
    if not np.all(np.isfinite(K_f)) or np.any(K_f < 0):
        raise ValueError(f"K_f = {K_f!r}: expected finite values >= 0")
    H = adjusted_transfer_functions(p)["F_s"]
    st = lambda *cs: np.stack(np.broadcast_arrays(*cs), -1)  # noqa: E731
    imp = st(p.m_r, p.b_r + p.b_1, p.K_r)
    num = -K_f[..., None] * H.num
    den = _polyadd(_polymul(imp, H.den), num)
    return BatchedTF(np.broadcast_to(num, (*den.shape[:-1], num.shape[-1])), den)


# --------------------------------------------------------------------------------------- thesis cases
def thesis_contact_cases(
    n_springs: int = 2,
    stiffness_ratio: float = 2.0,
    speed_ratio: float = 2.0,
    sensor_stiffness: float = 1.0e7,
    sensor_mass: float = 0.25,
    sensor_zeta: float = 0.05,
    b_1: float = 10.0,
) -> dict[str, ContactParams]:
    """The §3.3 scenarios on the N-spring environment simulator (Fig 3.13–3.15).

    The environment is :func:`environment_simulator` with ``n_springs``; the robot impedance is a PT2
    (Eq 3.34). ``matched`` copies the environment's stiffness, natural frequency and damping ratio;
    ``stiffer``/``softer`` scale the robot stiffness by ``stiffness_ratio``/its inverse at the same
    response (same ω, ζ); ``slower``/``faster`` keep ``K_r = K_e`` and scale ω by ``1/speed_ratio``/
    ``speed_ratio``.
    """
    m_e, K_e, b_e = (float(x) for x in environment_simulator(n_springs))
    w_e = math.sqrt(K_e / m_e)
    z_e = b_e / (2 * math.sqrt(K_e * m_e))
    sens = dict(sensor_stiffness=sensor_stiffness, sensor_mass=sensor_mass, sensor_zeta=sensor_zeta, b_1=b_1)
    env = dict(env_mass=m_e, env_stiffness=K_e, env_damping=b_e)

    def robot(K: float, w: float) -> ContactParams:
        return ContactParams.from_impedance(K, w, z_e, **env, **sens)

    return {
        "matched": robot(K_e, w_e),
        "stiffer": robot(K_e * stiffness_ratio, w_e),
        "softer": robot(K_e / stiffness_ratio, w_e),
        "slower": robot(K_e, w_e / speed_ratio),
        "faster": robot(K_e, w_e * speed_ratio),
    }


def sensor_stiffness_cases(n_springs: int = 2, realistic: float = 1.0e7) -> dict[str, ContactParams]:
    """Fig 3.9: the matched robot/environment with sensor stiffness below, equal to, and far above K_e."""
    base = thesis_contact_cases(n_springs)["matched"]
    K_e = float(base.K_e)
    out = {}
    for name, K_s in (("soft_sensor", 0.1 * K_e), ("equal_sensor", K_e), ("realistic_sensor", realistic)):
        out[name] = base.replace(K_s=K_s, b_s=2 * 0.05 * math.sqrt(K_s * float(base.m_s)))
    return out


# ------------------------------------------------------------------------------------------- plotting
def plot_root_locus(
    locus: RootLocus, labels: list[str], path: str | Path, title: str = "Root locus over K_f", zoom: float | None = None
) -> Path:
    """Write a root-locus PNG: one colour per batch element, open-loop poles ×, zeros ○, poles at K_f,max ◆.

    Args:
        locus: A 1-D batch :class:`RootLocus` (``poles (B, G, 6)``).
        labels: One label per batch element.
        path: PNG file.
        title: Figure title.
        zoom: If given, a second panel limited to ``|s| <= zoom`` rad/s (the slow robot/environment poles
            next to the full view, where the fast sensor pair lives); for a z-plane locus (``locus.cycle``
            set, drawn with the unit circle) the neighbourhood of ``z = 1`` these poles map to.
    """
    from matplotlib.figure import Figure

    poles = np.asarray(locus.poles)
    if poles.ndim != 3 or poles.shape[0] != len(labels):
        raise ValueError(
            f"locus.poles has shape {poles.shape}: expected (B, G, n) with B = len(labels) = {len(labels)}"
        )
    panels = 1 if zoom is None else 2
    fig = Figure(figsize=(6.5 * panels, 5.5), dpi=110)
    axes = [fig.add_subplot(1, panels, i + 1) for i in range(panels)]
    for ax in axes:
        for b, lab in enumerate(labels):
            c = f"C{b}"
            for k in range(poles.shape[-1]):
                ax.plot(poles[b, :, k].real, poles[b, :, k].imag, "-", color=c, lw=1.2, label=lab if k == 0 else None)
            ax.plot(locus.open_loop_poles[b].real, locus.open_loop_poles[b].imag, "x", color=c, ms=8)
            z = locus.zeros[b]
            z = z[np.isfinite(z)]
            ax.plot(z.real, z.imag, "o", mfc="none", color=c, ms=7)
            pm = locus.poles_at_max[b]
            if np.all(np.isfinite(pm)):
                ax.plot(pm.real, pm.imag, "D", color=c, ms=5)
        var = "s [rad/s]" if locus.cycle is None else "z"
        if locus.cycle is None:
            ax.axvline(0.0, color="k", lw=0.8)
        else:
            th = np.linspace(0.0, 2 * np.pi, 361)
            ax.plot(np.cos(th), np.sin(th), "k-", lw=0.8)
            ax.set_aspect("equal", "box")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel(f"Re {var}")
        ax.set_ylabel(f"Im {var}")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="best", fontsize=8)
    if zoom is not None:
        if locus.cycle is None:
            axes[1].set_xlim(-zoom, 0.2 * zoom)
            axes[1].set_ylim(-zoom, zoom)
            axes[1].set_title(f"zoom |s| < {zoom:g} rad/s")
        else:  # the slow poles |s| < zoom sit near z = 1
            r = 1 - np.exp(-zoom * locus.cycle)
            axes[1].set_xlim(1 - 1.2 * r, 1 + 0.4 * r)
            axes[1].set_ylim(-r, r)
            axes[1].set_title(f"zoom near z = 1 (|s| < {zoom:g} rad/s)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


def plot_step_responses(
    t: np.ndarray, ys: np.ndarray, labels: list[str], path: str | Path, title: str, ylabel: str
) -> Path:
    """Write a PNG of step responses ``ys (B, N)`` over ``t (N,)``."""
    from matplotlib.figure import Figure

    ys = np.asarray(ys)
    if ys.ndim != 2 or ys.shape[0] != len(labels) or ys.shape[1] != np.size(t):
        raise ValueError(f"ys has shape {ys.shape}: expected (len(labels)={len(labels)}, len(t)={np.size(t)})")
    fig = Figure(figsize=(7, 4.5), dpi=110)
    ax = fig.add_subplot()
    for y, lab in zip(ys, labels, strict=True):
        ax.plot(t, y, lw=1.3, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
