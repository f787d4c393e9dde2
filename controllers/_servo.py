"""Joint-level servo models of the KR10 in RSI "Relative" mode (THESIS_MAP §6.2.3, Eq 6.5–6.14, Table 6.2).

* Open loop of a joint (Eq 6.7): ``G_o(s) = K / (s²/ω_n² + 2ζ s/ω_n + 1) · 1/s`` from the commanded
  increment to the joint angle; sampled at the RSI cycle ``T = 4 ms`` with a zero-order hold.
* The RSI PD (Eq 6.14): ``G_PD(z) = ((T + T_d) K_p z - K_p T_d) / (T z)`` and the closed loop (Eq 6.13)
  ``G_cl = G_PD G / (1 + G_PD G)`` in discrete time. ``integrator=True`` (default) closes the loop
  around ``G_o`` (unit DC gain, a position servo); ``integrator=False`` around ``G_An`` alone, the literal
  reading of Eq 6.13 (type-0, DC gain ``K K_p / (1 + K K_p)``).
* Identification of ``K, ω_n, ζ`` from a chirp response by Nelder–Mead, with a Cramér–Rao analysis of
  what 4 ms samples can determine (see :func:`identifiability`).
* PD design by pole placement to a settling time / overshoot (:func:`design_pd`).

With Table 6.2's ``ζ = ω_n/2 ≫ 1`` the quadratic factor has one slow pole (``τ_s ≈ 2ζ/ω_n ≈ 1 s``) and
one very fast one (``τ_f = 1/(ω_n² τ_s)``: 0.05–0.47 ms, below the 4 ms sample time), so only ``K`` and
``τ_s + τ_f = 2ζ/ω_n`` are identifiable from sampled data at realistic noise; ``ω_n`` and ``ζ`` separately
are not.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from typing import Any, NamedTuple

import numpy as np
import scipy.optimize
import scipy.signal

from ._stability import pt2_from_spec, step_info

__all__ = [
    "JOINT_SETTLING_TARGETS",
    "T_RSI",
    "TABLE_6_2",
    "Identifiability",
    "JointIdentification",
    "JointModel",
    "SERVO_KINDS",
    "PDDesign",
    "PDGains",
    "chirp_signal",
    "closed_loop_step",
    "design_pd",
    "discretize_joint",
    "identifiability",
    "identify_joint",
    "joint_closed_loop",
    "joint_open_loop_tf",
    "place_pd",
    "profile_omega_n",
    "rsi_pd_tf",
    "second_order_model",
    "ServoModel",
    "simulate_joint",
    "DrillKinematics",
    "TipDeviation",
    "depth_chirp",
    "simulate_tip_deviation",
]

log = logging.getLogger(__name__)

T_RSI = 0.004  # RSI cycle [s]


@dataclasses.dataclass(frozen=True)
class JointModel:
    """Eq 6.7 parameters of one joint: gain ``K``, natural frequency ``omega_n`` [rad/s], damping ``zeta``."""

    K: float
    omega_n: float
    zeta: float

    def __post_init__(self) -> None:
        for f in ("K", "omega_n", "zeta"):
            v = getattr(self, f)
            if not (isinstance(v, int | float | np.floating) and math.isfinite(v) and v > 0):
                raise ValueError(f"JointModel.{f} = {v!r}: expected a finite number > 0")
            object.__setattr__(self, f, float(v))

    @property
    def time_constants(self) -> tuple[float, float]:
        """``(τ_s, τ_f)`` of the quadratic factor when ``ζ >= 1`` (``nan, nan`` when it is oscillatory)."""
        if self.zeta < 1:
            return math.nan, math.nan
        w, z = self.omega_n, self.zeta
        r = math.sqrt(z * z - 1)
        return 1.0 / (w * (z - r)), 1.0 / (w * (z + r))

    @property
    def slow_time_constant_sum(self) -> float:
        """``2ζ/ω_n = τ_s + τ_f`` — the identifiable combination (``≈ τ_s``)."""
        return 2 * self.zeta / self.omega_n

    @classmethod
    def from_time_constants(cls, K: float, tau_slow: float, tau_fast: float) -> JointModel:
        """``K / ((τ_s s + 1)(τ_f s + 1))``: ``ω_n = 1/sqrt(τ_s τ_f)``, ``ζ = (τ_s + τ_f) ω_n / 2``."""
        if not (tau_slow > 0 and tau_fast > 0):
            raise ValueError(f"tau_slow, tau_fast = {tau_slow!r}, {tau_fast!r}: expected values > 0")
        w = 1.0 / math.sqrt(tau_slow * tau_fast)
        return cls(K, w, 0.5 * (tau_slow + tau_fast) * w)


@dataclasses.dataclass(frozen=True)
class PDGains:
    """RSI PD parameters (Eq 6.14): proportional gain ``Kp`` and derivative time ``Td`` [s]."""

    Kp: float
    Td: float


TABLE_6_2: dict[str, tuple[JointModel, PDGains]] = {
    "A2": (JointModel(251.7050, 136.5076, 68.2538), PDGains(0.122, 0.003)),
    "A3": (JointModel(250.4301, 64.6105, 32.3052), PDGains(0.1482, 0.0146)),
    "A5": (JointModel(254.1584, 46.2180, 23.1090), PDGains(0.1451, 0.0177)),
}
"""Table 6.2: identified open loop and the thesis's PD gains per joint."""

JOINT_SETTLING_TARGETS: dict[str, float] = {"A2": 0.180, "A3": 0.120, "A5": 0.120}
"""§6.2.3.3 targets: ``t_1%`` [s] with 5 % overshoot."""


def _check_T(T: float) -> float:
    if not (isinstance(T, int | float) and math.isfinite(T) and T > 0):
        raise ValueError(f"T = {T!r}: expected a sample time > 0 seconds (RSI: 0.004)")
    return float(T)


# ------------------------------------------------------------------------------------------- models
def joint_open_loop_tf(model: JointModel, integrator: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(num, den)`` of Eq 6.7 (``G_o``), or of ``G_An`` alone with ``integrator=False``."""
    den = np.array([1 / model.omega_n**2, 2 * model.zeta / model.omega_n, 1.0])
    if integrator:
        den = np.polymul(den, [1.0, 0.0])
    return np.array([model.K]), den


def discretize_joint(model: JointModel, T: float = T_RSI, integrator: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretization ``(num_z, den_z)`` of the joint model at the RSI cycle."""
    T = _check_T(T)
    num, den = joint_open_loop_tf(model, integrator)
    with warnings.catch_warnings():  # ss2tf flags the tiny numerator terms of a sub-sample pole
        warnings.simplefilter("ignore", scipy.signal.BadCoefficients)
        nd, dd, _ = scipy.signal.cont2discrete((num, den), T, method="zoh")
    nd = np.atleast_1d(np.squeeze(nd))
    nd = np.trim_zeros(nd, "f")
    return nd, np.asarray(dd, float)


def rsi_pd_tf(gains: PDGains, T: float = T_RSI) -> tuple[np.ndarray, np.ndarray]:
    """Eq 6.14 in ``z``: ``((T + T_d) K_p z - K_p T_d) / (T z)``."""
    T = _check_T(T)
    return np.array([(T + gains.Td) * gains.Kp, -gains.Kp * gains.Td]), np.array([T, 0.0])


def joint_closed_loop(
    model: JointModel, gains: PDGains, T: float = T_RSI, integrator: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete closed loop Eq 6.13 ``(num_z, den_z)`` (reference → joint angle)."""
    nd, dd = discretize_joint(model, T, integrator)
    pn, pd = rsi_pd_tf(gains, T)
    num = np.polymul(pn, nd)
    den = np.polyadd(np.polymul(pd, dd), num)
    num = np.concatenate([np.zeros(len(den) - len(num)), num])  # same length: lfilter reads z^-1 powers
    return num / den[0], den / den[0]


def closed_loop_step(
    model: JointModel, gains: PDGains, T: float = T_RSI, duration: float = 2.0, integrator: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-step response of Eq 6.13 sampled at ``T``: ``(t, y)``."""
    num, den = joint_closed_loop(model, gains, T, integrator)
    n = int(round(duration / T)) + 1
    y = scipy.signal.lfilter(num, den, np.ones(n))
    return np.arange(n) * T, y


def simulate_joint(model: JointModel, u: np.ndarray, T: float = T_RSI, integrator: bool = True) -> np.ndarray:
    """Sampled response of the open loop to the held input samples ``u (N,)`` (exact ZOH)."""
    nd, dd = discretize_joint(model, T, integrator)
    return scipy.signal.lfilter(np.concatenate([np.zeros(len(dd) - len(nd)), nd]), dd, np.asarray(u, float))


def second_order_model(
    settling_time: float, overshoot: float = 0.05, band: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-gain continuous model function ``ω²/(s² + 2ζω s + ω²)`` with the given ``t_1%`` and overshoot."""
    zeta, w = pt2_from_spec(overshoot, settling_time, band)
    return np.array([w * w]), np.array([1.0, 2 * zeta * w, w * w])


def chirp_signal(
    T: float = T_RSI, duration: float = 20.0, f0: float = 0.1, f1: float = 10.0, amplitude: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Logarithmic chirp ``f0 → f1`` [Hz] sampled at ``T``: ``(t, u)``."""
    T = _check_T(T)
    if not (0 < f0 < f1 < 0.5 / T):
        raise ValueError(f"f0, f1 = {f0!r}, {f1!r}: expected 0 < f0 < f1 < Nyquist = {0.5 / T} Hz")
    t = np.arange(int(round(duration / T)) + 1) * T
    return t, amplitude * scipy.signal.chirp(t, f0, t[-1], f1, method="logarithmic", phi=-90)


# ------------------------------------------------------------------------------------ identification
class JointIdentification(NamedTuple):
    """Nelder–Mead fit of Eq 6.7: the model, residual RMS, evaluations, and the optimizer's verdict."""

    model: JointModel
    rms: float
    nfev: int
    success: bool


_OMEGA_MAX = 1e6  # rad/s; far beyond anything 4 ms samples can see (keeps the simplex off the flat ridge's end)


def _fit_cost(u: np.ndarray, y: np.ndarray, T: float, integrator: bool):
    """Mean squared output error, normalised by the output's mean square."""
    scale = float(np.mean(y * y)) or 1.0

    def cost(theta: np.ndarray) -> float:
        K, w, z = np.exp(np.clip(theta, -50, 50))
        if w > _OMEGA_MAX or z > _OMEGA_MAX:
            return 1e300
        try:
            r = simulate_joint(JointModel(K, w, z), u, T, integrator) - y
        except (ValueError, np.linalg.LinAlgError, OverflowError):
            return 1e300
        c = float(np.mean(r * r)) / scale
        return c if np.isfinite(c) else 1e300

    return cost, scale


def identify_joint(
    u: np.ndarray,
    y: np.ndarray,
    T: float = T_RSI,
    x0: JointModel | None = None,
    integrator: bool = True,
    max_iter: int = 4000,
) -> JointIdentification:
    """Identify ``K, ω_n, ζ`` of Eq 6.7 from an input/response record by Nelder–Mead (log-parameters).

    Args:
        u: Held input samples ``(N,)`` (e.g. :func:`chirp_signal`).
        y: Measured joint angle ``(N,)``.
        T: Sample time.
        x0: Initial guess (default ``K = 200, ω_n = 30, ζ = 5``).
        integrator: Fit ``G_o`` (with the ``1/s``) or ``G_An``.
        max_iter: Nelder–Mead iteration cap.
    """
    u, y = np.asarray(u, float), np.asarray(y, float)
    if u.ndim != 1 or u.shape != y.shape or u.size < 10:
        raise ValueError(f"u {u.shape} and y {y.shape}: expected equal 1-D records of >= 10 samples")
    x0 = x0 or JointModel(200.0, 30.0, 5.0)
    cost, scale = _fit_cost(u, y, _check_T(T), integrator)
    r = scipy.optimize.minimize(
        cost,
        np.log([x0.K, x0.omega_n, x0.zeta]),
        method="Nelder-Mead",
        options={"xatol": 1e-7, "fatol": 1e-13, "maxiter": max_iter, "maxfev": 2 * max_iter},
    )
    K, w, z = np.exp(r.x)
    return JointIdentification(JointModel(K, w, z), math.sqrt(r.fun * scale), int(r.nfev), bool(r.success))


def profile_omega_n(
    u: np.ndarray,
    y: np.ndarray,
    omega_n: float,
    T: float = T_RSI,
    x0: JointModel | None = None,
    integrator: bool = True,
) -> JointIdentification:
    """Refit ``K`` and ``ζ`` with ``ω_n`` held fixed (a profile of the fit along the ``ω_n`` axis)."""
    x0 = x0 or JointModel(200.0, omega_n, 5.0)
    full, scale = _fit_cost(np.asarray(u, float), np.asarray(y, float), _check_T(T), integrator)
    lw = math.log(omega_n)

    def cost(th: np.ndarray) -> float:
        return full(np.array([th[0], lw, th[1]]))

    r = scipy.optimize.minimize(
        cost, np.log([x0.K, x0.zeta]), method="Nelder-Mead", options={"xatol": 1e-8, "fatol": 1e-14, "maxiter": 3000}
    )
    model = JointModel(math.exp(r.x[0]), omega_n, math.exp(r.x[1]))
    return JointIdentification(model, math.sqrt(r.fun * scale), int(r.nfev), bool(r.success))


class Identifiability(NamedTuple):
    """Cramér–Rao analysis of Eq 6.7 from sampled data.

    Attributes:
        rel_std: 1-σ relative standard deviations (CRB) for ``K, τ_s, τ_f, ω_n, ζ, 2ζ/ω_n``.
        singular_values: Singular values of the response sensitivity to ``ln(K, τ_s, τ_f)``, normalised by
            the response RMS.
        tau_fast_over_T: ``τ_f / T``.
    """

    rel_std: dict[str, float]
    singular_values: np.ndarray
    tau_fast_over_T: float


def identifiability(model: JointModel, u: np.ndarray, noise_std: float, T: float = T_RSI) -> Identifiability:
    """Cramér–Rao bounds of the chirp identification at white measurement noise ``noise_std``.

    The sensitivities are central differences of the sampled response with respect to
    ``ln K, ln τ_s, ln τ_f`` (the model is over-damped); the bounds of ``ω_n = (τ_s τ_f)^(-1/2)``,
    ``ζ = (τ_s + τ_f) ω_n / 2`` and ``2ζ/ω_n = τ_s + τ_f`` follow by linear propagation.
    """
    if model.zeta < 1:
        raise ValueError(
            f"model.zeta = {model.zeta}: the time-constant analysis needs an over-damped model (zeta >= 1)"
        )
    if not (noise_std > 0):
        raise ValueError(f"noise_std = {noise_std!r}: expected > 0")
    u = np.asarray(u, float)
    ts, tf = model.time_constants
    th = np.log([model.K, ts, tf])
    h = 1e-5

    def sim(t: np.ndarray) -> np.ndarray:
        return simulate_joint(JointModel.from_time_constants(*np.exp(t)), u, T)

    J = np.stack([(sim(th + h * e) - sim(th - h * e)) / (2 * h) for e in np.eye(3)], 1)
    y0 = sim(th)
    cov = np.linalg.inv(J.T @ J) * noise_std**2
    # d ln ω = -(d ln τs + d ln τf)/2 ; d ln b = (τs d ln τs + τf d ln τf)/(τs + τf) ; ln ζ = ln b + ln ω - ln 2
    L = np.array(
        [
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [0, -0.5, -0.5],
            [0, ts / (ts + tf) - 0.5, tf / (ts + tf) - 0.5],
            [0, ts / (ts + tf), tf / (ts + tf)],
        ]
    )
    sd = np.sqrt(np.diag(L @ cov @ L.T))
    names = ("K", "tau_slow", "tau_fast", "omega_n", "zeta", "2zeta/omega_n")
    sv = np.linalg.svd(J / np.sqrt(np.mean(y0**2)), compute_uv=False)
    return Identifiability(dict(zip(names, sd.tolist(), strict=True)), sv, tf / T)


# ------------------------------------------------------------------------------------------ PD design
def place_pd(model: JointModel, poles: Any, T: float = T_RSI, integrator: bool = True) -> PDGains:
    """PD gains that put two closed-loop poles (z-plane) at ``poles`` (a conjugate pair or two reals).

    The characteristic polynomial ``T z D(z) + N(z) (T K_p z + K_p T_d (z - 1))`` is linear in
    ``(K_p, K_p T_d)``; its remainder modulo ``(z - p1)(z - p2)`` must vanish (two linear equations).
    """
    p = np.asarray(poles, complex)
    if p.shape != (2,):
        raise ValueError(f"poles has shape {p.shape}: expected 2 z-plane poles")
    c = np.poly(p)
    if np.max(np.abs(c.imag)) > 1e-9:
        raise ValueError(f"poles = {poles!r}: expected a conjugate pair or two real poles")
    c = c.real
    nd, dd = discretize_joint(model, T, integrator)
    T = float(T)
    rem = lambda q: np.polydiv(q, c)[1]  # noqa: E731
    pad = lambda v: np.concatenate([np.zeros(2 - len(v)), v])[-2:]  # noqa: E731
    r0 = pad(rem(np.polymul([T, 0.0], dd)))
    ra = pad(rem(np.polymul(nd, [T, 0.0])))
    rb = pad(rem(np.polymul(nd, [1.0, -1.0])))
    a, b = np.linalg.solve(np.stack([ra, rb], 1), -r0)
    if a == 0:
        raise ValueError(f"poles = {poles!r}: placement gives K_p = 0")
    return PDGains(float(a), float(b / a))


class PDDesign(NamedTuple):
    """Result of :func:`design_pd`.

    Gains, all closed-loop poles (z), achieved overshoot (fraction) and ``t_1%`` [s], DC gain, and the
    placement used (``"model_poles"`` or ``"slow_pole_cancellation"``).
    """

    gains: PDGains
    poles: np.ndarray
    overshoot: float
    settling_time: float
    dc_gain: float
    method: str


def _evaluate(model: JointModel, gains: PDGains, T: float, integrator: bool, horizon: float, band: float):
    num, den = joint_closed_loop(model, gains, T, integrator)
    poles = np.roots(den)
    if np.max(np.abs(poles)) >= 1:
        return poles, math.inf, math.inf, math.nan
    t, y = closed_loop_step(model, gains, T, horizon, integrator)
    dc = float(np.polyval(num, 1.0) / np.polyval(den, 1.0))
    info = step_info(t, y, final=dc, band=band)
    return poles, float(info.overshoot), float(info.settling_time), dc


def design_pd(
    model: JointModel,
    settling_time: float,
    overshoot: float = 0.05,
    T: float = T_RSI,
    integrator: bool = True,
    band: float = 0.01,
) -> PDDesign:
    """RSI PD (Eq 6.14) by pole placement so that the closed loop meets ``t_1%`` and an overshoot limit.

    1. Place the closed-loop pair at the poles of the second-order model function with this overshoot
       and settling time (:func:`pt2_from_spec`). Accept it if the actual sampled step response of
       Eq 6.13 — which also has the PD zero and two more poles — stays within the overshoot limit and
       within 2 % of the settling time.
    2. Otherwise place one closed-loop pole on the slow open-loop pole, so that the PD zero cancels it
       (``T_d = T p_s / (1 - p_s)``), and the other real pole where the actual step response settles in
       ``settling_time`` (Brent's method on the pole's decay rate). With Table 6.2's joints the model-pole
       placement overshoots by 25–30 % (the PD zero sits next to the pair), so this is the branch used.

    Args:
        model: Identified open loop.
        settling_time: Target ``t_1%`` [s].
        overshoot: Largest allowed overshoot (fraction; 0.05 = 5 %).
        T: RSI cycle.
        integrator: Loop around ``G_o`` (default) or ``G_An``.
        band: Settling band.

    Raises:
        ValueError: if neither placement meets the specification.
    """
    T = _check_T(T)
    if not (settling_time > 5 * T):
        raise ValueError(f"settling_time = {settling_time!r}: expected more than 5 samples ({5 * T} s)")
    horizon = max(10 * settling_time, 2.0)
    zeta, w = pt2_from_spec(overshoot, settling_time, band)
    s = complex(-zeta * w, w * math.sqrt(max(1 - zeta * zeta, 0.0)))
    pair = [np.exp(s * T), np.exp(np.conj(s) * T)] if zeta < 1 else [math.exp(-w * T)] * 2
    g = place_pd(model, pair, T, integrator)
    poles, os_, ts, dc = _evaluate(model, g, T, integrator, horizon, band)
    log.debug("model-pole placement: Kp=%.4g Td=%.4g overshoot=%.3g t1=%.4g", g.Kp, g.Td, os_, ts)
    if os_ <= overshoot + 1e-12 and abs(ts - settling_time) <= 0.02 * settling_time:
        return PDDesign(g, poles, os_, ts, dc, "model_poles")

    nd, dd = discretize_joint(model, T, integrator)
    ol = np.roots(dd)
    cand = ol[(np.abs(ol.imag) < 1e-12) & (ol.real > 0) & (ol.real < 1 - 1e-12)]
    if cand.size == 0:
        raise ValueError(f"model = {model}: no real slow open-loop pole to cancel; overshoot spec not met ({os_:.3f})")
    p_s = float(np.max(cand.real))

    def gains_for(lam: float) -> PDGains:
        return place_pd(model, [p_s, math.exp(-lam * T)], T, integrator)

    def err(lam: float) -> float:
        try:
            return _evaluate(model, gains_for(lam), T, integrator, horizon, band)[2] - settling_time
        except ValueError:
            return math.inf

    lam0 = -math.log(band) / settling_time
    lam_max = -math.log(1e-6) / T  # the placed pole stays above z = 1e-6
    lo, hi = 0.5 * lam0, min(2.0 * lam0, lam_max)
    for _ in range(30):
        if err(lo) > 0:
            break
        lo *= 0.5
    while err(hi) >= 0 and hi < lam_max:
        hi = min(1.5 * hi, lam_max)
    if not (err(lo) > 0 > err(hi)):
        raise ValueError(
            f"settling_time = {settling_time} s: not reachable by a PD with slow-pole cancellation for {model} "
            f"(the model-pole placement gives overshoot {os_:.3f} and t_1% {ts:.4f} s)"
        )
    lam = scipy.optimize.brentq(err, lo, hi, xtol=1e-12 * lam0, rtol=1e-12)
    g = gains_for(lam)
    poles, os_, ts, dc = _evaluate(model, g, T, integrator, horizon, band)
    if os_ > overshoot + 1e-12:
        raise ValueError(f"overshoot = {overshoot}: the cancelling PD overshoots by {os_:.4f} at t_1% = {ts:.4f} s")
    log.info("PD design: Kp=%.5g Td=%.5g -> overshoot %.2f %%, t_1%% %.1f ms", g.Kp, g.Td, 100 * os_, 1e3 * ts)
    return PDDesign(g, poles, os_, ts, dc, "slow_pole_cancellation")


# ------------------------------------------------------------------------ servo models for loops
SERVO_KINDS = ("ideal", "pt2", "rsi")


def _arr(v: Any, name: str, positive: bool = True) -> np.ndarray:
    a = np.asarray(v, float)
    if not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)) or (not positive and np.any(a < 0)):
        raise ValueError(f"ServoModel.{name} = {v!r}: expected finite values {'> 0' if positive else '>= 0'}")
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class ServoModel:
    """The joint servos between the controller's position command and the actual tcp, along one axis.

    The sampled force-loop analysis (:class:`~controllers.SampledLoop`) puts this block between the
    (delayed, interpolated) command ``r(t)`` and the tcp position ``x_r(t)`` that presses the sensor. With equal
    closed-loop joint dynamics the tcp follows the joints' loop (Eq 6.9–6.12), so one joint loop models the axis.

    Kinds (every parameter may be an array; they broadcast to one batch):

    * ``"ideal"``: ``x_r = r`` (a lag-free robot);
    * ``"pt2"``: ``x_r = ω² / (s² + 2ζω s + ω²) · r`` (continuous; e.g. the model function of a joint loop
      designed to ``t_1%`` and an overshoot, :meth:`from_spec`);
    * ``"rsi"``: the identified joint loop of §6.2.3 — the RSI PD of Eq 6.14 at the cycle time, acting on
      ``e_k = r(t_k) − x_r(t_k)``, its output held over the cycle (ZOH) into Eq 6.7
      ``G_o(s) = K / (s²/ω_n² + 2ζ s/ω_n + 1) · 1/s`` (``integrator=False``: ``G_An`` without the ``1/s``).
      Its PD runs at the loop's cycle, so the same ``K_p, T_d`` at another cycle are another controller.

    Attributes:
        kind: One of :data:`SERVO_KINDS`.
        omega: ``pt2``: bandwidth ω (rad/s); ``rsi``: the joint's ``ω_n``.
        zeta: ``pt2``: damping ratio; ``rsi``: the joint's ``ζ``.
        gain: ``rsi``: the joint's ``K``.
        kp: ``rsi``: PD gain ``K_p``.
        td: ``rsi``: PD derivative time ``T_d`` (s).
        integrator: ``rsi``: loop around ``G_o`` (default) or ``G_An``.
        label: Name for tables and plots.
    """

    kind: str = "ideal"
    omega: Any = None
    zeta: Any = None
    gain: Any = None
    kp: Any = None
    td: Any = None
    integrator: bool = True
    label: str = ""

    def __post_init__(self) -> None:
        if self.kind not in SERVO_KINDS:
            raise ValueError(f"ServoModel.kind = {self.kind!r}: expected one of {SERVO_KINDS}")
        need = {"ideal": (), "pt2": ("omega", "zeta"), "rsi": ("omega", "zeta", "gain", "kp", "td")}[self.kind]
        for f in ("omega", "zeta", "gain", "kp", "td"):
            v = getattr(self, f)
            if f in need:
                if v is None:
                    raise ValueError(f"ServoModel.{f} is required for kind {self.kind!r}")
                object.__setattr__(self, f, _arr(v, f, positive=f != "td"))
            elif v is not None:
                raise ValueError(f"ServoModel.{f} = {v!r} does not apply to kind {self.kind!r}")
        try:
            self.batch_shape  # noqa: B018 - checks that the parameters broadcast
        except ValueError as e:
            raise ValueError(f"ServoModel parameters do not broadcast: {e}") from e
        if not self.label:
            object.__setattr__(self, "label", self.kind)

    # -- presets -----------------------------------------------------------------------------------
    @classmethod
    def ideal(cls) -> ServoModel:
        """A lag-free robot: the tcp is where the command puts it."""
        return cls("ideal", label="ideal")

    @classmethod
    def pt2(cls, omega: Any, zeta: Any, label: str = "") -> ServoModel:
        """Continuous ``ω²/(s² + 2ζω s + ω²)`` (arrays broadcast)."""
        return cls("pt2", omega=omega, zeta=zeta, label=label or "pt2")

    @classmethod
    def from_spec(cls, settling_time: float, overshoot: float = 0.05, band: float = 0.01) -> ServoModel:
        """The PT2 model function with this ``t_1%`` and overshoot (§6.2.3.3: 120 ms, 5 % for A3/A5)."""
        zeta, w = pt2_from_spec(overshoot, settling_time, band)
        return cls("pt2", omega=w, zeta=zeta, label=f"PT2 t1%={1e3 * settling_time:g} ms, {100 * overshoot:g} %")

    @classmethod
    def rsi(cls, model: JointModel, gains: PDGains, integrator: bool = True, label: str = "") -> ServoModel:
        """One identified joint (Eq 6.7) closed by the RSI PD (Eq 6.14)."""
        return cls(
            "rsi", omega=model.omega_n, zeta=model.zeta, gain=model.K, kp=gains.Kp, td=gains.Td,
            integrator=integrator, label=label or "rsi",
        )  # fmt: skip

    @classmethod
    def table_6_2(cls, joint: str = "A3", gains: str = "designed", integrator: bool = True) -> ServoModel:
        """The Table 6.2 loop of one joint as a preset.

        Args:
            joint: ``"A2"``, ``"A3"`` or ``"A5"``.
            gains: ``"designed"`` — the PD of :func:`design_pd` that meets the thesis's targets
                (:data:`JOINT_SETTLING_TARGETS`, 5 %) at 4 ms; ``"table"`` — Table 6.2's own ``K_p, T_d``
                (around ``G_o`` they overshoot 67–75 % and settle in seconds, see docs/CONTROLLERS_ANALYSIS.md).
            integrator: Loop around ``G_o`` (with the ``1/s``) or ``G_An`` (then only with ``gains="table"``).
        """
        if joint not in TABLE_6_2:
            raise ValueError(f"joint = {joint!r}: expected one of {sorted(TABLE_6_2)}")
        if gains not in ("designed", "table"):
            raise ValueError(f"gains = {gains!r}: expected 'designed' or 'table'")
        if gains == "designed" and not integrator:
            raise ValueError(
                "gains = 'designed' needs integrator=True: design_pd places the poles of the G_o loop; the literal "
                "G_An reading (integrator=False) goes with Table 6.2's own gains (gains='table')"
            )
        model, table = TABLE_6_2[joint]
        g = _designed_gains(joint) if gains == "designed" else table
        return cls.rsi(model, g, integrator, label=f"Table 6.2 {joint} ({gains} PD)")

    # -- structure -----------------------------------------------------------------------------------
    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Broadcast shape of the parameters (``()`` for scalars and for ``ideal``)."""
        vals = [
            np.shape(getattr(self, f)) for f in ("omega", "zeta", "gain", "kp", "td") if getattr(self, f) is not None
        ]
        return np.broadcast_shapes(*vals) if vals else ()

    @property
    def n_states(self) -> int:
        """Continuous states: 0 (ideal), 2 (pt2), 3 (rsi around ``G_o``) or 2 (rsi around ``G_An``)."""
        return {"ideal": 0, "pt2": 2, "rsi": 3 if self.integrator else 2}[self.kind]

    def state_space(self, shape: tuple[int, ...] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous part ``ẋ = A x + B u``, ``x_r = C x`` broadcast to ``shape`` (default the batch shape).

        ``u`` is the command ``r`` (``pt2``) or the held PD output (``rsi``); the first state is ``x_r``.
        ``ideal`` has no states (``x_r = r``): ``A (…, 0, 0)``.
        """
        shape = self.batch_shape if shape is None else shape
        n = self.n_states
        A, B, C = np.zeros((*shape, n, n)), np.zeros((*shape, n, 1)), np.zeros((*shape, 1, n))
        if n == 0:
            return A, B, C
        w = np.broadcast_to(self.omega, shape)
        z = np.broadcast_to(self.zeta, shape)
        C[..., 0, 0] = 1.0
        if self.kind == "pt2":  # [x_r, ẋ_r]
            A[..., 0, 1] = 1.0
            A[..., 1, 0] = -(w**2)
            A[..., 1, 1] = -2.0 * z * w
            B[..., 1, 0] = w**2
            return A, B, C
        K = np.broadcast_to(self.gain, shape)
        if self.integrator:  # [q, v, v̇] with v = G_An u, q = ∫ v
            A[..., 0, 1] = 1.0
            A[..., 1, 2] = 1.0
            A[..., 2, 1] = -(w**2)
            A[..., 2, 2] = -2.0 * z * w
            B[..., 2, 0] = K * w**2
        else:  # [q, q̇] with q = G_An u
            A[..., 0, 1] = 1.0
            A[..., 1, 0] = -(w**2)
            A[..., 1, 1] = -2.0 * z * w
            B[..., 1, 0] = K * w**2
        return A, B, C

    def pd_coefficients(self, T: float, shape: tuple[int, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(a0, a1)`` of the RSI PD recursion ``u_k = a0 e_k + a1 e_{k−1}`` (Eq 6.14) at cycle ``T``."""
        if self.kind != "rsi":
            raise ValueError(f"pd_coefficients: kind {self.kind!r} has no PD (only 'rsi')")
        T = _check_T(T)
        shape = self.batch_shape if shape is None else shape
        kp, td = np.broadcast_to(self.kp, shape), np.broadcast_to(self.td, shape)
        return kp * (T + td) / T, -kp * td / T

    def index(self, i) -> ServoModel:
        """One element (or a sub-batch) of a batched servo."""
        kw = {f: (None if getattr(self, f) is None else np.broadcast_to(getattr(self, f), self.batch_shape)[i])
              for f in ("omega", "zeta", "gain", "kp", "td")}  # fmt: skip
        return dataclasses.replace(self, **kw)


_DESIGNED: dict[str, PDGains] = {}


def _designed_gains(joint: str) -> PDGains:
    if joint not in _DESIGNED:
        model = TABLE_6_2[joint][0]
        _DESIGNED[joint] = design_pd(model, JOINT_SETTLING_TARGETS[joint], 0.05, T_RSI).gains
    return _DESIGNED[joint]


# ------------------------------------------------------------------------- drill tip (Eq 6.5–6.12)
@dataclasses.dataclass(frozen=True)
class DrillKinematics:
    """Planar A2–A3–A5 model of the drilling pose (Eq 6.5, Fig 6.10); lengths [m].

    ``w_x = l2 sin q2 + l3 cos(q2+q3) - l4 sin(q2+q3+q5)``, ``w_z = l1 + l2 cos q2 - l3 sin(q2+q3) -
    l4 cos(q2+q3+q5)``; at ``q = 0`` the upper arm is vertical, the forearm horizontal and the tool points
    down (the drill axis is the base's -Z). ``l1..l3`` are the KR10 R1100 sixx's (0.400, 0.560, 0.515;
    the 0.035 m elbow offset is neglected as in Eq 6.5); ``l4`` = flange 0.080 m plus a ~0.40 m drill tool
    (representative; the thesis needs only ``|l2 - l4| ≪ l4``).
    """

    l1: float = 0.400
    l2: float = 0.560
    l3: float = 0.515
    l4: float = 0.480

    def fk(self, q: Any) -> np.ndarray:
        """Tip position ``(..., 2)`` = ``[w_x, w_z]`` for joint angles ``q (..., 3)`` = ``[q2, q3, q5]``."""
        q = np.asarray(q, float)
        if q.shape[-1:] != (3,):
            raise ValueError(f"q has shape {q.shape}: expected (..., 3) = [q2, q3, q5]")
        q2, q23, q235 = q[..., 0], q[..., 0] + q[..., 1], q.sum(-1)
        wx = self.l2 * np.sin(q2) + self.l3 * np.cos(q23) - self.l4 * np.sin(q235)
        wz = self.l1 + self.l2 * np.cos(q2) - self.l3 * np.sin(q23) - self.l4 * np.cos(q235)
        return np.stack([wx, wz], -1)

    def jacobian(self, q: Any) -> np.ndarray:
        """``∂[w_x, w_z]/∂[q2, q3, q5]`` ``(..., 2, 3)``; at ``q = 0`` it is Eq 6.6."""
        q = np.asarray(q, float)
        q2, q23, q235 = q[..., 0], q[..., 0] + q[..., 1], q.sum(-1)
        a = -self.l4 * np.cos(q235)
        b = self.l4 * np.sin(q235)
        jx = np.stack([self.l2 * np.cos(q2) - self.l3 * np.sin(q23) + a, -self.l3 * np.sin(q23) + a, a], -1)
        jz = np.stack([-self.l2 * np.sin(q2) - self.l3 * np.cos(q23) + b, -self.l3 * np.cos(q23) + b, b], -1)
        return np.stack([jx, jz], -2)

    def ik(self, tip: Any, phi: Any = 0.0) -> np.ndarray:
        """Joint angles ``(..., 3)`` placing the tip at ``tip (..., 2)`` with tool angle ``q2+q3+q5 = phi``.

        Closed form (the elbow branch through ``q = 0``): the wrist is ``tip + l4 (sin φ, cos φ)``;
        ``sin q3 = -(|r|² - l2² - l3²) / (2 l2 l3)`` with ``r`` the wrist relative to the A2 axis, then
        ``q2 = atan2(r_x, r_z) - atan2(l3 cos q3, l2 - l3 sin q3)``.
        """
        tip = np.asarray(tip, float)
        phi = np.asarray(phi, float)
        rx = tip[..., 0] + self.l4 * np.sin(phi)
        rz = tip[..., 1] + self.l4 * np.cos(phi) - self.l1
        s3 = -(rx * rx + rz * rz - self.l2**2 - self.l3**2) / (2 * self.l2 * self.l3)
        if np.any(np.abs(s3) > 1):
            raise ValueError("tip: a target is out of reach of the A2-A3 links")
        q3 = np.arcsin(s3)
        q2 = np.arctan2(rx, rz) - np.arctan2(self.l3 * np.cos(q3), self.l2 - self.l3 * s3)
        return np.stack(np.broadcast_arrays(q2, q3, phi - q2 - q3), -1)


class TipDeviation(NamedTuple):
    """Result of :func:`simulate_tip_deviation`: ``t (N,)``, references and responses ``(N, 3)``, tips ``(N, 2)``."""

    t: np.ndarray
    q_ref: np.ndarray
    q: np.ndarray
    tip_ref: np.ndarray
    tip: np.ndarray

    @property
    def lateral(self) -> np.ndarray:
        """Offset from the drilling axis, ``x(q) - x(q_ref)`` [m] ``(N,)``."""
        return self.tip[:, 0] - self.tip_ref[:, 0]

    @property
    def axial(self) -> np.ndarray:
        """Axial tracking error ``z(q) - z(q_ref)`` [m] ``(N,)``."""
        return self.tip[:, 1] - self.tip_ref[:, 1]

    @property
    def max_lateral(self) -> float:
        """``max |lateral|`` [m]."""
        return float(np.max(np.abs(self.lateral)))


def depth_chirp(
    duration: float = 10.0, dt: float = 1e-3, amplitude: float = 2e-3, f0: float = 0.2, f1: float = 4.0
) -> tuple[np.ndarray, np.ndarray]:
    """Drilling-depth chirp ``d(t) = A (1 - cos φ(t)) / 2``, ``φ̇ = 2π f(t)`` linear ``f0 → f1``: ``(t, d)``.

    Starts at rest; peak feed rate ``π A f1`` (defaults: 25 mm/s = 1500 mm/min, between the thesis's
    300 mm/min drilling and 3000 mm/min service feeds).
    """
    if not (duration > 0 and dt > 0 and amplitude > 0 and 0 < f0 <= f1 < 0.5 / dt):
        raise ValueError(
            f"duration, dt, amplitude, f0, f1 = {duration}, {dt}, {amplitude}, {f0}, {f1}: "
            "expected > 0 and f0 <= f1 < Nyquist"
        )
    t = np.arange(int(round(duration / dt)) + 1) * dt
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / duration * t * t)
    return t, 0.5 * amplitude * (1 - np.cos(phase))


def _respond(sys: Any, t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Response of a continuous ``(num, den)``/``lti`` or a discrete ``dlti`` to ``u`` on grid ``t``."""
    if isinstance(sys, scipy.signal.dlti):
        dt = float(sys.dt)
        if abs((t[1] - t[0]) - dt) > 1e-12 * dt and abs(round((t[1] - t[0]) / dt) - (t[1] - t[0]) / dt) > 1e-9:
            raise ValueError(f"discrete loop dt = {dt}: the time grid spacing {t[1] - t[0]} must be a multiple of it")
        k = int(round((t[1] - t[0]) / dt)) if t[1] - t[0] >= dt else 1
        if k != 1:
            raise ValueError("simulate the discrete loops on a grid with the loop's own sample time")
        tf = sys.to_tf()
        num, den = np.atleast_1d(np.squeeze(tf.num)), np.atleast_1d(np.squeeze(tf.den))
        num = np.concatenate([np.zeros(len(den) - len(num)), num])  # positive powers of z -> z^-1 form
        return scipy.signal.lfilter(num, den, u)
    lti = sys if isinstance(sys, scipy.signal.lti) else scipy.signal.lti(*sys)
    _, y, _ = scipy.signal.lsim(lti, u, t)
    return y


def simulate_tip_deviation(
    t: np.ndarray,
    depth: np.ndarray,
    loops: Any,
    kin: DrillKinematics | None = None,
    q0: Any = (0.0, 0.0, 0.0),
) -> TipDeviation:
    """Tool-tip motion when joint references for a straight drilling path pass through joint dynamics.

    The references ``q_ref(t)`` keep the tip on the vertical line through ``FK(q0)`` at depth ``d(t)``
    and the tool angle fixed (the drill controller's Eq 3.17 in the planar model); each joint follows
    its own closed loop, ``Δq_n = G_cl,n Δq_n,ref`` (Eq 6.8), and the tip is ``FK(q)`` (Eq 6.5). With
    equal loops the first-order lateral motion cancels (Eq 6.10–6.12).

    Args:
        t: Uniform times ``(N,)``.
        depth: Drilling depth ``(N,)`` [m] (positive down).
        loops: Three closed loops for ``[A2, A3, A5]``: continuous ``(num, den)`` / ``scipy.signal.lti``
            (any grid) or ``scipy.signal.dlti`` (grid spacing = their ``dt``).
        kin: The planar kinematics (default :class:`DrillKinematics`).
        q0: Start configuration ``[q2, q3, q5]``.
    """
    kin = kin or DrillKinematics()
    t, depth = np.asarray(t, float), np.asarray(depth, float)
    if t.ndim != 1 or depth.shape != t.shape or t.size < 2:
        raise ValueError(f"t {t.shape} and depth {depth.shape}: expected equal 1-D arrays of >= 2 samples")
    if len(loops) != 3:
        raise ValueError(f"loops has {len(loops)} entries: expected 3 (A2, A3, A5)")
    q0 = np.asarray(q0, float)
    start = kin.fk(q0)
    targets = np.stack([np.full_like(depth, start[0]), start[1] - depth], -1)
    q_ref = kin.ik(targets, phi=float(q0.sum()))
    dq = np.stack([_respond(sys, t, q_ref[:, i] - q0[i]) for i, sys in enumerate(loops)], -1)
    q = q0 + dq
    return TipDeviation(t, q_ref, q, kin.fk(q_ref), kin.fk(q))
