"""The sampled force loop of the ``analytic`` env: :class:`controllers.SampledLoop` with this config's numbers.

The env steps the one :class:`~controllers.ComplianceController` every cycle against the analytic plant.
Along the contact normal (tool z, the force-controlled axis) that is exactly the ``"adjusted"`` loop of
:mod:`controllers._sampled_loop`: the controller's net force, PD and virtual-mass integration; its command
interpolated over the next cycle (``delay=1``, ``hold="linear"``); the servo model of ``cfg.servo``; the sensor
and environment of the plant; the sensor low-pass at the sensor rate. This module only maps a
:class:`ContactEnvConfig` and a :class:`LoopCase` onto that model — one implementation, in ``controllers``.
Tests compare the resulting ``K_f,max`` and step responses with the simulated env.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from controllers import (
    ContactParams,
    SampledLoop,
    ke_max,
    sampled_gain_margin,
    sampled_loop_matrices,
    sampled_poles,
    sampled_step_response,
)

from ._config import ContactEnvConfig

__all__ = [
    "LoopCase",
    "gain_margins",
    "loop_ke_max",
    "loop_matrices",
    "loop_params",
    "loop_poles",
    "loop_step_response",
    "loop_step_responses",
    "predicted_stable",
    "spectral_radius",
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


def loop_params(cfg: ContactEnvConfig, cases: list[LoopCase]) -> tuple[ContactParams, SampledLoop, np.ndarray]:
    """``(ContactParams (len(cases),), SampledLoop, kp (len(cases),))`` of the env's normal axis for ``cases``."""
    c = np.array([tuple(x) for x in cases], float).reshape(-1, 6)
    K_e, K_r, zeta, m, kp, kd = c.T
    s, e = cfg.sensor, cfg.environment
    p = ContactParams(
        m_r=m, K_r=K_r, b_r=2.0 * zeta * np.sqrt(K_r * m), m_s=s.mass, K_s=s.stiffness,
        b_s=2.0 * s.damping_ratio * math.sqrt(s.stiffness * s.mass), m_e=e.mass, K_e=K_e,
        b_e=2.0 * e.damping_ratio * np.sqrt(K_e * e.mass), b_1=0.0,
    )  # fmt: skip
    loop = SampledLoop.for_controller(
        cfg.controller,
        servo=cfg.servo.model(),
        delay=1,
        hold="linear",
        substeps=cfg.substeps,
        kd=kd,
        lowpass_cutoff=s.cutoff if s.lowpass else None,
        lowpass_order=s.order,
    )
    return p, loop, kp


def loop_matrices(cfg: ContactEnvConfig, case: LoopCase) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop one-cycle model ``s⁺ = A s + b F_d`` and the contact-force row ``c`` (``F_s = c·s``).

    State order of :func:`controllers.sampled_loop_matrices`: ``[x, v, F_net,prev]`` of the controller, the
    command line, the plant (servo, sensor/environment), the filter and the measurement.
    """
    p, loop, kp = loop_params(cfg, [case])
    A, b, c = sampled_loop_matrices(p, loop, kp)
    return A[0], b[0], c[0]


def stable_intervals(cfg: ContactEnvConfig, cases: list[LoopCase]) -> list[list[tuple[float, float]]]:
    """Stable ``[lo, hi)`` intervals of ``k_p`` of the sampled loop for each case (its ``kp`` is ignored)."""
    p, loop, _ = loop_params(cfg, cases)
    gm = sampled_gain_margin(p, loop)
    return [gm.intervals(i) for i in range(len(cases))]


def sampled_kf_max(cfg: ContactEnvConfig, cases: list[LoopCase], at_kp: bool = False) -> np.ndarray:
    """Root-locus ``K_f,max`` of the sampled loop per case.

    Args:
        cfg: Env config (plant, sensor, servo, controller numerics).
        cases: Parameter sets.
        at_kp: ``False``: upper end of the first stable ``k_p`` interval. ``True``: upper end of the stable
            interval that contains the case's own ``kp`` (0 where that gain is unstable) — the margin at the
            operating point when the loop is conditionally stable.

    Returns:
        ``(len(cases),)``; ``0`` where no gain is stable, ``inf`` where all larger gains are.
    """
    if not at_kp:
        p, loop, _ = loop_params(cfg, cases)
        return np.asarray(sampled_gain_margin(p, loop).K_max)
    ivs = stable_intervals(cfg, cases)
    return np.array([next((hi for lo, hi in iv if lo <= c.kp < hi), 0.0) for c, iv in zip(cases, ivs, strict=True)])


def predicted_stable(cfg: ContactEnvConfig, cases: list[LoopCase]) -> np.ndarray:
    """Whether each case's own ``kp`` lies in a stable interval of its loop."""
    ivs = stable_intervals(cfg, cases)
    return np.array([any(lo <= c.kp < hi for lo, hi in iv) for c, iv in zip(cases, ivs, strict=True)])


def loop_poles(cfg: ContactEnvConfig, case: LoopCase) -> np.ndarray:
    """Closed-loop poles in ``z`` (eigenvalues of the one-cycle matrix), sorted by decreasing modulus."""
    p, loop, kp = loop_params(cfg, [case])
    return sampled_poles(p, loop, kp)[0]


def loop_step_response(cfg: ContactEnvConfig, case: LoopCase, force: float, steps: int) -> np.ndarray:
    """Contact force ``(steps,)`` of the linear loop after a step of ``F_d`` at ``t = 0`` (samples at ``t_{k+1}``)."""
    p, loop, kp = loop_params(cfg, [case])
    return sampled_step_response(p, loop, kp, force, steps)[0]


def loop_step_responses(cfg: ContactEnvConfig, cases: list[LoopCase], force: float, steps: int) -> np.ndarray:
    """:func:`loop_step_response` of many cases at once, ``(len(cases), steps)``."""
    p, loop, kp = loop_params(cfg, cases)
    return sampled_step_response(p, loop, kp, force, steps)


def spectral_radius(cfg: ContactEnvConfig, cases: list[LoopCase], factors=(1.0,)) -> np.ndarray:
    """Spectral radius ``(len(cases), len(factors))`` of each case's loop at ``k_p × factor`` (``< 1``: stable)."""
    f = np.asarray(factors, float).reshape(1, -1)
    p, loop, kp = loop_params(cfg, cases)
    fields = ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")
    p2 = ContactParams(**{k: np.broadcast_to(getattr(p, k), kp.shape)[:, None] for k in fields})
    loop2 = loop.replace(kd=np.asarray(loop.kd)[:, None])
    z = sampled_poles(p2, loop2, kp[:, None] * f)
    return np.abs(z).max(-1)


def gain_margins(cfg: ContactEnvConfig, cases: list[LoopCase]) -> dict[str, np.ndarray]:
    """The stable ``k_p`` interval around each case's own ``k_p`` and the gain margin it leaves.

    Returns:
        ``{"stable", "kf_lo", "kf_hi", "gain_margin"}`` ``(len(cases),)``: whether ``k_p`` is in a stable interval
        ``[kf_lo, kf_hi)`` (``0``/``0`` where not), and ``min(kf_hi / k_p, k_p / kf_lo)`` — the factor the loop
        gain may change by either way before the loop goes unstable (``20 log10`` of it is the margin in dB).
    """
    ivs = stable_intervals(cfg, cases)
    kp = np.array([c.kp for c in cases], float)
    lo = np.zeros(len(cases))
    hi = np.zeros(len(cases))
    for i, (c, iv) in enumerate(zip(cases, ivs, strict=True)):
        for a, b in iv:
            if a <= c.kp < b:
                lo[i], hi[i] = a, b
    ok = hi > 0
    with np.errstate(divide="ignore"):
        gm = np.where(ok, np.minimum(hi / kp, np.where(lo > 0, kp / np.where(lo > 0, lo, 1.0), np.inf)), 0.0)
    return {"stable": ok, "kf_lo": lo, "kf_hi": hi, "gain_margin": gm}


def loop_ke_max(cfg: ContactEnvConfig, cases: list[LoopCase]) -> np.ndarray:
    """Largest environment stiffness (N/m) up to which each case's loop stays stable (from 10 N/m up).

    The environment damping ratio stays ``cfg.environment.damping_ratio``; ``inf`` where stable up to 1e10 N/m.
    """
    p, loop, kp = loop_params(cfg, cases)
    return np.asarray(ke_max(p, loop, kp, env_zeta=cfg.environment.damping_ratio))
