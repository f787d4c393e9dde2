"""Linear model of the sampled force loop of the ``analytic`` env, and its root locus over ``K_f = k_p``.

The env steps the one :class:`~controllers.ComplianceController` every 4 ms against the analytic plant.
Along the contact normal (tool z, the force-controlled axis) the controller's law is linear: with force
substitution the net wrench is ``F_net = F_d + F_sens − b ẋ`` (``− K_r x`` without substitution), the PD
``F_ctrl = k_p F_net + k_d ΔF_net / T`` drives the virtual mass ``m``, integrated by semi-implicit Euler:
``v⁺ = v + T F_ctrl / m``, ``x⁺ = x + T v⁺`` (RSI-consistent: one step per cycle). The command of cycle
``k`` is interpolated over cycle ``k + 1`` (transport delay + fine interpolation), the plant
(:mod:`envs._analytic_plant`, exact FOH at the sensor rate) is lifted to one cycle, and the sensor
low-pass (same Butterworth as the env) and the sample hold close the loop.

The closed-loop matrix is affine in ``k_p`` with a rank-1 term, so its characteristic polynomial is
``den(z) + k_p num(z)``. The bilinear map ``z = (1 + w)/(1 − w)`` turns Schur stability into Hurwitz
stability, and :func:`controllers.gain_margin` (the stability code of §3.3) gives the complex crossings;
the real ones at ``z = ±1`` are added directly (see :func:`stable_intervals`). Tests compare the resulting
``K_f,max`` with the simulated env.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.signal

from controllers import ButterworthLowpass, DiscreteLTI, gain_margin

from ._analytic_plant import contact_params, plant_state_space
from ._config import ContactEnvConfig

__all__ = [
    "LoopCase",
    "loop_matrices",
    "loop_poles",
    "loop_step_response",
    "predicted_stable",
    "sampled_kf_max",
    "stable_intervals",
]


class LoopCase(NamedTuple):
    """One parameter set of the normal-axis loop (SI units; ``stiffness`` is ``K_r``)."""

    env_stiffness: float
    stiffness: float
    damping_ratio: float
    mass: float
    kp: float
    kd: float = 0.0


def _filter_ss(cfg: ContactEnvConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s = cfg.sensor
    if not s.lowpass:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
    b, a = ButterworthLowpass(s.cutoff, s.rate, s.order).ba()
    A, B, C, D = scipy.signal.tf2ss(b, a)
    return A, B, C, D


def _lifted_plant(cfg: ContactEnvConfig, K_e: float) -> tuple[np.ndarray, int]:
    """One-cycle map of ``z = [plant (4), filter (nf), y, u_prev, u_new]`` → ``[plant, filter, y]``.

    The servo input moves linearly from ``u_prev`` to ``u_new`` over the cycle (exact FOH per sample).
    Returns ``(L (ns, ns + 2), nf)`` with ``ns = 4 + nf + 1``.
    """
    p = contact_params(cfg, K_e)
    lti = DiscreteLTI(plant_state_space(p, cfg.servo.omega, cfg.servo.zeta, True), 1.0 / cfg.sensor.rate, "foh")
    Phi, G1, G2 = lti.Phi, lti.G1[:, 0], lti.G2[:, 0]
    F_row_p = lti.C[2]  # F_s = K_s (x_r − x_e)
    Af, Bf, Cf, Df = _filter_ss(cfg)
    nf = Af.shape[0]
    ns = 4 + nf + 1
    n = cfg.substeps
    L = np.eye(ns + 2)
    for j in range(n):
        a0, a1 = j / n, (j + 1) / n
        S = np.eye(ns + 2)
        S[:ns] = 0.0
        S[:4, :4] = Phi
        S[:4, ns] = G1 * (1 - a0) + G2 * (a0 - a1)
        S[:4, ns + 1] = G1 * a0 + G2 * (a1 - a0)
        F_row = F_row_p @ S[:4]
        S[4 : 4 + nf, 4 : 4 + nf] = Af
        S[4 : 4 + nf] += Bf @ F_row[None]
        S[4 + nf, 4 : 4 + nf] = Cf[0]
        S[4 + nf] += Df[0, 0] * F_row
        L = S @ L
    return L[:ns], nf


def loop_matrices(cfg: ContactEnvConfig, case: LoopCase) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop one-cycle model ``s⁺ = A s + b F_d`` and the contact-force row ``c`` (``F_s = c·s``).

    State ``[x, v, F_net_prev, u_prev, x_r, v_r, x_e, v_e, filter…, y]``: the controller's virtual position
    and velocity along the normal, its last net wrench (PD memory), the command the servo interpolates from,
    the plant, the filter and the measurement.

    Raises:
        ValueError: an integrator other than semi-implicit Euler (the model is of that scheme).
    """
    if cfg.integrator != "semi_implicit_euler":
        raise ValueError(f"integrator = {cfg.integrator!r}: the loop model covers 'semi_implicit_euler' only")
    T = cfg.cycle
    L, nf = _lifted_plant(cfg, case.env_stiffness)
    ns = L.shape[0]
    n = 4 + ns  # [x, v, F_prev, u_prev, plant…, filter…, y]
    iy = n - 1
    b = 2.0 * case.damping_ratio * math.sqrt(case.stiffness * case.mass)
    k_sp = 0.0 if cfg.force_substitution else case.stiffness
    I = np.eye(n)  # noqa: E741
    r = np.zeros(n)  # F_net = F_d − y − b v − k_sp x  (state part)
    r[iy], r[1], r[0] = -1.0, -b, -k_sp
    a_row = (case.kp * r + case.kd / T * (r - I[2])) / case.mass
    a_in = (case.kp + case.kd / T) / case.mass
    A = np.zeros((n, n))
    bv = np.zeros(n)
    A[1], bv[1] = I[1] + T * a_row, T * a_in
    A[0], bv[0] = I[0] + T * A[1], T * bv[1]
    A[2], bv[2] = r, 1.0
    A[3] = I[0]  # the next cycle interpolates from this cycle's target
    # The plant interpolates from the command before last (u_prev) to the last command (x before update).
    A[4:, 4:] = L[:, :ns]
    A[4:, 3] = L[:, ns]
    A[4:, 0] = L[:, ns + 1]
    c = np.zeros(n)
    c[4], c[6] = cfg.sensor.stiffness, -cfg.sensor.stiffness
    return A, bv, c


def _w_poly(c: np.ndarray) -> np.ndarray:
    """``(1 − w)^n p((1 + w)/(1 − w))`` for ``p`` of degree ``n`` (coefficients highest power first)."""
    n = len(c) - 1
    out = np.zeros(n + 1)
    for i, ci in enumerate(c[::-1]):  # ci multiplies z^i
        term = np.polynomial.polynomial.polypow([1.0, 1.0], i) if i else np.array([1.0])
        term = np.polynomial.polynomial.polymul(term, np.polynomial.polynomial.polypow([1.0, -1.0], n - i))
        out[: len(term)] += ci * term
    return out[::-1]  # highest power first


def _affine(cfg: ContactEnvConfig, case: LoopCase) -> tuple[np.ndarray, np.ndarray]:
    A0, _, _ = loop_matrices(cfg, case._replace(kp=0.0))
    A1, _, _ = loop_matrices(cfg, case._replace(kp=1.0))
    den = np.real(np.poly(A0))
    num = np.real(np.poly(A1)) - den
    return den, num


_K_TINY = 1e-9
"""Crossings below this gain are numerical artifacts of the marginal double pole at ``z = 1`` (``k_p = 0``)."""


def stable_intervals(cfg: ContactEnvConfig, cases: list[LoopCase]) -> list[list[tuple[float, float]]]:
    """Stable ``[lo, hi)`` intervals of ``k_p`` of the sampled loop for each case (its ``kp`` is ignored).

    Unit-circle crossings of ``den(z) + k_p num(z)``: the complex ones from :func:`controllers.gain_margin`
    on the bilinear (w-plane) polynomials, plus the real crossings at ``z = 1`` and ``z = −1`` evaluated
    directly (``z = −1`` is ``w = ∞``, a degree drop of the w-polynomial that ``gain_margin`` does not
    consider — and the typical way a sampled loop goes unstable, at the Nyquist frequency). Each interval
    between consecutive crossings is then classified by the closed-loop poles at an interior gain.
    """
    polys = [_affine(cfg, c) for c in cases]
    dws, nws = [], []
    for den, num in polys:
        dw, nw = _w_poly(den), _w_poly(num)
        scale = np.max(np.abs(dw))
        dws.append(dw / scale)
        nws.append(nw / scale)
    gm = gain_margin(np.stack(nws), np.stack(dws))
    out = []
    for i, (case, (den, num)) in enumerate(zip(cases, polys, strict=True)):
        cand = [float(k) for k in np.atleast_1d(gm.boundaries[i]) if np.isfinite(k) and k > _K_TINY]
        for zc in (1.0, -1.0):
            nz = np.polyval(num, zc)
            if nz != 0:
                k = -np.polyval(den, zc) / nz
                if np.isfinite(k) and k > _K_TINY:
                    cand.append(float(k))
        edges = []
        for k in sorted(cand):
            if not edges or k > edges[-1] * (1 + 1e-9):
                edges.append(k)
        bounds = [0.0, *edges, math.inf]
        stable = []
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            k = (
                0.5 * hi
                if lo == 0 and math.isfinite(hi)
                else (0.5 * (lo + hi) if math.isfinite(hi) else max(2 * lo, 1.0))
            )
            stable.append(bool(np.max(np.abs(loop_poles(cfg, case._replace(kp=k)))) < 1.0))
        merged: list[tuple[float, float]] = []
        for (lo, hi), ok in zip(zip(bounds[:-1], bounds[1:], strict=True), stable, strict=True):
            if ok:
                if merged and merged[-1][1] == lo:
                    merged[-1] = (merged[-1][0], hi)
                else:
                    merged.append((lo, hi))
        out.append(merged)
    return out


def sampled_kf_max(cfg: ContactEnvConfig, cases: list[LoopCase], at_kp: bool = False) -> np.ndarray:
    """Root-locus ``K_f,max`` of the sampled loop per case.

    Args:
        cfg: Env config (plant, sensor, servo, controller numerics).
        cases: Parameter sets.
        at_kp: ``False``: upper end of the first stable ``k_p`` interval (from ``k_p = 0``, up to the loop's
            marginal integrator pole there). ``True``: upper end of the stable interval that contains the
            case's own ``kp`` (0 where that gain is unstable) — the margin at the operating point when the
            loop is conditionally stable.

    Returns:
        ``(len(cases),)``; ``0`` where no gain is stable, ``inf`` where all larger gains are.
    """
    ivs = stable_intervals(cfg, cases)
    if not at_kp:
        return np.array([iv[0][1] if iv else 0.0 for iv in ivs])
    return np.array([next((hi for lo, hi in iv if lo <= c.kp < hi), 0.0) for c, iv in zip(cases, ivs, strict=True)])


def predicted_stable(cfg: ContactEnvConfig, cases: list[LoopCase]) -> np.ndarray:
    """Whether each case's own ``kp`` lies in a stable interval of its loop."""
    ivs = stable_intervals(cfg, cases)
    return np.array([any(lo <= c.kp < hi for lo, hi in iv) for c, iv in zip(cases, ivs, strict=True)])


def loop_poles(cfg: ContactEnvConfig, case: LoopCase) -> np.ndarray:
    """Closed-loop poles in ``z`` (eigenvalues of the one-cycle matrix), sorted by decreasing modulus."""
    A, _, _ = loop_matrices(cfg, case)
    z = np.linalg.eigvals(A)
    return z[np.argsort(-np.abs(z))]


def loop_step_response(cfg: ContactEnvConfig, case: LoopCase, force: float, steps: int) -> np.ndarray:
    """Contact force ``(steps,)`` of the linear loop after a step of ``F_d`` at ``t = 0`` (samples at ``t_{k+1}``)."""
    A, bv, c = loop_matrices(cfg, case)
    s = np.zeros(len(bv))
    s[2] = force  # no PD derivative in the first cycle (the controller has no previous net wrench)
    out = np.empty(steps)
    with np.errstate(over="ignore", invalid="ignore"):  # unstable cases diverge to inf/nan, reported as such
        for k in range(steps):
            s = A @ s + bv * force
            out[k] = c @ s
    return out
