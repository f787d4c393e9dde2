"""Knife–surface contact: the blade's load and shape from where the surface is under its tip, batched.

The blade is the clamped elastica of :mod:`knife_net._elastica` (inextensible, quasi-static: its first bending mode,
≈ 40 Hz for the nominal knife, is above the inclination loop's bandwidth). In the plane of the blade a surface line
``{p : n·p = h(s)}`` (normal ``n`` toward the robot, height ``h`` over the path coordinate ``s``) touches the tip.
The surface pushes the tip along ``n`` with ``N ≥ 0``, and kinetic friction ``μ N`` acts along the path direction
``+t`` (the knife is dragged tip-trailing along ``−t``), so the tip force in the mount frame is
``N √(1+μ²) (−sin β, cos β)`` with ``β = θ − atan μ``, ``θ`` the mount inclination (the angle between the
blade axis ``x_M`` and the surface). In units of ``L`` the tip depends only on ``α = F L² / EI`` and ``β``.

:class:`ContactTable` tabulates, for a friction coefficient, the elastica tip over a grid of inclinations ``θ`` and
loads ``α`` — solved in closed form up to one quadrature (:func:`elastica_quad`) — with the tip's height over
the mount along ``n``, which rises monotonically with ``α``; :meth:`ContactTable.solve` inverts it: from the
mount's height over the surface under the tip it returns ``α``, the shape ``(Δx, Δz, Δφ)`` and the force, for
every world at once, with no host synchronization. ``tests/test_knife_contact.py`` checks it against
``scipy.integrate.solve_bvp`` (the elastica of :mod:`knife_net._elastica`).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch

__all__ = ["ContactState", "ContactTable", "elastica_quad"]


def elastica_quad(
    alpha: torch.Tensor, beta: torch.Tensor, nodes: int = 48
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Tips of clamped elasticas under dead tip forces, batched: ``(dx/L, dz/L, φ rad)`` for ``α, β`` (same shape).

    With ``ψ = θ − β`` the elastica is ``ψ'' = −α cos ψ``; its first integral with a free tip (``θ'(1) = 0``,
    ``θ(1) = φ``) is ``θ'² = 2α (sin(φ−β) − sin(θ−β))``, so the arc length, ``x`` and ``z`` are integrals over ``θ``
    from 0 to ``φ`` of ``(1, cos θ, sin θ) / θ'``. The substitution ``θ = φ (1 − v²)`` removes the square-root
    singularity at the tip; Gauss–Legendre in ``v``; ``φ`` from the length condition by bisection. Valid while the
    bending moment keeps its sign along the blade (``φ − β < 90°``), which holds for loads that push the tip back.
    """
    a = alpha.to(torch.float64)
    b = beta.to(torch.float64)
    v, wq = _gauss_legendre(nodes, a.device)
    shape = a.shape
    a, b = a.reshape(-1, 1), b.reshape(-1, 1)

    def integrals(phi: torch.Tensor):
        th = phi * (1 - v**2)
        d = 2 * a * (torch.sin(phi - b) - torch.sin(th - b))
        w = wq * 2 * phi * v / torch.sqrt(d.clamp_min(1e-300))
        return (
            w.sum(-1, keepdim=True),
            (w * torch.cos(th)).sum(-1, keepdim=True),
            (w * torch.sin(th)).sum(-1, keepdim=True),
        )

    lo = torch.zeros_like(a)
    hi = (b + 0.5 * math.pi - 1e-9).clamp_max(0.5 * math.pi + b).clamp_min(1e-6).expand_as(a).clone()
    for _ in range(50):  # length(φ) grows with φ: bisection on length(φ) = 1 (to 2⁻⁵⁰ of the bracket)
        mid = 0.5 * (lo + hi)
        length = integrals(mid)[0]
        lo = torch.where(length < 1.0, mid, lo)
        hi = torch.where(length < 1.0, hi, mid)
    phi = 0.5 * (lo + hi)
    _, x, z = integrals(phi)
    zero = a <= 0
    phi = torch.where(zero, 0.0, phi)
    dx = torch.where(zero, 0.0, 1.0 - x)
    dz = torch.where(zero, 0.0, z)
    return dx.reshape(shape), dz.reshape(shape), phi.reshape(shape)


@functools.cache
def _gauss_legendre_np(n: int):
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1), 0.5 * w  # nodes and weights on [0, 1]


def _gauss_legendre(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = _gauss_legendre_np(n)
    return torch.as_tensor(x, device=device), torch.as_tensor(w, device=device)


class ContactState(NamedTuple):
    """Per-world contact result (all ``(B,)`` tensors unless noted).

    Attributes:
        alpha: load ``F L² / EI`` (0 without contact).
        normal_n: normal force ``N`` (N).
        force_m: tip force in the mount frame ``(B, 2)`` (``x_M``, ``z_M`` components, N).
        shape: ``(B, 3)`` ``[Δx mm, Δz mm, Δφ deg]`` of the tip relative to the mount.
        in_contact: the surface touches the tip.
        overload: the surface is higher than the table's largest load lifts the tip (load clamped).
    """

    alpha: torch.Tensor
    normal_n: torch.Tensor
    force_m: torch.Tensor
    shape: torch.Tensor
    in_contact: torch.Tensor
    overload: torch.Tensor


class ContactTable:
    """Tip response of the clamped blade pressed on a surface, tabulated over inclination and load (module docstring).

    Args:
        mu: kinetic friction coefficient at the tip.
        alpha_max: largest tabulated load (``α = F L²/EI``; 3 bends the nominal blade's tip by about 60°).
        theta_deg: ``(lo, hi)`` inclinations covered (deg).
        n_theta, n_alpha: grid sizes.
        device: torch device.
    """

    def __init__(
        self,
        mu: float = 0.3,
        alpha_max: float = 3.0,
        theta_deg: tuple[float, float] = (15.0, 75.0),
        n_theta: int = 61,
        n_alpha: int = 121,
        device: torch.device | str = "cpu",
    ) -> None:
        if not (math.isfinite(mu) and 0.0 <= mu <= 1.5):
            raise ValueError(f"mu = {mu!r}: expected a friction coefficient in [0, 1.5]")
        if not (0 < theta_deg[0] < theta_deg[1] < 89):
            raise ValueError(f"theta_deg = {theta_deg!r}: expected 0 < lo < hi < 89 degrees")
        if not (0.1 <= alpha_max <= 8.0):
            raise ValueError(f"alpha_max = {alpha_max!r}: expected a load in [0.1, 8]")
        self.mu, self.alpha_max = float(mu), float(alpha_max)
        self.device = torch.device(device)
        self.theta = torch.deg2rad(torch.linspace(theta_deg[0], theta_deg[1], n_theta, dtype=torch.float64))
        self.alpha = torch.linspace(0.0, alpha_max, n_alpha, dtype=torch.float64)
        dx, dz, phi = _table(self.mu, float(alpha_max), tuple(float(v) for v in theta_deg), n_theta, n_alpha)
        self.dx, self.dz, self.phi = (t.to(self.device) for t in (dx, dz, phi))
        self._shape_tab = torch.stack([self.dx, self.dz, self.phi], -1)  # (nθ, nα, 3): one gather per solve
        self.theta, self.alpha = self.theta.to(self.device), self.alpha.to(self.device)
        th = self.theta[:, None]
        # height of the tip over the mount along n, in units of L: rises with α (the blade bends away)
        self.lift = (1.0 - self.dx) * (-torch.sin(th)) + self.dz * torch.cos(th)
        if not bool((torch.diff(self.lift, dim=1) > 0).all()):
            raise ValueError("ContactTable: the tip height is not monotonic in the load over this grid")

    def solve(
        self, theta: torch.Tensor, gap: torch.Tensor, length_mm: torch.Tensor, ei_nm2: torch.Tensor
    ) -> ContactState:
        """Contact of each world's blade with the surface.

        Args:
            theta: mount inclination (rad) ``(B,)`` (clamped to the table).
            gap: height of the surface over the mount origin along ``n`` under the tip (m) ``(B,)``: contact
                when the unloaded tip would be below it.
            length_mm: free length ``L`` ``(B,)``.
            ei_nm2: bending stiffness ``E I`` ``(B,)``.
        """
        th = theta.to(torch.float64).clamp(self.theta[0], self.theta[-1])
        L = length_mm.to(torch.float64) * 1e-3
        target = gap.to(torch.float64) / L
        n_t = len(self.theta)
        u = (th - self.theta[0]) / (self.theta[-1] - self.theta[0]) * (n_t - 1)
        i0 = u.floor().long().clamp(0, n_t - 2)
        w = (u - i0).clamp(0, 1)
        rows = self.lift[i0] * (1 - w)[:, None] + self.lift[i0 + 1] * w[:, None]  # (B, nα), increasing
        lo, hi = rows[:, 0], rows[:, -1]
        in_contact = target > lo
        overload = target > hi
        tg = torch.minimum(torch.maximum(target, lo), hi)
        j = torch.searchsorted(rows, tg[:, None]).squeeze(1).clamp(1, len(self.alpha) - 1)
        r0, r1 = rows.gather(1, (j - 1)[:, None])[:, 0], rows.gather(1, j[:, None])[:, 0]
        a_step = self.alpha[1] - self.alpha[0]
        frac = ((tg - r0) / (r1 - r0).clamp_min(1e-300)).clamp(0, 1)
        alpha = (j - 1 + frac) * a_step
        alpha = torch.where(in_contact, alpha, torch.zeros_like(alpha))
        # shape at (θ, α): bilinear in the tables
        ja = (alpha / a_step).clamp(0, len(self.alpha) - 1 - 1e-9)
        j0 = ja.floor().long()
        fa = ja - j0

        tab, fa1, w1 = self._shape_tab, fa[:, None], w[:, None]
        a = tab[i0, j0] * (1 - fa1) + tab[i0, j0 + 1] * fa1
        b = tab[i0 + 1, j0] * (1 - fa1) + tab[i0 + 1, j0 + 1] * fa1
        dxh, dzh, ph = (a * (1 - w1) + b * w1).unbind(-1)
        F = alpha * ei_nm2.to(torch.float64) / L**2  # |force|
        beta = th - math.atan(self.mu)
        force_m = torch.stack([-F * torch.sin(beta), F * torch.cos(beta)], -1)
        shape = torch.stack([dxh * L * 1e3, dzh * L * 1e3, torch.rad2deg(ph)], -1)
        return ContactState(alpha, F / math.sqrt(1 + self.mu**2), force_m, shape, in_contact, overload)


@functools.lru_cache(maxsize=8)
def _table(
    mu: float, alpha_max: float, theta_deg: tuple[float, float], n_theta: int, n_alpha: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(dx, dz, φ)`` over the (θ, α) grid on the CPU in float64 (continuation in α, batched over θ)."""
    theta = torch.deg2rad(torch.linspace(theta_deg[0], theta_deg[1], n_theta, dtype=torch.float64))
    beta = theta - math.atan(mu)
    alphas = torch.linspace(0.0, alpha_max, n_alpha, dtype=torch.float64)
    out = torch.zeros(3, n_theta, n_alpha, dtype=torch.float64)
    a = alphas[None].expand(n_theta, -1)
    b = beta[:, None].expand(-1, n_alpha)
    dx, dz, phi = elastica_quad(a, b)
    out[0], out[1], out[2] = dx, dz, phi
    return out[0], out[1], out[2]
