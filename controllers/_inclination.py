"""Knife-inclination control of the plastering tool (THESIS_MAP "Knife inclination control", §6.3.1, Eq 6.15–6.18).

The outer loop runs at 100 Hz: the knife shape estimate ``(Δx, Δz, Δφ)`` arrives at ~30 Hz and late, the
:class:`KalmanUpsampler` turns it into a 100 Hz estimate, :func:`inclination_error` (Eq 6.15) gives the angle
error about the knife's bending axis, the :class:`InclinationPI` turns it into a correction angle, and
:func:`rotate_about_tip` (Eq 6.16) rotates the flange about the estimated tip by that angle. The PI is designed
by :func:`design_inclination_pi` on the identified open loop Eq 6.18 (or one fitted by
:func:`identify_second_order`).

Frames and units. The shape is that of the tip in the knife mount frame M (``knife_net``): ``x_M`` along the
undeformed blade from the clamp edge, ``z_M`` the back-face normal toward the camera (the blade bends toward
``+z_M``); tip position ``(L - Δx, 0, Δz)`` [mm] and tip tangent ``(cos Δφ, 0, sin Δφ)``. The tip frame K has
``z_K`` = the blade tangent at the tip (the approach vector), ``x_K = -y_M`` (the bending axis: inclination
rotations are about ``x_K``) and ``y_K = z_K × x_K``. Transforms are in metres; angles in radians except the
shape's ``Δφ`` (degrees, as the estimator reports it).

Choices the thesis leaves open, and the ones made here:

* **Eq 6.15 signed.** The thesis gives the magnitude ``‖z_d × z‖ / (‖z_d‖ ‖z‖) = |sin Δα| ≈ |Δα|``; its sign
  (the direction of the correction) is implicit, and the form saturates at 90°. :func:`inclination_error`
  returns ``atan2((z × z_d)·x̂, z·z_d)``: exact for vectors perpendicular to the axis, and then
  ``|sin(Δα)|`` equals the thesis's expression.
* **Settling band 2 %.** The thesis reports "7 % overshoot and 455 ms settling time" without a band. The
  default is 2 %, the textbook band and the default of MATLAB's ``stepinfo`` (the tool such a design is
  usually checked with); it is an argument of every function that measures settling.
* **Pole placement with two gains.** ``s(a2 s² + a1 s + 1) + K(Kp s + Ki)`` is third order; a PI fixes only
  two coefficients, so the pole sum stays ``-a1/a2``. The dominant pair ``(ζ, ω)`` is placed and the third
  pole is ``p3 = a1/a2 - 2ζω``. The PI zero and ``p3`` shift the step response away from the pair's PT2
  formulas, so ``(ζ, ω)`` is solved so that the *actual* closed loop meets the overshoot and settling time:
  for each ``ω`` the ``ζ`` that gives the overshoot (Brent), then the ``ω`` nearest the PT2 guess where the
  settling time is met (Brent on a continuous branch).
* **Discrete PI** (backward-Euler integral, the current error enters at once):
  ``I[k] = I[k-1] + Ki T e[k]``, ``u[k] = sat(Kp e[k] + I[k])``. Anti-windup by **clamping** (conditional
  integration): the integral is held while the output is saturated and the error drives it further out.
* **Measurement delay in the Kalman filter.** An estimate that describes the state ``d`` ticks ago is fused
  with the measurement row ``H = [1, -d T]`` (the constant-velocity model propagated back from now): exact
  for the model's ramps, so the delayed estimate gives no lag. The correlation of the process noise over the
  delay with the prior is neglected: with the default noise and ~30 Hz estimates 7 ticks late this costs ~3 %
  RMS against the exact filter that carries the last ``d`` states (``tests/test_inclination.py``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
import torch

from cfw_learn import as_tensor, invert_transform, make_transform, mm, quat_to_matrix

from ._stability import pt2_from_spec, step_info

__all__ = [
    "EQ_6_18",
    "INCLINATION_U_MAX",
    "KNIFE_MEAS_STD",
    "KNIFE_PROCESS_PSD",
    "InclinationPI",
    "KalmanUpsampler",
    "PIDesign",
    "SecondOrderFit",
    "SecondOrderPlant",
    "design_inclination_pi",
    "identify_second_order",
    "inclination_error",
    "knife_tip_transform",
    "pi_step_response",
    "rotate_about_tip",
]


# ------------------------------------------------------------------------------------------ geometry
def _tensor(x: Any, name: str, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, bool]:
    """``(tensor, was_tensor)``; non-tensors become float64."""
    if isinstance(x, torch.Tensor):
        return as_tensor(x, name, dtype=dtype), True
    return as_tensor(x, name, dtype=dtype or torch.float64), False


def _out(t: torch.Tensor, tensor_in: bool):
    return t if tensor_in else t.detach().cpu().numpy()


def _check_last(t: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if t.ndim < len(shape) or tuple(t.shape[t.ndim - len(shape) :]) != shape:
        want = "(..., " + ", ".join(map(str, shape)) + ")"
        raise ValueError(f"{name} has shape {tuple(t.shape)}: expected {want}")


def _scalar_or(x: Any, name: str, like: torch.Tensor, shape: tuple[int, ...] | None = None) -> Any:
    """A Python number stays one (no host-to-device copy inside a captured graph); else a tensor (of ``shape``)."""
    if isinstance(x, int | float | np.floating | np.integer) and not isinstance(x, bool):
        return float(x)
    t, _ = _tensor(x, name, like.dtype)
    if shape is not None and tuple(t.shape) not in ((), tuple(shape)):
        raise ValueError(f"{name} has shape {tuple(t.shape)}: expected a scalar or {tuple(shape)}")
    return t.to(like.device)


def _rot_x(angle: torch.Tensor) -> torch.Tensor:
    """``Rot(angle, x)`` ``(..., 3, 3)`` through the quaternion helper (its zero check off: no host sync)."""
    h = 0.5 * angle
    zero = torch.zeros_like(h)
    return quat_to_matrix(torch.stack([torch.sin(h), zero, zero, torch.cos(h)], -1), check=False)


def knife_tip_transform(shape: Any, length_mm: Any = 100.0, T_flange_mount: Any = None, dtype=None):
    """Tip frame K in the flange frame F from the estimated knife shape: ``T_F_K = T_F_M · T_M_K``.

    ``T_M_K = Trans(L - Δx, 0, Δz) · R0 · Rot_x(Δφ)`` with ``R0 = [[0,0,1],[-1,0,0],[0,-1,0]]`` (columns
    ``x_K = -y_M``, ``y_K = -z_M``, ``z_K = x_M`` at ``Δφ = 0``), so ``z_K = (cos Δφ, 0, sin Δφ)`` in M.

    Args:
        shape: ``(B, 3)`` = ``(Δx mm, Δz mm, Δφ deg)`` of the tip relative to M (``(3,)`` for one).
        length_mm: Free blade length ``L`` [mm], scalar or ``(B,)`` (100 mm nominal).
        T_flange_mount: ``T_F_M`` ``(4, 4)`` or ``(B, 4, 4)`` in metres (identity if ``None``).
        dtype: Result dtype (default: the tensor's, float64 for NumPy input).

    Returns:
        ``T_F_K`` ``(B, 4, 4)`` in metres (NumPy in, NumPy out).
    """
    s, is_t = _tensor(shape, "shape", dtype)
    _check_last(s, (3,), "shape (Δx mm, Δz mm, Δφ deg)")
    L = _scalar_or(length_mm, "length_mm", s, s.shape[:-1])
    c, sn = torch.cos(torch.deg2rad(s[..., 2])), torch.sin(torch.deg2rad(s[..., 2]))
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rows = [[zero, sn, c], [-one, zero, zero], [zero, -c, sn]]  # R0 · Rot_x(Δφ), built on the device
    R = torch.stack([torch.stack(r, -1) for r in rows], -2)
    p = torch.stack([L - s[..., 0], zero, s[..., 1]], -1) * 1e-3
    T = make_transform(R, p)
    if T_flange_mount is not None:
        TFM, _ = _tensor(T_flange_mount, "T_flange_mount", s.dtype)
        _check_last(TFM, (4, 4), "T_flange_mount")
        TFM = TFM.to(s.device)
        T = mm(TFM.expand(*T.shape[:-2], 4, 4), T)
    return _out(T, is_t)


def inclination_error(z_desired: Any, z_actual: Any, axis: Any):
    """Signed inclination error Δα (Eq 6.15): the angle about ``axis`` taking ``z_actual`` to ``z_desired``.

    ``Δα = atan2((z_a × z_d)·â, z_a·z_d)`` with ``â = axis/‖axis‖`` (``x_K``). Exact for vectors perpendicular
    to the axis; there ``|sin Δα| = ‖z_d × z_a‖/(‖z_d‖ ‖z_a‖)``, the thesis's small-angle magnitude, which
    carries no sign and saturates at 90°. Independent of the vectors' lengths and finite for any nonzero
    input (no value checks on tensors: no host sync).

    Args:
        z_desired: Desired approach vector ``(..., 3)``.
        z_actual: Estimated approach vector ``(..., 3)``.
        axis: Rotation axis ``(..., 3)`` (the knife's ``x_K``), broadcast against the others.

    Returns:
        ``(...)`` [rad] in ``(-π, π]`` (NumPy in, NumPy out).
    """
    zd, t1 = _tensor(z_desired, "z_desired")
    za, t2 = _tensor(z_actual, "z_actual", zd.dtype)
    a, t3 = _tensor(axis, "axis", zd.dtype)
    for v, n in ((zd, "z_desired"), (za, "z_actual"), (a, "axis")):
        _check_last(v, (3,), n)
    za, a = za.to(zd.device), a.to(zd.device)
    zd, za, a = torch.broadcast_tensors(zd, za, a)
    a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True).clamp_min(1e-300)
    ang = torch.atan2((torch.linalg.cross(za, zd) * a).sum(-1), (za * zd).sum(-1))
    return _out(ang, t1 or t2 or t3)


def rotate_about_tip(T_B_K: Any, T_F_K: Any, dalpha: Any):
    """New flange pose rotating the knife about its tip by Δα (Eq 6.16): ``T_B_K · Rot_x(Δα) · T_F_K⁻¹``.

    The tip position stays where it was; the approach vector ``z_K`` turns by ``dalpha`` about ``x_K``. With
    ``dalpha = inclination_error(z_d, z_K, x_K)`` it lands on ``z_d`` (for ``z_d ⟂ x_K``).

    Args:
        T_B_K: Tip pose in the base frame ``(B, 4, 4)`` (current: ``T_B_F · T_F_K``; or the desired waypoint).
        T_F_K: Tip in the flange frame ``(B, 4, 4)`` or ``(4, 4)`` (:func:`knife_tip_transform`).
        dalpha: Rotation about ``x_K`` [rad], ``(B,)`` or scalar.

    Returns:
        ``T_B_F_new`` ``(B, 4, 4)`` (NumPy in, NumPy out).
    """
    TBK, t1 = _tensor(T_B_K, "T_B_K")
    TFK, t2 = _tensor(T_F_K, "T_F_K", TBK.dtype)
    _check_last(TBK, (4, 4), "T_B_K")
    _check_last(TFK, (4, 4), "T_F_K")
    t3 = isinstance(dalpha, torch.Tensor)
    da = _scalar_or(dalpha, "dalpha", TBK)
    TFK = TFK.to(TBK.device)
    da = torch.full((), da, dtype=TBK.dtype, device=TBK.device) if isinstance(da, float) else da
    batch = torch.broadcast_shapes(TBK.shape[:-2], TFK.shape[:-2], da.shape)
    dT = make_transform(_rot_x(da), torch.zeros(*da.shape, 3, dtype=TBK.dtype, device=TBK.device))
    T = mm(mm(TBK.expand(*batch, 4, 4), dT.expand(*batch, 4, 4)), invert_transform(TFK).expand(*batch, 4, 4))
    return _out(T, t1 or t2 or t3)


# -------------------------------------------------------------------------------------- the plant
class SecondOrderPlant(NamedTuple):
    """``G(s) = gain / (a2 s² + a1 s + 1)`` (Eq 6.18's form); ``ω_n = 1/√a2``, ``ζ = a1 / (2√a2)``."""

    gain: float
    a2: float
    a1: float

    @property
    def omega_n(self) -> float:
        """Natural frequency [rad/s]."""
        return 1.0 / math.sqrt(self.a2)

    @property
    def zeta(self) -> float:
        """Damping ratio."""
        return self.a1 / (2.0 * math.sqrt(self.a2))

    @classmethod
    def from_omega_zeta(cls, gain: float, omega_n: float, zeta: float) -> SecondOrderPlant:
        """The plant with DC gain ``gain``, natural frequency ``omega_n`` [rad/s] and damping ``zeta``."""
        return cls(float(gain), 1.0 / omega_n**2, 2.0 * zeta / omega_n)

    def validate(self) -> SecondOrderPlant:
        """Raise ``ValueError`` unless ``gain`` is finite and nonzero and ``a2, a1 > 0``; returns self."""
        g, a2, a1 = (float(v) for v in self)
        if not (math.isfinite(g) and g != 0):
            raise ValueError(f"plant.gain = {g!r}: expected a finite nonzero gain")
        for n, v in (("a2", a2), ("a1", a1)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant.{n} = {v!r}: expected a finite number > 0 (a stable, damped plant)")
        return SecondOrderPlant(g, a2, a1)


def _as_plant(plant: Any) -> SecondOrderPlant:
    if not isinstance(plant, SecondOrderPlant):
        if not (isinstance(plant, tuple | list) and len(plant) == 3):
            raise TypeError(f"plant = {plant!r}: expected a SecondOrderPlant or (gain, a2, a1)")
        plant = SecondOrderPlant(*plant)
    return plant.validate()


EQ_6_18 = SecondOrderPlant(1.63, 0.0043, 0.1036)
"""The identified open loop of the inclination (Eq 6.18): ω_n = 15.25 rad/s, ζ = 0.79."""


def _pos(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise TypeError(f"{name} = {v!r}: expected a number")
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} = {v!r}: expected a finite number > 0")
    return float(v)


def _zoh2(omega_n: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization of ``ω²/(s² + 2ζω s + ω²)`` as ``lfilter`` coefficients ``(b, a)`` in ``z⁻¹``."""
    M = np.zeros((3, 3))
    M[0, 1], M[1, 0], M[1, 1], M[1, 2] = 1.0, -(omega_n**2), -2.0 * zeta * omega_n, omega_n**2
    E = scipy.linalg.expm(M * dt)
    Ad, Bd = E[:2, :2], E[:2, 2]
    a = np.array([1.0, -np.trace(Ad), np.linalg.det(Ad)])
    return np.array([0.0, Bd[0], Ad[0, 1] * Bd[1] - Ad[1, 1] * Bd[0]]), a  # C adj(zI - Ad) Bd, C = [1, 0]


def _pi_loop(plant: SecondOrderPlant, kp: float, ki: float, T: float | None, delay_ticks: int):
    """Closed loop ``(num, den)`` of PI + plant: in ``s``, or in ``z⁻¹`` for the backward-Euler PI at period T."""
    K, a2, a1 = plant
    if T is None:
        return np.array([K * kp, K * ki]), np.array([a2, a1, 1.0 + K * kp, K * ki])
    b, a = _zoh2(plant.omega_n, plant.zeta, T)
    ln = np.convolve([kp + ki * T, -kp], K * b)  # C(z) = ((Kp + Ki T) - Kp z⁻¹) / (1 - z⁻¹)
    ld = np.convolve([1.0, -1.0], a)
    ln = np.r_[np.zeros(delay_ticks), ln]
    ld = np.r_[ld, np.zeros(delay_ticks)]
    return ln, np.polyadd(ld[::-1], ln[::-1])[::-1]  # add as polynomials in z⁻¹


def _continuous_step(num: np.ndarray, den: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Exact step response of ``num/den`` (strictly proper) by residues; ``scipy.signal.step`` if poles repeat."""
    p = np.roots(den)
    scale = max(np.max(np.abs(p)), 1e-300)
    gaps = np.abs(p[:, None] - p[None, :]) + np.eye(p.size) * scale
    if np.min(gaps) < 1e-6 * scale or np.min(np.abs(p)) < 1e-9 * scale:
        return scipy.signal.step((num, den), T=t)[1]
    r = np.polyval(num, p) / (p * np.polyval(np.polyder(den), p))
    y = np.full(t.shape, np.polyval(num, 0.0) / np.polyval(den, 0.0))
    for pi, ri in zip(p, r, strict=True):
        if pi.imag > 0:  # a conjugate pair: 2 Re(r e^{pt})
            y += 2 * np.exp(pi.real * t) * (ri.real * np.cos(pi.imag * t) - ri.imag * np.sin(pi.imag * t))
        elif pi.imag == 0:
            y += ri.real * np.exp(pi.real * t)
    return y


def pi_step_response(
    plant: SecondOrderPlant, kp: float, ki: float, t_end: float, T: float | None = None, delay_ticks: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop unit step response of PI + plant (unity feedback).

    Args:
        plant: The open loop.
        kp: Proportional gain.
        ki: Integral gain (``u = Kp e + Ki ∫e``).
        t_end: Horizon [s].
        T: ``None``: the continuous loop, exact, at 4001 points; else the discrete loop of
            :class:`InclinationPI` at period ``T`` on the ZOH plant (exact at the samples).
        delay_ticks: Extra loop delay in samples (discrete only).

    Returns:
        ``(t (N,), y (N,))``.
    """
    plant = _as_plant(plant)
    t_end = _pos("t_end", t_end)
    if T is None:
        t = np.linspace(0.0, t_end, 4001)
        return t, _continuous_step(*_pi_loop(plant, kp, ki, None, 0), t)
    T = _pos("T", T)
    if not (isinstance(delay_ticks, int | np.integer) and delay_ticks >= 0):
        raise ValueError(f"delay_ticks = {delay_ticks!r}: expected an integer >= 0")
    num, den = _pi_loop(plant, kp, ki, T, int(delay_ticks))
    n = int(round(t_end / T)) + 1
    return np.arange(n) * T, scipy.signal.lfilter(num, den, np.ones(n))


# ---------------------------------------------------------------------------------------- PI design
class PIDesign(NamedTuple):
    """Result of :func:`design_inclination_pi`.

    Attributes:
        kp, ki: PI gains (``u = Kp e + Ki ∫e dt``).
        zeta, omega_n: The placed dominant pair.
        third_pole: The third closed-loop pole ``-p3`` [rad/s] (``p3 = a1/a2 - 2ζω``).
        poles: Continuous closed-loop poles ``(3,)`` complex.
        overshoot, settling_time: Continuous closed-loop step metrics (fraction; s into ``1 ± band``).
        band: Settling band used.
        T: Discrete period [s] (``nan`` without one).
        discrete_overshoot, discrete_settling_time: The same PI at period ``T`` (:class:`InclinationPI`) on
            the ZOH plant with ``delay_ticks`` extra delay (``nan`` without ``T``).
        discrete_poles: Its closed-loop poles (z), empty without ``T``.
        delay_ticks: Extra delay of the discrete evaluation.
    """

    kp: float
    ki: float
    zeta: float
    omega_n: float
    third_pole: float
    poles: np.ndarray
    overshoot: float
    settling_time: float
    band: float
    T: float
    discrete_overshoot: float
    discrete_settling_time: float
    discrete_poles: np.ndarray
    delay_ticks: int


def _place(plant: SecondOrderPlant, zeta: float, w: float) -> tuple[float, float, float]:
    K, a2, a1 = plant
    p3 = a1 / a2 - 2.0 * zeta * w
    return ((w * w + 2 * zeta * w * p3) * a2 - 1.0) / K, w * w * p3 * a2 / K, p3


def _metrics(plant, kp, ki, horizon, band, T=None, delay_ticks=0) -> tuple[float, float]:
    t, y = pi_step_response(plant, kp, ki, horizon, T, delay_ticks)
    info = step_info(t, y, final=1.0, band=band)  # a PI loop has DC gain 1
    return float(info.overshoot), float(info.settling_time)


def design_inclination_pi(
    plant: SecondOrderPlant = EQ_6_18,
    overshoot: float = 0.07,
    settling: float = 0.455,
    band: float = 0.02,
    T: float | None = None,
    delay_ticks: int = 0,
) -> PIDesign:
    """PI for the inclination loop by pole placement so that the closed loop meets the step specs.

    Places the dominant pair ``(ζ, ω)`` of ``a2 s³ + a1 s² + (1 + K Kp) s + K Ki`` (the third pole follows
    from the fixed pole sum) and solves ``(ζ, ω)`` so that the closed loop's actual step response — with the
    PI zero and the third pole — has ``overshoot`` and ``settling`` (module docstring). Defaults: Eq 6.18 and
    the thesis's 7 % / 455 ms into a 2 % band.

    Args:
        plant: Open loop ``K / (a2 s² + a1 s + 1)`` (a :class:`SecondOrderPlant` or ``(K, a2, a1)``).
        overshoot: Target overshoot (fraction, ``0 < overshoot < 1``).
        settling: Target settling time [s] into ``1 ± band``.
        band: Settling band (fraction).
        T: Outer-loop period [s] for the discrete evaluation (e.g. 0.01 for 100 Hz), or ``None``.
        delay_ticks: Extra delay of the discrete loop [samples].

    Raises:
        ValueError: on bad arguments, or when no placement meets the specs.
    """
    plant = _as_plant(plant)
    if not (isinstance(overshoot, int | float) and 0 < overshoot < 1):
        raise ValueError(f"overshoot = {overshoot!r}: expected a fraction 0 < overshoot < 1 (0.07 = 7 %)")
    settling = _pos("settling", settling)
    if not (isinstance(band, int | float) and 0 < band < 1):
        raise ValueError(f"band = {band!r}: expected a fraction 0 < band < 1 (0.02 = 2 %)")
    if T is not None and not _pos("T", T) * 5 < settling:
        raise ValueError(f"T = {T!r}: expected a period under settling/5 = {settling / 5} s")
    horizon = 8.0 * settling
    K, a2, a1 = plant

    def zeta_for(w: float) -> float:
        def f(z):
            return _metrics(plant, *_place(plant, z, w)[:2], horizon, band)[0] - overshoot

        hi = (1 - 1e-3) * a1 / (2 * a2 * w)  # p3 > 0.1 % of the pole sum: a creeping loop, no overshoot
        lo = min(0.02, 0.5 * hi)
        if not (f(lo) > 0 > f(hi)):
            return math.nan
        return scipy.optimize.brentq(f, lo, hi, xtol=1e-10)

    def g(w: float) -> float:
        z = zeta_for(w)
        return math.nan if math.isnan(z) else _metrics(plant, *_place(plant, z, w)[:2], horizon, band)[1] - settling

    w0 = pt2_from_spec(overshoot, settling, band)[1]
    grid = {0: g(w0)}
    found = None
    for k in range(1, 41):  # the branch nearest the PT2 guess: ω0·1.05^±k
        for j in (k, -k):
            grid[j] = g(w0 * 1.05**j)
            i0 = j - 1 if j > 0 else j + 1
            a, b = grid[min(i0, j)], grid[max(i0, j)]
            if not (a * b < 0):
                continue
            w = scipy.optimize.brentq(g, w0 * 1.05 ** min(i0, j), w0 * 1.05 ** max(i0, j), xtol=1e-10)
            if abs(g(w)) < 1e-4 * settling:  # a root, not a jump between oscillation lobes
                found = w
                break
        if found is not None:
            break
    if found is None:
        raise ValueError(
            f"overshoot = {overshoot}, settling = {settling} s (band {band}): "
            f"no PI pole placement on {plant} meets both"
        )
    z = zeta_for(found)
    kp, ki, p3 = _place(plant, z, found)
    os_, ts = _metrics(plant, kp, ki, horizon, band)
    poles = np.roots(_pi_loop(plant, kp, ki, None, 0)[1])
    d_os = d_ts = Td = math.nan
    d_poles = np.array([], complex)
    if T is not None:
        Td = float(T)
        d_poles = np.roots(_pi_loop(plant, kp, ki, Td, int(delay_ticks))[1]).astype(complex)
        if np.max(np.abs(d_poles)) < 1:
            d_os, d_ts = _metrics(plant, kp, ki, horizon, band, Td, int(delay_ticks))
        else:
            d_os = d_ts = math.inf
    return PIDesign(kp, ki, z, found, -p3, poles, os_, ts, float(band), Td, d_os, d_ts, d_poles, int(delay_ticks))


# ------------------------------------------------------------------------------------ the discrete PI
INCLINATION_U_MAX = math.radians(20.0)
"""Default PI output limit [rad]: a 20° correction about the tip, twice the largest error the loop should meet."""


def _bool_mask(mask: Any, n: int, device) -> torch.Tensor:
    if mask is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    if not (isinstance(mask, torch.Tensor) and mask.dtype == torch.bool and tuple(mask.shape) == (n,)):
        raise ValueError(f"mask = {mask!r}: expected a bool tensor of shape ({n},) (one entry per world)")
    return mask


def _per_world(v: Any, n: int, name: str, dtype, device) -> torch.Tensor:
    t = torch.as_tensor(v, dtype=dtype, device=device)
    if t.ndim == 0:
        t = t.expand(n)
    if tuple(t.shape) != (n,):
        raise ValueError(f"{name} has shape {tuple(t.shape)}: expected a scalar or ({n},)")
    return t.clone()


class InclinationPI:
    """Batched discrete PI at the outer-loop rate with output saturation and clamping anti-windup.

    ``I[k] = I[k-1] + Ki T e[k]`` (held while ``|Kp e + I|`` exceeds ``u_max`` and ``Ki e`` pushes further out),
    ``u[k] = clip(Kp e[k] + I[k], -u_max, u_max)``. State, gains and output live in preallocated ``(B,)``
    tensors updated in place (no host sync, no branch on values): a loop that owns the PI can capture
    :meth:`step` in a CUDA graph. Change gains in place (``pi.kp.copy_(...)``) to keep a captured graph valid.

    Args:
        kp, ki: Gains, scalars or ``(B,)`` (e.g. :func:`design_inclination_pi`'s; ``u`` and ``e`` in rad).
        n_worlds: ``B`` (taken from a gain tensor if omitted).
        dt: Period [s] (100 Hz outer loop).
        u_max: Output limit [rad], scalar or ``(B,)``.
        device, dtype: Of the state (default: a gain tensor's, else CPU float64).
    """

    def __init__(
        self,
        kp: Any,
        ki: Any,
        n_worlds: int | None = None,
        dt: float = 0.01,
        u_max: Any = INCLINATION_U_MAX,
        device=None,
        dtype=None,
    ) -> None:
        ref = next((v for v in (kp, ki) if isinstance(v, torch.Tensor)), None)
        if n_worlds is None:
            if ref is None or ref.ndim != 1:
                raise ValueError("n_worlds: required unless kp or ki is a (B,) tensor")
            n_worlds = ref.shape[0]
        if not (isinstance(n_worlds, int) and n_worlds >= 1):
            raise ValueError(f"n_worlds = {n_worlds!r}: expected an integer >= 1")
        self.dt = _pos("dt", dt)
        dtype = dtype or (ref.dtype if ref is not None and ref.is_floating_point() else torch.float64)
        device = device or (ref.device if ref is not None else "cpu")
        for n, v in (("kp", kp), ("ki", ki), ("u_max", u_max)):
            a = np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v, float)
            if not np.all(np.isfinite(a)) or (n == "u_max" and np.any(a <= 0)):
                raise ValueError(f"{n} = {v!r}: expected finite values{' > 0 rad' if n == 'u_max' else ''}")
        self.kp = _per_world(kp, n_worlds, "kp", dtype, device)
        self.ki = _per_world(ki, n_worlds, "ki", dtype, device)
        self.u_max = _per_world(u_max, n_worlds, "u_max", dtype, device)
        self.integral = torch.zeros(n_worlds, dtype=dtype, device=device)
        self.output = torch.zeros_like(self.integral)
        self.saturated = torch.zeros(n_worlds, dtype=torch.bool, device=device)

    @property
    def n_worlds(self) -> int:
        """``B``."""
        return self.integral.shape[0]

    def step(self, error: torch.Tensor) -> torch.Tensor:
        """One tick: ``error (B,)`` [rad] (e.g. :func:`inclination_error`) → correction ``u (B,)`` [rad].

        Returns the output buffer itself (overwritten by the next step: clone to keep).
        """
        if not isinstance(error, torch.Tensor):
            raise TypeError(f"error: expected a torch.Tensor (B,), got {type(error).__name__}")
        if tuple(error.shape) != (self.n_worlds,):
            raise ValueError(f"error has shape {tuple(error.shape)}: expected ({self.n_worlds},)")
        e = error.to(self.integral.dtype)
        cand = self.integral + self.ki * self.dt * e
        v = self.kp * e + cand
        hold = (v.abs() > self.u_max) & (v * self.ki * e > 0)
        self.integral.copy_(torch.where(hold, self.integral, cand))
        u = self.kp * e + self.integral
        self.saturated.copy_(u.abs() > self.u_max)
        self.output.copy_(torch.minimum(torch.maximum(u, -self.u_max), self.u_max))
        return self.output

    def reset(self, mask: torch.Tensor | None = None, integral: Any = 0.0) -> None:
        """Set the integral (and output) to ``integral`` (scalar or ``(B,)``) in the worlds of ``mask (B,)`` bool."""
        val = torch.as_tensor(integral, dtype=self.integral.dtype, device=self.integral.device).expand(self.n_worlds)
        mask = _bool_mask(mask, self.n_worlds, self.integral.device)
        self.integral.copy_(torch.where(mask, val, self.integral))
        self.output.copy_(torch.where(mask, torch.minimum(torch.maximum(val, -self.u_max), self.u_max), self.output))
        self.saturated.copy_(torch.where(mask, val.abs() > self.u_max, self.saturated))


# --------------------------------------------------------------------------------- Kalman upsampler
KNIFE_MEAS_STD = (0.76, 1.17, 2.36)
"""CNN noise (Δx mm, Δz mm, Δφ deg): the thesis's MAE 0.61 / 0.93 mm / 1.88° × √(π/2) (Gaussian std)."""
KNIFE_PROCESS_PSD = (7.7e3, 1.8e4, 7.4e4)
"""White-acceleration PSD q [unit²/s³]: ``q = ω_f⁴ σ² / (30 Hz)`` with ``ω_f = 2π·4 rad/s``, the natural frequency
of the continuous-time equivalent filter ``(q / (σ² T_cam))^¼``: twice the PI loop's, so it adds little lag."""


class KalmanUpsampler:
    """Constant-velocity ("white-noise linear velocity") Kalman filter per channel, batched over worlds.

    State ``[x, ẋ]`` per world and channel; ``F = [[1, T], [0, 1]]``, continuous white acceleration of PSD
    ``q``: ``Q = q [[T³/3, T²/2], [T²/2, T]]``; measurement ``z = x(k - d) + v`` with ``var v = σ²``, fused
    through ``H = [1, -d T]`` (module docstring). :meth:`step` predicts every outer tick and updates only the
    worlds of ``mask`` (where an estimate arrived), with ``torch.where`` and in-place writes into
    preallocated tensors (no host sync, graph-capturable). 2×2 algebra is written out per entry.

    Args:
        n_worlds: ``B``.
        dt: Outer-loop period ``T`` [s].
        meas_std: σ per channel, ``(C,)`` or ``(B, C)`` (default: the CNN's, :data:`KNIFE_MEAS_STD`).
        process_psd: ``q`` per channel, ``(C,)`` or ``(B, C)`` (default :data:`KNIFE_PROCESS_PSD`).
        init_vel_std: Prior velocity std after :meth:`reset` [unit/s] (default ``10 σ``).
        n_channels: ``C`` (3: Δx, Δz, Δφ).
        device, dtype: Of the state.
    """

    def __init__(
        self,
        n_worlds: int,
        dt: float = 0.01,
        meas_std: Any = KNIFE_MEAS_STD,
        process_psd: Any = KNIFE_PROCESS_PSD,
        init_vel_std: Any = None,
        n_channels: int = 3,
        device=None,
        dtype=torch.float64,
    ) -> None:
        if not (isinstance(n_worlds, int) and n_worlds >= 1):
            raise ValueError(f"n_worlds = {n_worlds!r}: expected an integer >= 1")
        if not (isinstance(n_channels, int) and n_channels >= 1):
            raise ValueError(f"n_channels = {n_channels!r}: expected an integer >= 1")
        self.dt = T = _pos("dt", dt)
        B, C = n_worlds, n_channels
        kw = {"dtype": dtype, "device": device}

        def field(v, name):
            a = np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v, float)
            if a.shape not in ((), (C,), (B, C)) or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"{name} = {v!r}: expected finite values > 0 of shape (), ({C},) or ({B}, {C})")
            return torch.as_tensor(np.broadcast_to(a, (B, C)).copy(), **kw)

        sigma = field(meas_std, "meas_std")
        q = field(process_psd, "process_psd")
        self.R = sigma**2
        self.Q = torch.stack([q * T**3 / 3, q * T**2 / 2, q * T], -1)  # (B, C, 3): q00, q01, q11
        self.P0_vel = field(10 * sigma if init_vel_std is None else init_vel_std, "init_vel_std") ** 2
        self.x = torch.zeros(B, C, 2, **kw)  # [x, ẋ]
        self.P = torch.zeros(B, C, 3, **kw)  # [p00, p01, p11]
        self.output = torch.zeros(B, C, **kw)
        self.reset()

    @property
    def n_worlds(self) -> int:
        """``B``."""
        return self.x.shape[0]

    def _mask(self, mask) -> torch.Tensor:
        return _bool_mask(mask, self.n_worlds, self.x.device)[:, None]

    def _z(self, z) -> torch.Tensor:
        if not isinstance(z, torch.Tensor):
            raise TypeError(f"z: expected a torch.Tensor {tuple(self.output.shape)}, got {type(z).__name__}")
        if tuple(z.shape) != tuple(self.output.shape):
            raise ValueError(f"z has shape {tuple(z.shape)}: expected {tuple(self.output.shape)} (worlds, channels)")
        return z.to(self.x.dtype)

    def reset(self, z0: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> None:
        """Restart the worlds of ``mask`` at ``z0 (B, C)`` at rest (``P = diag(σ², σ_v²)``), or uninformed.

        Without ``z0`` the position prior is ``10⁶ σ²`` around 0, so the first update takes the estimate.
        """
        m = self._mask(mask)
        pos = torch.zeros_like(self.output) if z0 is None else self._z(z0)
        p00 = self.R * (1.0 if z0 is not None else 1e6)
        new_x = torch.stack([pos, torch.zeros_like(pos)], -1)
        new_P = torch.stack([p00, torch.zeros_like(p00), self.P0_vel], -1)
        self.x.copy_(torch.where(m[..., None], new_x, self.x))
        self.P.copy_(torch.where(m[..., None], new_P, self.P))
        self.output.copy_(self.x[..., 0])

    def predict(self) -> None:
        """Propagate every world one tick."""
        T = self.dt
        p00, p01, p11 = self.P.unbind(-1)
        q00, q01, q11 = self.Q.unbind(-1)
        new = torch.stack([p00 + 2 * T * p01 + T * T * p11 + q00, p01 + T * p11 + q01, p11 + q11], -1)
        self.P.copy_(new)
        self.x[..., 0].add_(T * self.x[..., 1])

    def update(self, z: torch.Tensor, mask: torch.Tensor | None = None, delay: Any = None) -> None:
        """Fuse the estimate ``z (B, C)`` in the worlds of ``mask (B,)``; it describes the state ``delay`` ticks ago.

        Args:
            z: Estimates (ignored where ``mask`` is False).
            mask: Worlds with a new estimate (all if ``None``).
            delay: Age of the estimate in ticks, scalar or ``(B,)`` (fractional allowed; 0 if ``None``).
        """
        z, m = self._z(z), self._mask(mask)
        h: Any = 0.0  # -d T; a Python number stays one (no host-to-device copy inside a captured graph)
        if isinstance(delay, torch.Tensor):
            if tuple(delay.shape) not in ((), (self.n_worlds,)):
                raise ValueError(f"delay has shape {tuple(delay.shape)}: expected a scalar or ({self.n_worlds},)")
            h = -self.dt * delay.to(self.x.dtype)
            h = h[:, None] if h.ndim == 1 else h
        elif delay is not None:
            if isinstance(delay, bool) or not isinstance(delay, int | float) or not delay >= 0:
                raise ValueError(f"delay = {delay!r}: expected ticks >= 0 (a number or a ({self.n_worlds},) tensor)")
            h = -self.dt * float(delay)
        p00, p01, p11 = self.P.unbind(-1)
        g0, g1 = p00 + h * p01, p01 + h * p11  # P Hᵀ
        s = g0 + h * g1 + self.R
        k0, k1 = g0 / s, g1 / s
        innov = z - (self.x[..., 0] + h * self.x[..., 1])
        new_x = self.x + torch.stack([k0, k1], -1) * innov[..., None]
        new_P = torch.stack([p00 - k0 * g0, p01 - k0 * g1, p11 - k1 * g1], -1)
        self.x.copy_(torch.where(m[..., None], new_x, self.x))
        self.P.copy_(torch.where(m[..., None], new_P, self.P))

    def step(self, z: torch.Tensor, mask: torch.Tensor, delay: Any = None) -> torch.Tensor:
        """One outer tick: predict, update where ``mask``; returns the position estimate ``(B, C)`` (own buffer)."""
        self.predict()
        self.update(z, mask, delay)
        self.output.copy_(self.x[..., 0])
        return self.output


# ----------------------------------------------------------------------------------- identification
class SecondOrderFit(NamedTuple):
    """Result of :func:`identify_second_order`: gain, ω_n [rad/s], ζ, dead time [s], fit RMS, the plant."""

    gain: float
    omega_n: float
    zeta: float
    dead_time: float
    rms: float
    plant: SecondOrderPlant


def _sim_unit(t: np.ndarray, u: np.ndarray, w: float, z: float, td: float) -> np.ndarray:
    dt = t[1] - t[0]
    us = u if td == 0 else np.interp(t - td, t, u, left=0.0)  # at rest (u = 0) before t[0]
    return scipy.signal.lfilter(*_zoh2(w, z, dt), us)


def identify_second_order(t: Any, u: Any, y: Any, dead_time: bool = False, max_dead_time: float | None = None):
    """Fit ``K e^{-T_d s} / (a2 s² + a1 s + 1)`` to a response (least squares on the simulated response).

    ``u`` and ``y`` are deviations from a rest point at ``t[0]``; the model is simulated exactly for a
    piecewise-constant input (ZOH), shifted by ``T_d`` with linear interpolation. ``K`` is solved in closed
    form for each ``(ω_n, ζ, T_d)`` (variable projection); those start from the best of a log grid and are
    refined by ``scipy.optimize.least_squares``. Works for steps and chirps.

    Args:
        t: Uniform sample times ``(N,)``, ``N >= 10``.
        u: Input ``(N,)`` (e.g. the commanded inclination correction).
        y: Output ``(N,)`` (the measured inclination).
        dead_time: Fit a dead time too.
        max_dead_time: Its upper bound [s] (default a quarter of the record).

    Returns:
        :class:`SecondOrderFit`.
    """
    t, u, y = (np.asarray(a, float) for a in (t, u, y))
    if t.ndim != 1 or t.size < 10 or u.shape != t.shape or y.shape != t.shape:
        raise ValueError(f"t {t.shape}, u {u.shape}, y {y.shape}: expected three (N,) arrays with N >= 10")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("t, u, y: expected finite values")
    dt = np.diff(t)
    if not (dt[0] > 0 and np.allclose(dt, dt[0], rtol=1e-6, atol=0)):
        raise ValueError(f"t: expected uniform, increasing samples (steps {dt.min()} .. {dt.max()} s)")
    if not np.any(u != 0):
        raise ValueError("u: expected a nonzero input (deviation from rest)")
    span, dt = t[-1] - t[0], dt[0]
    tdmax = span / 4 if max_dead_time is None else _pos("max_dead_time", max_dead_time)
    lo, hi = math.log(2 * math.pi / (20 * span)), math.log(0.8 * math.pi / dt)

    n = 3 if dead_time else 2

    def parts(p):
        y1 = _sim_unit(t, u, math.exp(p[0]), math.exp(p[1]), p[2] if dead_time else 0.0)
        den = float(y1 @ y1)
        k = float(y1 @ y) / den if den > 0 else 0.0
        return k, k * y1 - y

    def res(p):
        return parts(p)[1]

    tds = np.linspace(0, tdmax, 6) if dead_time else [0.0]
    zetas = (0.15, 0.35, 0.6, 0.9, 1.4, 3.0)
    grid = [(lw, math.log(z), td) for lw in np.linspace(lo, hi, 28) for z in zetas for td in tds]
    costs = [float(np.sum(res(p) ** 2)) for p in grid]
    lb, ub = np.array([lo, math.log(0.02), 0.0])[:n], np.array([hi, math.log(50.0), tdmax])[:n]
    best = None
    for i in np.argsort(costs)[:3]:
        p0 = np.clip(np.array(grid[i][:n]), lb, ub)
        sol = scipy.optimize.least_squares(res, p0, bounds=(lb, ub), x_scale=[1.0, 1.0, max(dt, tdmax / 10)][:n],
                                           xtol=1e-12, ftol=1e-12, gtol=1e-12)  # fmt: skip
        if best is None or sol.cost < best.cost:
            best = sol
    w, z, td = math.exp(best.x[0]), math.exp(best.x[1]), float(best.x[2]) if dead_time else 0.0
    k, r = parts(best.x)
    plant = SecondOrderPlant.from_omega_zeta(k, w, z)
    return SecondOrderFit(k, w, z, td, float(np.sqrt(np.mean(r**2))), plant)
