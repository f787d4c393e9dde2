"""Tool-weight compensation of the wrist F/T reading (THESIS_MAP §6.1.1.2, Eq 6.1).

The weight of a ~3 kg tool distributes over the six sensor channels with the tool orientation; per
channel it is modelled as ``F_0(α, β) = Φ0 + Φ1 sin(Φ2 α + Φ3) cos(Φ4 β + Φ5)`` (α roll, β pitch of the
sensor frame), fitted by least squares on samples taken out of contact, and subtracted at run time.

Eq 6.1 is not unique: ``(Φ1, Φ3) → (-Φ1, Φ3 + π)``, ``(Φ2, Φ3) → (-Φ2, π - Φ3)``, ``(Φ4, Φ5) → (-Φ4, -Φ5)``
and ``(Φ1, Φ5) → (-Φ1, Φ5 + π)`` give the same function; :func:`canonical_phi` picks one representative
(``Φ2, Φ4 >= 0``, ``Φ1 >= 0``, ``Φ5`` in ``(-π/2, π/2]``, ``Φ3`` in ``(-π, π]``).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import scipy.optimize

__all__ = [
    "ToolWeightCompensator",
    "ToolWeightModel",
    "canonical_phi",
    "fit_tool_weight",
    "gravity_wrench",
    "roll_pitch_from_matrix",
    "tool_weight_model",
]

log = logging.getLogger(__name__)

WRENCH_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")


def tool_weight_model(phi: Any, roll: Any, pitch: Any) -> np.ndarray:
    """Eq 6.1 evaluated for parameters ``phi (..., 6)`` at angles broadcast against ``phi[..., 0]``."""
    phi = np.asarray(phi, float)
    if phi.shape[-1:] != (6,):
        raise ValueError(f"phi has shape {phi.shape}: expected (..., 6) = [Φ0 .. Φ5]")
    a, b = np.asarray(roll, float), np.asarray(pitch, float)
    return phi[..., 0] + phi[..., 1] * np.sin(phi[..., 2] * a + phi[..., 3]) * np.cos(phi[..., 4] * b + phi[..., 5])


def _wrap(x: np.ndarray) -> np.ndarray:
    """Wrap angles to ``(-π, π]``."""
    return np.pi - np.mod(np.pi - x, 2 * np.pi)


def canonical_phi(phi: Any) -> np.ndarray:
    """The canonical representative of Eq 6.1 parameters ``(..., 6)`` (see the module docstring)."""
    p = np.array(phi, float, copy=True)
    if p.shape[-1:] != (6,):
        raise ValueError(f"phi has shape {p.shape}: expected (..., 6)")
    neg2 = p[..., 2] < 0  # sin(-w a + f) = sin(w a + π - f)
    p[..., 2] = np.abs(p[..., 2])
    p[..., 3] = np.where(neg2, np.pi - p[..., 3], p[..., 3])
    neg4 = p[..., 4] < 0  # cos(-w b + f) = cos(w b - f)
    p[..., 4] = np.abs(p[..., 4])
    p[..., 5] = np.where(neg4, -p[..., 5], p[..., 5])
    p5 = _wrap(p[..., 5])
    flip5 = (p5 <= -np.pi / 2) | (p5 > np.pi / 2)  # cos(x + π) = -cos(x)
    p[..., 5] = np.where(flip5, _wrap(p5 + np.pi), p5)
    p[..., 1] = np.where(flip5, -p[..., 1], p[..., 1])
    neg1 = p[..., 1] < 0  # -sin(x) = sin(x + π)
    p[..., 1] = np.abs(p[..., 1])
    p[..., 3] = _wrap(np.where(neg1, p[..., 3] + np.pi, p[..., 3]))
    return p


def roll_pitch_from_matrix(R: Any) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (URDF ``R = Rz(yaw) Ry(pitch) Rx(roll)``) of base→sensor rotations ``(..., 3, 3)``."""
    R = np.asarray(R, float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R has shape {R.shape}: expected (..., 3, 3)")
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return roll, pitch


def gravity_wrench(mass: float, com: Any, roll: Any, pitch: Any, g: float = 9.81, bias: Any = None) -> np.ndarray:
    """Physical tool-weight wrench in the sensor frame, ``(..., 6)`` = ``[F; com × F] + bias``.

    Gravity ``[0, 0, -m g]`` in the base is ``Rx(α)ᵀ Ry(β)ᵀ [0, 0, -m g]`` in the sensor frame (yaw drops
    out). Useful to generate calibration data and to check that Eq 6.1 spans the physics per channel.
    """
    if not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"mass = {mass!r}: expected a finite number > 0 kg")
    com = np.asarray(com, float)
    if com.shape != (3,):
        raise ValueError(f"com has shape {com.shape}: expected (3,) metres in the sensor frame")
    a, b = np.broadcast_arrays(np.asarray(roll, float), np.asarray(pitch, float))
    W = mass * g
    F = np.stack([W * np.sin(b), -W * np.cos(b) * np.sin(a), -W * np.cos(b) * np.cos(a)], -1)
    out = np.concatenate([F, np.cross(com, F)], -1)
    return out if bias is None else out + np.asarray(bias, float)


@dataclasses.dataclass(frozen=True)
class ToolWeightModel:
    """Fitted Eq 6.1 per channel.

    Attributes:
        phi: Parameters ``(C, 6)`` (canonical).
        channels: Channel names (``C`` of them).
        rms: Residual RMS per channel on the fit data ``(C,)``.
        raw_rms: RMS of the raw fit data about zero per channel ``(C,)`` (what an uncompensated sensor reads).
    """

    phi: np.ndarray
    channels: tuple[str, ...]
    rms: np.ndarray
    raw_rms: np.ndarray

    def __call__(self, roll: Any, pitch: Any) -> np.ndarray:
        """Predicted offset ``(..., C)`` for angles ``(...)``."""
        a = np.asarray(roll, float)[..., None]
        b = np.asarray(pitch, float)[..., None]
        return tool_weight_model(self.phi, a, b)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {
            "channels": list(self.channels),
            "phi": self.phi.tolist(),
            "rms": self.rms.tolist(),
            "raw_rms": self.raw_rms.tolist(),
        }


def _fit_channel(a: np.ndarray, b: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Fit Eq 6.1 to one channel.

    Four starts: both angle frequencies 1 (the physical value), or one of them 0. A zero frequency is the
    degenerate case of a channel that depends on one angle only (e.g. ``F_x = m g sin β``); that start
    keeps it fixed (``Φ2 = 0, Φ3 = π/2`` or ``Φ4 = Φ5 = 0``) instead of letting ``Φ1 → ∞`` along the flat
    valley of Eq 6.1. Each start is initialised by linear least squares on the product basis and a rank-1
    split of its 2×2 coefficient block, then refined by Levenberg–Marquardt; the start with the lowest
    Akaike criterion ``N ln(RSS/N) + 2k`` wins (so a reduced start wins unless the extra parameters pay).
    """
    best, best_cost, best_aic = None, np.inf, np.inf
    scale = max(float(np.std(y)), 1e-12)
    for w2 in (1.0, 0.0):
        for w4 in (1.0, 0.0):
            sa, ca, sb, cb = np.sin(w2 * a), np.cos(w2 * a), np.sin(w4 * b), np.cos(w4 * b)
            X = np.stack([np.ones_like(a), sa * cb, sa * sb, ca * cb, ca * sb], 1)
            coef = np.linalg.lstsq(X, y, rcond=None)[0]
            M = np.array([[coef[1], coef[2]], [coef[3], coef[4]]])  # rows (sin, cos)α, cols (cos, sin)β
            U, S, Vt = np.linalg.svd(M)
            x0 = np.array([coef[0], S[0], w2, np.arctan2(U[1, 0], U[0, 0]), w4, np.arctan2(-Vt[0, 1], Vt[0, 0])])
            free = np.ones(6, bool)
            if w2 == 0.0:
                x0[2], x0[3] = 0.0, np.pi / 2
                free[2:4] = False
            if w4 == 0.0:
                x0[4], x0[5] = 0.0, 0.0
                free[4:6] = False

            def res(q: np.ndarray, x0: np.ndarray = x0, free: np.ndarray = free) -> np.ndarray:
                p = x0.copy()
                p[free] = q
                return (tool_weight_model(p, a, b) - y) / scale

            r = scipy.optimize.least_squares(res, x0[free], method="lm", xtol=1e-12, ftol=1e-12, max_nfev=300)
            cost = float(np.sum(r.fun**2))
            aic = y.size * np.log(max(cost, 1e-300) / y.size) + 2 * int(free.sum())
            if aic < best_aic:
                best, best_cost, best_aic = x0.copy(), cost, aic
                best[free] = r.x
    return canonical_phi(best), float(np.sqrt(best_cost / y.size) * scale)


def fit_tool_weight(roll: Any, pitch: Any, wrench: Any, channels: tuple[str, ...] | None = None) -> ToolWeightModel:
    """Least-squares fit of Eq 6.1 per channel from out-of-contact samples.

    Args:
        roll: Roll angles ``(N,)`` [rad] of the sensor frame.
        pitch: Pitch angles ``(N,)`` [rad].
        wrench: Readings ``(N,)`` or ``(N, C)`` (e.g. C = 6 for ``[Fx, Fy, Fz, Tx, Ty, Tz]``).
        channels: Channel names (default ``Fx..Tz`` for 6 channels, ``ch0..`` otherwise).

    Returns:
        :class:`ToolWeightModel`.
    """
    a, b = np.asarray(roll, float), np.asarray(pitch, float)
    W = np.asarray(wrench, float)
    if W.ndim == 1:
        W = W[:, None]
    if a.ndim != 1 or a.shape != b.shape or W.ndim != 2 or W.shape[0] != a.size:
        raise ValueError(f"roll {a.shape}, pitch {b.shape}, wrench {np.shape(wrench)}: expected (N,), (N,), (N[, C])")
    if a.size < 12:
        raise ValueError(f"roll has {a.size} samples: expected at least 12 (6 parameters per channel)")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(W))):
        raise ValueError("roll, pitch, wrench: expected finite samples")
    C = W.shape[1]
    if channels is None:
        channels = WRENCH_CHANNELS if C == 6 else tuple(f"ch{i}" for i in range(C))
    if len(channels) != C:
        raise ValueError(f"channels has {len(channels)} names: expected {C}")
    phis, rms = [], []
    for c in range(C):
        p, r = _fit_channel(a, b, W[:, c])
        phis.append(p)
        rms.append(r)
    model = ToolWeightModel(np.array(phis), tuple(channels), np.array(rms), np.sqrt(np.mean(W**2, 0)))
    log.info("tool-weight fit: residual RMS %s (raw %s)", np.round(model.rms, 3), np.round(model.raw_rms, 3))
    return model


class ToolWeightCompensator:
    """Streaming compensation: subtract the fitted tool weight from each new reading.

    Args:
        model: The fitted :class:`ToolWeightModel`.
        lowpass: Optional filter with a ``step(x)`` method (e.g. :class:`~controllers.ButterworthLowpass`)
            applied to the raw reading before compensation.
    """

    def __init__(self, model: ToolWeightModel, lowpass: Any = None) -> None:
        self.model = model
        self.lowpass = lowpass

    def __call__(self, wrench: Any, roll: Any, pitch: Any) -> np.ndarray:
        """Compensated reading ``(..., C)`` from raw ``wrench (..., C)`` and angles ``(...)``."""
        w = np.asarray(wrench, float)
        if w.shape[-1:] != (self.model.phi.shape[0],):
            raise ValueError(f"wrench has shape {w.shape}: expected (..., {self.model.phi.shape[0]})")
        if self.lowpass is not None:
            w = np.asarray(self.lowpass.step(w), float)
        return w - self.model(roll, pitch)

    def from_rotation(self, wrench: Any, R_base_sensor: Any) -> np.ndarray:
        """As :meth:`__call__`, with the angles taken from base→sensor rotations ``(..., 3, 3)``."""
        roll, pitch = roll_pitch_from_matrix(R_base_sensor)
        return self(wrench, roll, pitch)
