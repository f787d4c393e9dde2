"""The changing-material task and its baselines: a return-optimized fixed set and an oracle gain schedule.

**Task** (``cfw/ChangingMaterial-v0``, :func:`task_config`): a 1.5 s episode, a 0→20 N step at the start, and two
material changes (``environment.changes = 2``, boundaries near 0.5 s and 1.0 s): each of the three segments has
its own stiffness, drawn log-uniformly over 1e3–1e7 N/m (plaster … cast iron); at a change the new material
carries the current force and its stiffness jumps (the tool passes from a plaster layer onto the cast iron under
it, or back). The return is the env's reward (force error, overshoot, force rate, contact loss, path error; an
instability ends the episode with the full force error for the rest). ``known=False`` (default): the material is
unknown (``observe_stiffness=False``); ``known=True``: its ``log10 K_e`` is observed.

**Baselines, on the same episodes** (every evaluation runs the held-out episodes by their seeds: the same
materials, boundaries and sensor noise for every method):

* :func:`optimize_fixed` — one parameter set for the whole distribution, chosen by CEM in the identifiable
  parameters (``b``, ``M = m / k_p``, ``T_d``; :mod:`envs._params`) for the mean *return* over training episodes
  of the task itself (their seeds disjoint from the held-out ones);
* :func:`optimize_schedule` — the oracle gain schedule: for each of ``levels`` log-spaced stiffnesses a set chosen
  by the same CEM for the mean return of constant-stiffness episodes of the task's length at exactly that
  stiffness; in the task it applies the row nearest the true current ``K_e`` from the cycle after every change
  (it knows the material; the env's ``residual`` mode with a zero action).

A learned policy acts in the ``residual`` mode around one of them (``train/_cmd_train_adapt.py``): around the fixed set
when the material is unknown (the policy must adapt from the force it measures), around the schedule when it is
known. :func:`run_episodes` evaluates any of them.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np
import torch

from cfw_learn import Device, resolve_device

from ._config import ContactEnvConfig, EnvironmentConfig
from ._core import _OBS_LOG_KE, ContactBatch
from ._params import ImpedanceSpace, from_identifiable, identifiable_params
from ._tuning import TuneConfig

__all__ = ["optimize_fixed", "optimize_schedule", "run_episodes", "task_config"]

log = logging.getLogger(__name__)

TASK_SECONDS = 1.5


def task_config(known: bool = False, **overrides) -> ContactEnvConfig:
    """The changing-material task (see the module docstring); ``overrides`` replace top-level fields."""
    cfg = ContactEnvConfig(
        profile="step", episode_seconds=TASK_SECONDS, environment=EnvironmentConfig(changes=2),
        observe_stiffness=known, action_mode="variable", invalid_action="clip",
    )  # fmt: skip
    cfg = dataclasses.replace(cfg, **overrides)
    cfg.validate()
    return cfg


def run_episodes(
    cfg: ContactEnvConfig,
    seeds,
    device: str | Device | None = "cpu",
    log_params: np.ndarray | None = None,
    act: Callable[[np.ndarray], np.ndarray] | None = None,
    stiffness: np.ndarray | None = None,
    record: bool = False,
) -> dict[str, np.ndarray]:
    """One episode per seed (world ``i`` seeded ``seeds[i]``, its first episode), all in one batch.

    Args:
        cfg: The env (its ``action_mode`` decides what a zero action means: ``residual`` — the schedule).
        seeds: ``(N,)`` episode seeds.
        device: Where the worlds run.
        log_params: ``(N, 5)`` pinned parameters (a fixed set), or ``None``.
        act: ``act(obs (N, 12)) -> actions (N, 5)`` every cycle (a policy), or ``None`` (zero actions).
        stiffness: ``(N,)`` pinned first-segment stiffness (N/m), or ``None`` (drawn).
        record: Also return ``force`` and ``env_stiffness_t`` ``(N, steps)``.

    Returns:
        The episode metrics of :meth:`ContactBatch.metrics` ``(N,)`` (those of worlds that ended on instability
        frozen at their end), plus ``force_error`` (mean ``|F − F_d|`` over the cycles run, N).
    """
    dev = resolve_device(device)
    s = np.asarray(seeds, np.int64)
    N = len(s)
    b = ContactBatch(cfg, N, dev)
    b.seed(torch.as_tensor(s, device=dev.torch))
    if log_params is not None or stiffness is not None:
        b.pin(env_stiffness=stiffness, log_params=log_params)
    obs = b.reset()
    steps = cfg.max_steps
    F = np.full((N, steps), np.nan) if record else None
    Kt = np.full((N, steps), np.nan) if record else None
    err = torch.zeros(N, dtype=torch.float64, device=dev.torch)
    n = torch.zeros(N, dtype=torch.float64, device=dev.torch)
    done = torch.zeros(N, dtype=torch.bool, device=dev.torch)
    frozen: dict[str, torch.Tensor] = {}
    zero = torch.zeros(N, 5, dtype=torch.float64, device=dev.torch)
    for k in range(steps):
        a = zero if act is None else torch.as_tensor(np.asarray(act(obs.cpu().numpy()), np.float64), device=dev.torch)
        obs, _, term, _ = b.step(a)
        live = ~done
        err += torch.where(live, (b.F_true - b.force_reference((b.t - 1).double() * cfg.cycle)).abs(), 0.0)
        n += live.double()
        if record:
            F[:, k] = b.F_true.cpu().numpy()
            Kt[:, k] = b.env_stiffness.cpu().numpy()
        new = term & ~done
        if bool(new.any()):  # keep the metrics of worlds that ended on instability at their end
            for kk, v in b.metrics().items():
                frozen[kk] = torch.where(new, v, frozen.get(kk, v))
            done |= new
    m = b.metrics()
    out = {kk: torch.where(done, frozen[kk], v) if kk in frozen else v for kk, v in m.items()}
    res = {kk: v.cpu().numpy().copy() for kk, v in out.items()}
    res["force_error"] = (err / n.clamp_min(1)).cpu().numpy()
    if record:
        res["force"], res["env_stiffness_t"] = F, Kt
    return res


def _box(tc: TuneConfig) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([getattr(tc, k)[0] for k in ("search_damping", "search_eff_mass", "search_deriv_time")])
    hi = np.array([getattr(tc, k)[1] for k in ("search_damping", "search_eff_mass", "search_deriv_time")])
    return lo, hi


def _cem(
    score: Callable[[np.ndarray], np.ndarray],
    starts: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    population: int,
    iterations: int,
    seed: int,
    std0: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Maximize ``score(x (G, P, D)) -> (G, P)`` from ``starts (G, D)`` within ``[lo, hi]``; one CEM per group."""
    rng = np.random.default_rng(seed)
    G, D = starts.shape
    mean, std = starts.copy(), np.full((G, D), std0)
    best, best_s = starts.copy(), np.full(G, -np.inf)
    n_el = max(2, population // 8)
    for _ in range(iterations):
        x = np.clip(mean[:, None] + std[:, None] * rng.standard_normal((G, population, D)), lo, hi)
        x[:, 0] = best if np.isfinite(best_s).all() else mean  # keep the incumbent
        s = score(x)
        o = np.argsort(-s, 1)
        el = np.take_along_axis(x, o[:, :n_el, None], 1)
        mean = 0.3 * mean + 0.7 * el.mean(1)
        std = np.maximum(0.3 * std + 0.7 * el.std(1), 0.02)
        top = s[np.arange(G), o[:, 0]]
        upd = top > best_s
        best[upd], best_s[upd] = x[np.arange(G), o[:, 0]][upd], top[upd]
    return best, best_s


def _grid_starts(tc: TuneConfig, cfg: ContactEnvConfig, score, G: int) -> np.ndarray:
    """The best point of a coarse grid in the identifiable box, per group (``score(x (G, P, 3)) -> (G, P)``)."""
    ax = [np.linspace(*getattr(tc, k), 5) for k in ("search_damping", "search_eff_mass")]
    grid = np.array([(b, M, t) for b in ax[0] for M in ax[1] for t in (-6.0, -2.3)])
    lp, _ = from_identifiable(grid, cfg.bounds, tc.min_mass)
    grid = identifiable_params(lp)
    s = score(np.broadcast_to(grid, (G, *grid.shape)).copy())
    return grid[np.argmax(s, 1)]


def optimize_fixed(
    cfg: ContactEnvConfig,
    train_seeds,
    device: str | Device | None = "cpu",
    population: int = 48,
    iterations: int = 8,
    seed: int = 0,
) -> dict:
    """The one parameter set with the best mean return over the training episodes ``train_seeds`` of ``cfg``.

    Returns:
        ``{"log10_params", "identifiable", "train_return"}``.
    """
    tc = TuneConfig()
    fixed = dataclasses.replace(cfg, action_mode="fixed")
    seeds = np.asarray(train_seeds, np.int64)
    E = len(seeds)

    def score(x: np.ndarray) -> np.ndarray:
        G, P, _ = x.shape
        lp, _ = from_identifiable(x.reshape(-1, 3), cfg.bounds, tc.min_mass)
        m = run_episodes(fixed, np.tile(seeds, G * P), device, log_params=np.repeat(lp, E, 0))
        return m["return"].reshape(G, P, E).mean(-1)

    start = _grid_starts(tc, cfg, score, 1)
    best, s = _cem(score, start, *_box(tc), population, iterations, seed)
    lp, _ = from_identifiable(best, cfg.bounds, tc.min_mass)
    log.info("fixed set: mean training return %.2f at %s", s[0], (10.0 ** best[0]).tolist())
    return {"log10_params": lp[0].tolist(), "identifiable": (10.0 ** best[0]).tolist(), "train_return": float(s[0])}


def schedule_rows(knots_logk: np.ndarray, knots: np.ndarray, cfg: ContactEnvConfig, rows: int, min_mass: float):
    """Dense schedule rows ``(log10 K_e, 5 log10 parameters)``.

    ``log10 [b, M, T_d]`` is linear in ``log10 K_e`` between the knots ``(n, 3)`` (constant beyond them).
    """
    lo, hi = np.log10(cfg.environment.stiffness)
    logk = np.linspace(lo, hi, rows)
    x = np.stack([np.interp(logk, knots_logk, knots[:, j]) for j in range(3)], -1)
    lp, _ = from_identifiable(x, cfg.bounds, min_mass)
    return tuple(tuple(float(v) for v in (k, *p)) for k, p in zip(logk, lp, strict=True))


def optimize_schedule(
    cfg: ContactEnvConfig,
    train_seeds,
    device: str | Device | None = "cpu",
    knots: int = 5,
    rows: int = 33,
    level_seeds: int = 4,
    population: int = 32,
    iterations: int = 6,
    joint_population: int = 64,
    joint_iterations: int = 10,
    seed: int = 0,
) -> dict:
    """The oracle gain schedule: ``log10 [b, M, T_d]`` piecewise linear in ``log10 K_e``, for the task's return.

    1. At each of ``knots`` log-spaced stiffnesses, the set with the best mean return on constant-stiffness
       episodes of the task's length at exactly that stiffness (CEM, ``level_seeds`` episodes each);
    2. all ``3 × knots`` knot values together, by CEM for the mean return over the training episodes
       ``train_seeds`` of the task itself (material changes included), started from step 1.

    Returns:
        ``{"schedule": dense rows for ContactEnvConfig.schedule, "knots_log10_env_stiffness", "knots",
        "level_return", "train_return"}``.
    """
    tc = TuneConfig()
    lo, hi = np.log10(cfg.environment.stiffness)
    logk = np.linspace(lo, hi, knots)
    const = dataclasses.replace(cfg, action_mode="fixed", environment=dataclasses.replace(cfg.environment, changes=0))
    sd = 7919 + np.arange(level_seeds, dtype=np.int64)

    def score_level(x: np.ndarray) -> np.ndarray:
        G, P, _ = x.shape
        lp, _ = from_identifiable(x.reshape(-1, 3), cfg.bounds, tc.min_mass)
        K = np.repeat(10.0**logk, P * level_seeds)
        m = run_episodes(const, np.tile(sd, G * P), device, log_params=np.repeat(lp, level_seeds, 0), stiffness=K)
        return m["return"].reshape(G, P, level_seeds).mean(-1)

    blo, bhi = _box(tc)
    starts = _grid_starts(tc, cfg, score_level, knots)
    k1, s1 = _cem(score_level, starts, blo, bhi, population, iterations, seed)
    seeds = np.asarray(train_seeds, np.int64)
    E = len(seeds)
    # The residual mode with a zero action, for many schedules in one batch: the variable mode with the action of
    # each world's schedule at the K_e it observes (the same cycle as the residual mode's: the one after a change).
    known = dataclasses.replace(cfg, action_mode="variable", observe_stiffness=True)
    space = ImpedanceSpace(cfg.bounds)
    ke_lo, ke_hi = _OBS_LOG_KE

    def score_joint(x: np.ndarray) -> np.ndarray:
        _, P, _ = x.shape
        acts = []
        for p in range(P):
            r = np.asarray(schedule_rows(logk, x[0, p].reshape(knots, 3), cfg, rows, tc.min_mass))
            acts.append(space.to_action(torch.as_tensor(r[:, 1:])).numpy())
        table = np.stack(acts)  # (P, rows, 5)
        row_logk = np.asarray(schedule_rows(logk, x[0, 0].reshape(knots, 3), cfg, rows, tc.min_mass))[:, 0]
        cand = np.repeat(np.arange(P), E)

        def act(obs: np.ndarray) -> np.ndarray:
            lk = ke_lo + (ke_hi - ke_lo) * (obs[:, 6].astype(np.float64) + 1.0) / 2.0
            near = np.abs(lk[:, None] - row_logk[None]).argmin(-1)
            return table[cand, near]

        return run_episodes(known, np.tile(seeds, P), device, act=act)["return"].reshape(1, P, E).mean(-1)

    k2, s2 = _cem(score_joint, k1.reshape(1, -1), np.tile(blo, knots), np.tile(bhi, knots), joint_population,
                  joint_iterations, seed + 1, std0=0.15)  # fmt: skip
    knots_x = k2.reshape(knots, 3)
    log.info("oracle schedule: mean training return %.2f (per-stiffness start)", s2[0])
    return {
        "schedule": schedule_rows(logk, knots_x, cfg, rows, tc.min_mass),
        "knots_log10_env_stiffness": logk.tolist(),
        "knots": knots_x.tolist(),
        "level_return": s1.tolist(),
        "train_return": float(s2[0]),
    }
