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
    sampled_gain_margin,
    sampled_loop_matrices,
    sampled_poles,
    sampled_step_response,
)

from ._config import ContactEnvConfig

__all__ = [
    "LoopCase",
    "loop_matrices",
    "loop_params",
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
