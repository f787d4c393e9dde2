"""Action ↔ impedance parameters (log10 scale) ↔ per-world gains of the one ComplianceController.

The action is ``(B, 5)`` in ``[-1, 1]``: ``[stiffness, damping_ratio, mass, kp, kd]`` of the normal (tool z,
force-controlled) axis, each mapped linearly onto ``[lo, hi]`` of its ``log10`` (:class:`ImpedanceBounds`).
The lateral and rotational axes keep the fixed impedance of :class:`LateralConfig`.
"""

from __future__ import annotations

import math

import torch

from ._config import PARAM_NAMES, ImpedanceBounds, LateralConfig

__all__ = ["ImpedanceSpace", "apply_gains"]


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
