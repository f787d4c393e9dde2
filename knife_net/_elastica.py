"""Large-deflection reference for the clamped knife: the planar elastica of an inextensible cantilever.

Independent of the MuJoCo chain: the exact Euler–Bernoulli elastica (no shear, no axial strain) solved as a
boundary-value problem with ``scipy.integrate.solve_bvp``. Arc length ``s`` in ``[0, L]``, tangent angle
``θ(s)`` measured from ``x_M`` toward ``z_M`` (mount frame of the spec). A *dead* tip force ``(Fx, Fz)`` (fixed
direction) and a tip moment ``M0`` (positive toward increasing ``θ``) give the bending moment

    EI θ'(s) = M0 + Fz (x_tip − x(s)) − Fx (z_tip − z(s)),

so ``EI θ'' = −Fz cos θ + Fx sin θ`` with ``θ(0) = 0`` (clamp) and ``EI θ'(L) = M0`` (free tip). In units of
``L`` the problem depends only on ``α = F L² / EI`` (force) and ``μ = M0 L / EI`` (moment). Large loads are
reached by continuation from the linear solution so the solver stays on the stable (unbuckled) branch.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.integrate import solve_bvp

__all__ = ["ElasticaResult", "elastica_tip", "linear_tip"]


@dataclasses.dataclass(frozen=True)
class ElasticaResult:
    """Solution of one load case.

    Attributes:
        dx_mm: axial shortening ``L − x_tip`` in mm.
        dz_mm: tip deflection ``z_tip`` in mm.
        dphi_deg: tip tangent angle in degrees.
        s_mm: ``(n,)`` arc-length samples in mm.
        x_mm: ``(n,)`` centreline x in the mount frame, mm.
        z_mm: ``(n,)`` centreline z in the mount frame, mm.
        theta_rad: ``(n,)`` tangent angle along the blade.
    """

    dx_mm: float
    dz_mm: float
    dphi_deg: float
    s_mm: np.ndarray
    x_mm: np.ndarray
    z_mm: np.ndarray
    theta_rad: np.ndarray


def _solve_nd(ax: float, az: float, mu: float, guess: np.ndarray | None, mesh: np.ndarray):
    """Non-dimensional elastica; state y = [θ, θ', x, z] over s in [0, 1]."""

    def rhs(_s, y):
        th, k = y[0], y[1]
        return np.vstack([k, -az * np.cos(th) + ax * np.sin(th), np.cos(th), np.sin(th)])

    def bc(y0, y1):
        return np.array([y0[0], y1[1] - mu, y0[2], y0[3]])

    if guess is None:
        # Linear beam under tip force az and moment mu: θ = az (s − s²/2) + mu s.
        th = az * (mesh - mesh**2 / 2) + mu * mesh
        k = az * (1 - mesh) + mu
        guess = np.vstack([th, k, mesh, az * (mesh**2 / 2 - mesh**3 / 6) + mu * mesh**2 / 2])
    sol = solve_bvp(rhs, bc, mesh, guess, tol=1e-9, max_nodes=20000)
    if not sol.success:
        raise RuntimeError(f"elastica solve failed (alpha_x={ax:.3g}, alpha_z={az:.3g}, mu={mu:.3g}): {sol.message}")
    return sol


def elastica_tip(
    length_mm: float,
    ei_nm2: float,
    force_n: tuple[float, float] = (0.0, 0.0),
    moment_nm: float = 0.0,
    n_points: int = 201,
    n_continuation: int | None = None,
) -> ElasticaResult:
    """Tip displacement, tip angle and shape of a clamped elastica under a dead tip force and tip moment.

    Args:
        length_mm: free length ``L`` in mm (> 0).
        ei_nm2: bending stiffness ``E·I`` in N·m² (> 0).
        force_n: ``(Fx, Fz)`` tip force in N in the mount frame (dead load, fixed direction).
        moment_nm: tip moment in N·m about ``−y_M`` (positive bends toward ``+z_M``).
        n_points: samples of the returned shape.
        n_continuation: load steps of the continuation (default: from the load size).

    Returns:
        :class:`ElasticaResult` with ``dx_mm = L − x_tip``, ``dz_mm = z_tip``, ``dphi_deg = θ(L)``.

    Raises:
        ValueError: non-positive length/stiffness or non-finite loads.
    """
    if not (math.isfinite(length_mm) and length_mm > 0):
        raise ValueError(f"length_mm must be > 0, got {length_mm!r}")
    if not (math.isfinite(ei_nm2) and ei_nm2 > 0):
        raise ValueError(f"ei_nm2 must be > 0, got {ei_nm2!r}")
    fx, fz = (float(v) for v in force_n)
    if not all(math.isfinite(v) for v in (fx, fz, moment_nm)):
        raise ValueError(f"loads must be finite, got force_n={force_n!r}, moment_nm={moment_nm!r}")
    L = length_mm * 1e-3
    ax, az, mu = fx * L**2 / ei_nm2, fz * L**2 / ei_nm2, moment_nm * L / ei_nm2
    size = math.hypot(ax, az) + abs(mu)
    steps = n_continuation or max(1, int(math.ceil(size / 0.25)))
    mesh = np.linspace(0.0, 1.0, 101)
    sol = None
    for i in range(1, steps + 1):
        f = i / steps
        guess = None if sol is None else sol.sol(mesh)
        sol = _solve_nd(ax * f, az * f, mu * f, guess, mesh)
    s = np.linspace(0.0, 1.0, n_points)
    th, _k, x, z = sol.sol(s)
    return ElasticaResult(
        dx_mm=float((1.0 - x[-1]) * length_mm),
        dz_mm=float(z[-1] * length_mm),
        dphi_deg=float(np.degrees(th[-1])),
        s_mm=s * length_mm,
        x_mm=x * length_mm,
        z_mm=z * length_mm,
        theta_rad=th,
    )


def linear_tip(length_mm: float, ei_nm2: float, force_z_n: float = 0.0, moment_nm: float = 0.0) -> tuple[float, float]:
    """Small-deflection tip ``(dz_mm, dphi_deg)`` of a cantilever: ``F L³/3EI + M L²/2EI``, ``F L²/2EI + M L/EI``."""
    L = length_mm * 1e-3
    dz = force_z_n * L**3 / (3 * ei_nm2) + moment_nm * L**2 / (2 * ei_nm2)
    phi = force_z_n * L**2 / (2 * ei_nm2) + moment_nm * L / ei_nm2
    return dz * 1e3, math.degrees(phi)
