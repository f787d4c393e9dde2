"""Time-optimal replay of demonstrated waypoints under velocity / acceleration limits (THESIS_MAP §4.4.1).

The thesis replays demonstrations with TOPP-RA (Pham & Pham 2018, reachability analysis); this module
wraps the ``toppra`` library: a cubic spline through the waypoints (parameterised by normalised chord
length), per-axis velocity and acceleration limits (joint space, or task space — the axes are whatever
the waypoints hold), and a constant-acceleration parameterisation sampled at the RSI cycle.

TOPP-RA enforces the limits on its grid; between grid points the spline can exceed them by a few 1e-4
(relative). :func:`time_optimal_replay` therefore checks the sampled result and re-solves with limits
tightened by the measured excess, so the returned samples respect the requested limits.
"""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import numpy as np

__all__ = ["ReplayTrajectory", "time_optimal_replay"]

log = logging.getLogger(__name__)


class ReplayTrajectory(NamedTuple):
    """A time-parameterised replay.

    Attributes:
        t: Sample times ``(N,)`` [s], ending at ``duration``.
        q: Positions ``(N, D)``.
        qd: Velocities ``(N, D)``.
        qdd: Accelerations ``(N, D)``.
        duration: Total time [s].
        waypoint_times: Time at which each waypoint is passed ``(M,)``.
        path: The ``toppra`` trajectory object (``path(t, order)`` evaluates it anywhere).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    duration: float
    waypoint_times: np.ndarray
    path: Any


def _limits(x: Any, D: int, name: str) -> np.ndarray:
    v = np.broadcast_to(np.asarray(x, float), (D,)).copy()
    if not (np.all(np.isfinite(v)) and np.all(v > 0)):
        raise ValueError(f"{name} = {x!r}: expected finite values > 0, a scalar or one per axis ({D})")
    return v


def time_optimal_replay(
    waypoints: Any,
    v_max: Any,
    a_max: Any,
    dt: float = 0.004,
    grid_points: int | None = None,
    max_refinements: int = 4,
) -> ReplayTrajectory:
    """Time-optimal traversal of a spline through ``waypoints`` under per-axis limits (TOPP-RA).

    Args:
        waypoints: ``(M, D)`` demonstrated points (M >= 2), or ``(M,)`` for one axis.
        v_max: Velocity limits, scalar or ``(D,)``.
        a_max: Acceleration limits, scalar or ``(D,)``.
        dt: Output sample time [s] (RSI: 4 ms).
        grid_points: TOPP-RA grid size (default: toppra's proposal, at least ``100 M``).
        max_refinements: Re-solves allowed to remove limit excess between grid points.

    Returns:
        :class:`ReplayTrajectory`; starts and ends at rest.
    """
    try:
        import toppra
        import toppra.algorithm
        import toppra.constraint
    except ImportError as e:  # pragma: no cover - toppra is a declared dependency
        raise ImportError("time_optimal_replay needs the 'toppra' package (pip install toppra)") from e
    W = np.asarray(waypoints, float)
    if W.ndim == 1:
        W = W[:, None]
    if W.ndim != 2 or W.shape[0] < 2 or not np.all(np.isfinite(W)):
        raise ValueError(f"waypoints has shape {np.shape(waypoints)}: expected (M, D) finite with M >= 2")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt!r}: expected a sample time > 0 s")
    seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
    if np.any(seg <= 0):
        raise ValueError("waypoints: consecutive waypoints must differ (drop repeated samples first)")
    M, D = W.shape
    vmax, amax = _limits(v_max, D, "v_max"), _limits(a_max, D, "a_max")
    ss = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    path = toppra.SplineInterpolator(ss, W)
    n_grid = grid_points or max(100 * M, 400)
    grid = np.unique(np.concatenate([np.linspace(0.0, 1.0, n_grid + 1), ss]))
    scale_v, scale_a = 1.0, 1.0
    for it in range(max_refinements + 1):
        cons = [
            toppra.constraint.JointVelocityConstraint(vmax * scale_v),
            toppra.constraint.JointAccelerationConstraint(amax * scale_a),
        ]
        inst = toppra.algorithm.TOPPRA(cons, path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
        traj = inst.compute_trajectory(0.0, 0.0)
        if traj is None:
            raise ValueError("TOPP-RA found no feasible parameterisation for these waypoints and limits")
        T = float(traj.duration)
        t = np.append(np.arange(0.0, T, dt), T)
        q, qd, qdd = traj(t), traj(t, 1), traj(t, 2)
        fine = np.linspace(0.0, T, max(20 * t.size, 20000))
        ev = np.max(np.abs(traj(fine, 1)) / vmax)
        ea = np.max(np.abs(traj(fine, 2)) / amax)
        if ev <= 1.0 and ea <= 1.0:
            break
        log.debug("replay refinement %d: velocity excess %.2e, acceleration excess %.2e", it, ev - 1, ea - 1)
        scale_v /= max(ev, 1.0) * (1 + 1e-6)
        scale_a /= max(ea, 1.0) * (1 + 1e-6)
    else:
        log.warning("replay: limits exceeded by %.2e / %.2e after %d refinements", ev - 1, ea - 1, max_refinements)
    # Waypoint passing times: invert s(t) on the parameterisation's grid (constant acceleration per step).
    t_grid, s_grid = np.asarray(traj._ts), np.asarray(traj._ss)
    wt = np.interp(ss, s_grid, t_grid)
    log.info("time-optimal replay: %d waypoints, %d axes, %.3f s", M, D, T)
    return ReplayTrajectory(t, q, qd, qdd, T, wt, traj)
