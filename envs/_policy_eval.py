"""Evaluate a variable-impedance policy against the best fixed parameters on held-out stiffnesses."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np
import torch

from cfw_learn import Device, resolve_device

from ._config import ContactEnvConfig
from ._core import ContactBatch
from ._tuning import TuneConfig, cost, evaluate_params

__all__ = [
    "best_fixed_for",
    "compare_with_fixed",
    "evaluate_policy",
    "fixed_params_for",
    "gain_schedule",
    "step_eval_config",
]

log = logging.getLogger(__name__)


def step_eval_config(env_cfg: ContactEnvConfig, target_force: float = 20.0, seconds: float = 1.0) -> ContactEnvConfig:
    """The evaluation episode: a 0→``target_force`` step for ``seconds`` (variable parameters allowed)."""
    return dataclasses.replace(
        env_cfg, profile="step", target_force=(target_force, target_force), episode_seconds=seconds
    )


def fixed_params_for(tune_rows: list[dict], stiffness: np.ndarray) -> np.ndarray:
    """``log10`` parameters for each stiffness, interpolated in ``log10 K_e`` between the tuned stiffnesses.

    Args:
        tune_rows: ``per_stiffness`` rows of :func:`~envs.tune_impedance` (``env_stiffness``, ``log10_params``).
        stiffness: Held-out stiffnesses (N/m).

    Returns:
        ``(len(stiffness), 5)``; outside the tuned range the nearest tuned set is used.
    """
    rows = sorted(tune_rows, key=lambda r: r["env_stiffness"])
    xk = np.log10([r["env_stiffness"] for r in rows])
    P = np.array([r["log10_params"] for r in rows])
    x = np.log10(np.asarray(stiffness, float))
    return np.stack([np.interp(x, xk, P[:, j]) for j in range(P.shape[1])], -1)


def best_fixed_for(
    cfg: ContactEnvConfig, tune_rows: list[dict], stiffness: np.ndarray, seeds: int, device, seed: int
) -> np.ndarray:
    """The best fixed parameter set for each held-out stiffness among all tuned sets (and their log10 interpolation).

    Every tuned set (one per tuned stiffness) plus the interpolated one is run at every held-out stiffness on
    ``seeds`` selection seeds (different from the evaluation seeds); the lowest mean tuning cost wins. Nearest
    or interpolated parameters alone can be unstable: tuned sets sit close to their own ``K_f,max``.

    Returns:
        ``(len(stiffness), 5)`` log10 parameters.
    """
    tc = TuneConfig()
    K = np.asarray(stiffness, float)
    cands = np.array([r["log10_params"] for r in tune_rows])  # (C, 5)
    C = len(cands) + 1
    lp = np.concatenate([np.repeat(cands[None], len(K), 0), fixed_params_for(tune_rows, K)[:, None]], 1)  # (S, C, 5)
    flat = np.repeat(lp.reshape(-1, 5), seeds, 0)
    m = evaluate_params(dataclasses.replace(cfg, action_mode="fixed"), flat, np.repeat(K, C * seeds), device, seed)
    c = cost(m, tc).reshape(len(K), C, seeds).mean(-1)
    return lp[np.arange(len(K)), c.argmin(1)]


def gain_schedule(
    cfg: ContactEnvConfig, tune_rows: list[dict], points: int, seeds: int, device, seed: int
) -> tuple[tuple[float, ...], ...]:
    """The ``residual`` mode's schedule: :func:`best_fixed_for` at ``points`` log-spaced stiffnesses of the env range.

    Returns:
        Rows ``(log10 K_e, *log10 parameters)`` for :attr:`ContactEnvConfig.schedule`.
    """
    lo, hi = np.log10(cfg.environment.stiffness)
    logk = np.linspace(lo, hi, max(1, points))
    P = best_fixed_for(step_eval_config(cfg), tune_rows, 10.0**logk, seeds, device, seed)
    return tuple(tuple(float(v) for v in (k, *p)) for k, p in zip(logk, P, strict=True))


def evaluate_policy(
    env_cfg: ContactEnvConfig,
    act: Callable[[np.ndarray], np.ndarray],
    stiffness: np.ndarray,
    seeds: int,
    device: str | Device | None = "cpu",
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Run ``act(obs (N, 12)) -> actions (N, 5)`` on pinned stiffnesses, ``seeds`` episodes each.

    Returns:
        The episode metrics of :meth:`ContactBatch.metrics` as ``(len(stiffness) * seeds,)`` arrays (grouped by
        stiffness) plus ``force`` ``(N, steps)``.
    """
    dev = resolve_device(device)
    K = np.repeat(np.asarray(stiffness, float), seeds)
    b = ContactBatch(env_cfg, len(K), dev)
    b.seed(torch.as_tensor(seed + np.arange(len(K))))
    b.pin(env_stiffness=K)
    obs = b.reset()
    trace = np.empty((len(K), env_cfg.max_steps))
    done = np.zeros(len(K), bool)
    frozen: dict[str, np.ndarray] = {}
    for k in range(env_cfg.max_steps):
        a = np.asarray(act(obs.cpu().numpy()), np.float64)
        obs, _, term, _ = b.step(torch.as_tensor(a, device=dev.torch))
        trace[:, k] = b.F_true.cpu().numpy()
        t = term.cpu().numpy() & ~done
        if t.any():  # keep the metrics of worlds that ended on instability at their end
            m = {kk: v.cpu().numpy() for kk, v in b.metrics().items()}
            for kk, v in m.items():
                frozen.setdefault(kk, v.copy())[t] = v[t]
            done |= t
    m = {kk: v.cpu().numpy().copy() for kk, v in b.metrics().items()}
    for kk, v in frozen.items():
        m[kk][done] = v[done]
    m["force"] = trace
    return m


def compare_with_fixed(
    env_cfg: ContactEnvConfig,
    act: Callable[[np.ndarray], np.ndarray],
    tune_rows: list[dict],
    stiffness: np.ndarray,
    seeds: int = 4,
    device: str | Device | None = "cpu",
    seed: int = 12345,
) -> dict:
    """Policy vs interpolated best fixed parameters per held-out stiffness (same seeds, same episodes).

    Returns:
        JSON-ready dict: per stiffness the mean return, mean tuning cost, worst-case spec metrics of both, and
        ``policy_minus_fixed_return``; overall ``policy_matches_fixed`` (mean return at least that of fixed,
        within 1 % of its magnitude). In the ``residual`` action mode also ``schedule`` rows and
        ``mean_return_schedule``: the gain schedule alone (zero residual) on the same episodes.
    """
    cfg = step_eval_config(env_cfg)
    tc = TuneConfig()
    pol = evaluate_policy(cfg, act, stiffness, seeds, device, seed)
    chosen = best_fixed_for(cfg, tune_rows, stiffness, seeds, device, seed + 777)
    lp = np.repeat(chosen, seeds, 0)
    fix = evaluate_params(
        dataclasses.replace(cfg, action_mode="fixed"), lp, np.repeat(stiffness, seeds), device, seed, record=True
    )
    runs = {"policy": pol, "fixed": fix}
    if cfg.action_mode == "residual":  # the schedule alone (zero residual), same seeds
        runs["schedule"] = evaluate_policy(cfg, lambda o: np.zeros((len(o), 5)), stiffness, seeds, device, seed)
    rows = []
    for i, k in enumerate(stiffness):
        sl = slice(i * seeds, (i + 1) * seeds)
        row = {"env_stiffness": float(k)}
        for name, m in runs.items():
            row[name] = {
                "return": float(np.mean(m["return"][sl])),
                "cost": float(np.mean(cost({kk: v[sl] for kk, v in m.items()}, tc))),
                "overshoot": float(np.max(m["overshoot"][sl])),
                "settling_time": float(np.max(m["settling_time"][sl])),
                "steady_state_error": float(np.max(m["steady_state_error"][sl])),
                "contact_losses": int(np.max(m["contact_losses"][sl])),
                "unstable": bool(np.any(m["unstable"][sl])),
            }
        row["policy_minus_fixed_return"] = row["policy"]["return"] - row["fixed"]["return"]
        rows.append(row)
    pr = float(np.mean([r["policy"]["return"] for r in rows]))
    fr = float(np.mean([r["fixed"]["return"] for r in rows]))
    extra = {}
    if "schedule" in runs:
        extra["mean_return_schedule"] = float(np.mean([r["schedule"]["return"] for r in rows]))
    return {
        "per_stiffness": rows,
        "mean_return_policy": pr,
        "mean_return_fixed": fr,
        **extra,
        "policy_matches_fixed": bool(pr >= fr - 0.01 * abs(fr)),
        "shortfall_fraction": float(max(0.0, (fr - pr) / abs(fr))) if fr != 0 else 0.0,
        "fixed_params": chosen.tolist(),
        "seeds": seeds,
        "force_policy": pol["force"][::seeds].tolist(),
        "force_fixed": fix["force"][::seeds].tolist(),
        "note": "higher return is better; fixed = the best of the tuned parameter sets at each held-out stiffness "
        "(selected on other seeds)",
    }
