"""Action ↔ impedance parameters (log10 scale) ↔ per-world gains of the one ComplianceController.

The action is ``(B, 5)`` in ``[-1, 1]``: ``[stiffness, damping_ratio, mass, kp, kd]`` of the normal (tool z,
force-controlled) axis, each mapped linearly onto ``[lo, hi]`` of its ``log10`` (:class:`ImpedanceBounds`).
The lateral and rotational axes keep the fixed impedance of :class:`LateralConfig`.

**Identifiable parameters.** With force substitution the spring along ``F_d`` is removed, so along the normal
the controller computes ``m ẍ = k_p (F_d − F_s − b ẋ) + k_d Δ(·)/T``: the loop depends on three numbers only,
:data:`IDENTIFIABLE_NAMES` — the damping ``b = 2 ζ sqrt(K_r m)`` (N·s/m), the effective mass ``M = m / k_p``
(kg) and the derivative time ``T_d = k_d / k_p`` (s). :func:`identifiable_params` maps the five onto them,
:func:`from_identifiable` back (one representative of each class: ``k_p = 1`` and ``ζ = 1`` where the bounds
allow, the virtual mass at least ``min_mass``; the tuner searches this space).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ._config import PARAM_NAMES, ImpedanceBounds, LateralConfig

__all__ = ["IDENTIFIABLE_NAMES", "ImpedanceSpace", "apply_gains", "from_identifiable", "identifiable_params"]

IDENTIFIABLE_NAMES = ("damping", "eff_mass", "deriv_time")
"""``log10`` of ``b`` (N·s/m), ``M = m / k_p`` (kg), ``T_d = k_d / k_p`` (s): what the normal loop depends on."""

_LOG2 = math.log10(2.0)


class ImpedanceSpace:
    """Linear maps between actions in ``[-1, 1]`` and ``log10`` parameters within the bounds.

    Args:
        bounds: ``log10`` ranges per parameter.
        device: torch device of the tensors.
        dtype: torch dtype of the tensors.
    """

    names = PARAM_NAMES

    def __init__(self, bounds: ImpedanceBounds, device: torch.device | str = "cpu", dtype=torch.float64):
        self.bounds = bounds
        lo = [getattr(bounds, n)[0] for n in PARAM_NAMES]
        hi = [getattr(bounds, n)[1] for n in PARAM_NAMES]
        self.lo = torch.tensor(lo, dtype=dtype, device=device)
        self.hi = torch.tensor(hi, dtype=dtype, device=device)

    @property
    def dim(self) -> int:
        """Number of parameters (the action dimension)."""
        return len(PARAM_NAMES)

    def to_log(self, action: torch.Tensor) -> torch.Tensor:
        """``log10`` parameters ``(B, 5)`` of actions ``(B, 5)`` (already within ``[-1, 1]``)."""
        return self.lo + 0.5 * (action + 1.0) * (self.hi - self.lo)

    def to_action(self, log_params: torch.Tensor) -> torch.Tensor:
        """Actions of ``log10`` parameters (inverse of :meth:`to_log`; a zero-width range maps to 0)."""
        span = self.hi - self.lo
        safe = torch.where(span > 0, span, torch.ones_like(span))
        return torch.where(span > 0, 2.0 * (log_params - self.lo) / safe - 1.0, torch.zeros_like(log_params))

    def check_log(self, log_params, name: str = "log_params") -> torch.Tensor:
        """Validate ``(B, 5)`` ``log10`` parameters (finite, within the bounds); returns them as a tensor.

        Raises:
            ValueError: wrong shape, non-finite, or outside the bounds (naming the parameter and range).
        """
        t = torch.as_tensor(log_params, dtype=self.lo.dtype, device=self.lo.device)
        if t.ndim != 2 or t.shape[1] != self.dim:
            raise ValueError(f"{name} has shape {tuple(t.shape)}: expected (B, {self.dim}) for {PARAM_NAMES}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite log10 values, got {t.tolist()}")
        tol = 1e-9
        for j, n in enumerate(PARAM_NAMES):
            lo, hi = float(self.lo[j]), float(self.hi[j])
            if bool(((t[:, j] < lo - tol) | (t[:, j] > hi + tol)).any()):
                raise ValueError(f"{name}[:, {j}] ({n}) must lie in log10 range [{lo}, {hi}], got {t[:, j].tolist()}")
        return t

    def physical(self, log_params: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{name: 10**log_params[:, j]}``: stiffness (N/m), damping ratio, mass (kg), kp, kd (s)."""
        p = torch.pow(10.0, log_params)
        return {n: p[:, j] for j, n in enumerate(PARAM_NAMES)}


def damping_of(stiffness: torch.Tensor, zeta: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """``b = 2 ζ sqrt(K m)`` (the PT2 design of Eq 3.34)."""
    return 2.0 * zeta * torch.sqrt(stiffness * mass)


def apply_gains(ctrl, phys: dict[str, torch.Tensor], lateral: LateralConfig) -> None:
    """Write per-world gains into the controller's gain tensors in place (no host sync, graph-capturable).

    The values come from :class:`ImpedanceSpace` (finite, within the bounds), so the controller's own
    ``set_gains`` validation (which synchronizes with the host and restarts the PD derivative) is not needed:
    switching gains every cycle in ``variable`` mode keeps the PD derivative running.

    Args:
        ctrl: The :class:`~controllers.ComplianceController`.
        phys: Physical parameters ``(B,)`` each, from :meth:`ImpedanceSpace.physical`.
        lateral: The fixed impedance of the other axes.
    """
    K, z, m = phys["stiffness"], phys["damping_ratio"], phys["mass"]
    b_lat = 2.0 * lateral.damping_ratio * math.sqrt(lateral.stiffness * lateral.mass)
    st, dm, kp, kd = ctrl.stiffness, ctrl.damping, ctrl.kp, ctrl.kd
    st[:, :2] = lateral.stiffness
    st[:, 2] = K
    st[:, 3:] = lateral.rot_stiffness
    dm[:, :2] = b_lat
    dm[:, 2] = damping_of(K, z, m)
    dm[:, 3:] = lateral.rot_damping
    kp[:, :2] = (m / lateral.mass)[:, None]
    kp[:, 2] = phys["kp"]
    kp[:, 3:] = 1.0
    kd[:, :2] = 0.0
    kd[:, 2] = phys["kd"]
    kd[:, 3:] = 0.0
    ctrl.mass.copy_(m)


def identifiable_params(log_params) -> np.ndarray:
    """``log10 [b, M, T_d]`` ``(N, 3)`` of ``log10`` parameters ``(N, 5)`` (:data:`PARAM_NAMES` order)."""
    lp = np.atleast_2d(np.asarray(log_params, float))
    if lp.ndim != 2 or lp.shape[1] != len(PARAM_NAMES):
        raise ValueError(f"log_params has shape {lp.shape}: expected (N, {len(PARAM_NAMES)}) for {PARAM_NAMES}")
    lk, lz, lm, lkp, lkd = lp.T
    return np.stack([_LOG2 + lz + 0.5 * (lk + lm), lm - lkp, lkd - lkp], -1)


def from_identifiable(ident, bounds: ImpedanceBounds, min_mass: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One set of the five ``log10`` parameters per identifiable set ``log10 [b, M, T_d]`` ``(N, 3)``.

    The representative: virtual mass ``m = M`` with ``k_p = 1`` where ``m`` may be that, else ``m`` at its nearest
    bound (``max(min_mass, 10**bounds.mass[0])`` … ``10**bounds.mass[1]``) and ``k_p = m / M``; ``k_d = T_d k_p``;
    ``ζ = 1`` and ``K_r = b² / (4 m)`` where ``K_r`` is within its bounds, else ``K_r`` at the bound and ``ζ`` from
    ``b``. Values beyond what the bounds can represent are clipped.

    Args:
        ident: ``(N, 3)`` finite ``log10 [b, M, T_d]``.
        bounds: The env's parameter bounds.
        min_mass: Smallest virtual mass (kg), well above the virtual model's parasitic link masses.

    Returns:
        ``(log_params (N, 5), exact (N,))``; ``exact`` is False where clipping changed ``b``, ``M`` or ``T_d``
        (``T_d`` is only compared above ``10**bounds.kd[0]``, the floor that stands for "no derivative").

    Raises:
        ValueError: bad shape or non-finite values, or ``min_mass`` not a number > 0.
    """
    x = np.atleast_2d(np.asarray(ident, float))
    if x.ndim != 2 or x.shape[1] != 3 or not np.all(np.isfinite(x)):
        raise ValueError(f"ident = {ident!r}: expected (N, 3) finite log10 values of {IDENTIFIABLE_NAMES}")
    if not (isinstance(min_mass, int | float) and math.isfinite(min_mass) and min_mass > 0):
        raise ValueError(f"min_mass = {min_mass!r}: expected a virtual mass > 0 kg")
    lb, lM, lT = x.T
    m_lo = max(math.log10(min_mass), bounds.mass[0])
    lm = np.clip(lM, m_lo, bounds.mass[1])
    lkp = np.clip(lm - lM, *bounds.kp)
    lkd = np.clip(lT + lkp, *bounds.kd)
    lk = np.clip(2.0 * (lb - _LOG2) - lm, *bounds.stiffness)
    lz = np.clip(lb - _LOG2 - 0.5 * (lk + lm), *bounds.damping_ratio)
    lk = np.clip(2.0 * (lb - _LOG2 - lz) - lm, *bounds.stiffness)
    lp = np.stack([lk, lz, lm, lkp, lkd], -1)
    back = identifiable_params(lp)
    ok_T = np.where(lT + lkp > bounds.kd[0] + 1e-9, np.abs(back[:, 2] - lT) < 1e-9, back[:, 2] <= lT + 1e-9)
    exact = (np.abs(back[:, :2] - x[:, :2]) < 1e-9).all(-1) & ok_T
    return lp, exact
