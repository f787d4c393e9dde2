"""Batch impedance tuning: grid search + CEM over thousands of worlds, and the stability map.

Every candidate is one world of a :class:`~envs._core.ContactBatch` with its own environment stiffness and
parameter set (pinned), run through one 0→``F`` step episode; all candidates of all stiffnesses run in
the same batch (chunked to ``max_batch`` worlds). The cost ranks feasibility against the spec first
(overshoot, settling time, steady-state error, contact losses, instability) and settling time second.

The stability map runs a grid over robot-to-environment stiffness ratio ``K_r/K_e`` × response-time ratio
``τ_r/τ_e`` (``τ = sqrt(m/K)``) at a fixed damping ratio and force gain, classifies each simulated world
as stable / oscillatory / unstable, and overlays the prediction of the sampled-loop model (root-locus
``K_f,max`` and predicted overshoot, :mod:`envs._loop_model`).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from cfw_learn import Config, Device, check, resolve_device

from ._config import PARAM_NAMES, ContactEnvConfig
from ._core import ContactBatch
from ._loop_model import LoopCase, loop_poles, loop_step_response, sampled_kf_max, stable_intervals

__all__ = ["TuneConfig", "cost", "evaluate_params", "stability_map", "tune_impedance"]

log = logging.getLogger(__name__)

STABLE, OSCILLATORY, UNSTABLE = 0, 1, 2
CLASSES = ("stable", "oscillatory", "unstable")


def _tune_env() -> ContactEnvConfig:
    return ContactEnvConfig(profile="step", action_mode="fixed")


@dataclass
class TuneConfig(Config):
    """``cfw tune impedance`` options (the ``quick`` profile shrinks everything for a CPU run).

    Attributes:
        quick: CPU smoke profile: 3 stiffnesses, 3-point grid, small CEM, 8×8 map, 0.6 s episodes.
        stiffnesses: Environment stiffnesses to tune for (N/m).
        target_force: Step target (N).
        episode_seconds: Length of one evaluation episode (s).
        grid_points: Grid points per parameter over stiffness, damping ratio, mass and kp (log-spaced).
        grid_kd: ``log10`` kd values of the grid.
        cem_population: CEM samples per stiffness and iteration.
        cem_iterations: CEM iterations.
        cem_elite_frac: Fraction of elites.
        cem_init_std: Initial CEM standard deviation (log10 units).
        cem_restarts: Independent CEM searches per stiffness, started from the best grid points and the
            loop model's best point (the population is shared among them).
        cem_seeds: Noise seeds per CEM candidate; its cost is the worst of them (robust to sensor noise).
        eval_seeds: Fresh noise seeds for the final re-evaluation of the best parameters (worst case reported).
        seed: Base seed.
        max_batch: Worlds per batch (0: 4096 on CPU, 65536 on CUDA).
        spec_overshoot: Overshoot limit (fraction).
        spec_settling: Settling-time limit (s, ±2 % band).
        spec_ss_error: Steady-state error limit (N).
        map_stiffness: Environment stiffness of the stability map (N/m).
        map_points: Grid points per map axis.
        map_stiffness_ratio: ``[lo, hi]`` of ``K_r/K_e``.
        map_time_ratio: ``[lo, hi]`` of ``τ_r/τ_e``.
        map_zeta: Robot damping ratio on the map.
        map_kp: Force gain ``K_f = k_p`` on the map.
        env: Env config of the evaluation episodes (step profile, fixed parameters).
    """

    quick: bool = False
    stiffnesses: tuple[float, ...] = (1e3, 3e3, 1e4, 3e4, 1e5, 3e5, 1e6, 3e6, 1e7)
    target_force: float = 20.0
    episode_seconds: float = 1.0
    grid_points: int = 5
    grid_kd: tuple[float, ...] = (-6.0, -3.0)
    cem_population: int = 512
    cem_iterations: int = 8
    cem_elite_frac: float = 0.1
    cem_init_std: float = 0.4
    cem_restarts: int = 4
    cem_seeds: int = 2
    eval_seeds: int = 4
    seed: int = 0
    max_batch: int = 0
    spec_overshoot: float = 0.10
    spec_settling: float = 0.30
    spec_ss_error: float = 0.5
    map_stiffness: float = 1e4
    map_points: int = 16
    map_stiffness_ratio: tuple[float, float] = (0.1, 10.0)
    map_time_ratio: tuple[float, float] = (0.3, 10.0)
    map_zeta: float = 0.7
    map_kp: float = 1.0
    env: ContactEnvConfig = field(default_factory=_tune_env)

    def resolved(self) -> TuneConfig:
        """The config with the ``quick`` profile applied to the fields still at their defaults."""
        if not self.quick:
            return self
        quick = {"stiffnesses": (1e3, 1e5, 1e7), "episode_seconds": 0.6, "grid_points": 3, "grid_kd": (-6.0,),
                 "cem_population": 48, "cem_iterations": 3, "cem_restarts": 2, "cem_seeds": 2, "eval_seeds": 2,
                 "map_points": 8}  # fmt: skip
        default = TuneConfig()
        return dataclasses.replace(
            self, quick=False, **{k: v for k, v in quick.items() if getattr(self, k) == getattr(default, k)}
        )

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        ok = len(self.stiffnesses) >= 1 and all(math.isfinite(k) and k > 0 for k in self.stiffnesses)
        check(ok, "stiffnesses", self.stiffnesses, "one or more stiffnesses > 0 N/m")
        check(self.target_force > 0, "target_force", self.target_force, "> 0 N")
        check(self.episode_seconds > 0, "episode_seconds", self.episode_seconds, "> 0 s")
        check(self.grid_points >= 1, "grid_points", self.grid_points, "an integer >= 1")
        check(len(self.grid_kd) >= 1, "grid_kd", self.grid_kd, "one or more log10 kd values")
        check(self.cem_population >= 4, "cem_population", self.cem_population, "an integer >= 4")
        check(self.cem_iterations >= 0, "cem_iterations", self.cem_iterations, "an integer >= 0")
        check(0 < self.cem_elite_frac < 1, "cem_elite_frac", self.cem_elite_frac, "in (0, 1)")
        check(self.cem_init_std > 0, "cem_init_std", self.cem_init_std, "> 0")
        check(1 <= self.cem_restarts <= self.cem_population // 2, "cem_restarts", self.cem_restarts,
              "an integer in [1, cem_population / 2]")  # fmt: skip
        check(self.eval_seeds >= 1, "eval_seeds", self.eval_seeds, "an integer >= 1")
        check(self.cem_seeds >= 1, "cem_seeds", self.cem_seeds, "an integer >= 1")
        check(self.max_batch >= 0, "max_batch", self.max_batch, "an integer >= 0")
        check(self.map_points >= 2, "map_points", self.map_points, "an integer >= 2")
        for k in ("map_stiffness_ratio", "map_time_ratio"):
            v = getattr(self, k)
            check(len(v) == 2 and 0 < v[0] < v[1], k, v, "[lo, hi] with 0 < lo < hi")
        check(self.map_zeta > 0 and self.map_kp > 0, "map_zeta/map_kp", (self.map_zeta, self.map_kp), "> 0")


# ------------------------------------------------------------------------------------------- evaluation
def evaluate_params(
    env_cfg: ContactEnvConfig,
    log_params: np.ndarray,
    stiffness: np.ndarray,
    device: str | Device | None = "cpu",
    seed: int = 0,
    max_batch: int = 0,
    record: bool = False,
    progress=None,
) -> dict[str, np.ndarray]:
    """Run one episode per world with pinned ``(stiffness, parameters)``; returns per-world metrics.

    Args:
        env_cfg: Env config (its profile/target/episode define the episode).
        log_params: ``(N, 5)`` ``log10`` parameters within ``env_cfg.bounds``.
        stiffness: ``(N,)`` environment stiffnesses (N/m).
        device: Where the worlds run.
        seed: World ``i`` uses noise seed ``seed + i``.
        max_batch: Worlds per batch (0: 4096 on CPU, 65536 on CUDA).
        record: Also return ``force`` ``(N, steps)``, the true contact force after every cycle (NaN after a
            chunk's early stop).
        progress: Optional ``tqdm`` bar, advanced by the number of worlds of each finished chunk.

    Returns:
        ``{"overshoot", "settling_time", "steady_state_error", "contact_losses", "unstable", "return"}``
        (``(N,)`` arrays) and ``force`` when recording.
    """
    dev = resolve_device(device)
    lp = np.atleast_2d(np.asarray(log_params, float))
    K = np.broadcast_to(np.asarray(stiffness, float), (lp.shape[0],)).copy()
    N = lp.shape[0]
    cap = max_batch or (65536 if dev.is_cuda else 4096)
    B = min(N, cap)
    batch = ContactBatch(env_cfg, B, dev)
    steps = env_cfg.max_steps
    out: dict[str, list] = {}
    for start in range(0, N, B):
        idx = np.arange(start, min(start + B, N))
        pad = np.concatenate([idx, np.full(B - len(idx), idx[-1])])
        batch.seed(torch.as_tensor(seed + pad))
        batch.pin(env_stiffness=K[pad], log_params=lp[pad])
        batch.reset()
        trace = torch.full((steps, B), math.nan, dtype=torch.float64, device=dev.torch) if record else None
        dummy = torch.zeros(B, 5, dtype=torch.float64, device=dev.torch)
        for k in range(steps):
            batch._advance(batch.space.to_log(dummy))
            if trace is not None:
                trace[k] = batch.F_true
            if k % 25 == 24 and bool(batch.unstable.all()):
                break
        # copies: on the CPU .cpu() is the batch's own tensor, which the next chunk overwrites in place
        m = {k: v.detach().to("cpu", copy=True).numpy()[: len(idx)] for k, v in batch.metrics().items()}
        if trace is not None:
            m["force"] = trace.T.cpu().numpy()[: len(idx)]
        for k, v in m.items():
            out.setdefault(k, []).append(v)
        if progress is not None:
            progress.update(len(idx))
    return {k: np.concatenate(v) for k, v in out.items()}


def cost(m: dict[str, np.ndarray], tc: TuneConfig) -> np.ndarray:
    """Scalar cost per world: spec violations (weighted) first, then settling time and overshoot.

    Margins against the sensor noise and the sampling of the criteria: settling is measured into ±1.5 %
    (the spec's band is ±2 %; a response that never enters it because of a steady offset counts its ±2 %
    time + 0.1 s), and contact loss also counts continuously, as a minimum contact force after the first
    contact below 5 % of the target.
    """
    ts2 = np.where(np.isfinite(m["settling_time"]), m["settling_time"], 10.0)
    tight = m.get("settling_time_tight", m["settling_time"])  # the ±1.5 % band: margin against noise
    # never inside ±1.5 % (a steady offset, judged by the steady-state criterion): the ±2 % time + 0.1 s
    ts = np.where(np.isfinite(tight), tight, ts2 + 0.1)
    os_ = np.nan_to_num(m["overshoot"], nan=10.0, posinf=10.0)
    ss = np.nan_to_num(m["steady_state_error"], nan=100.0, posinf=100.0)
    viol = (
        np.maximum(0.0, os_ - tc.spec_overshoot) / tc.spec_overshoot
        + np.maximum(0.0, ts - tc.spec_settling) / tc.spec_settling
        + np.maximum(0.0, ss - tc.spec_ss_error) / tc.spec_ss_error
        + (m["contact_losses"] > 0)
    )
    if "min_force" in m:
        margin = 0.05 * tc.target_force
        viol = viol + np.clip((margin - np.nan_to_num(m["min_force"], nan=-margin)) / margin, 0.0, 2.0)
    c = 10.0 * viol + ts + 0.5 * os_
    return np.where(m["unstable"], 1e3 + c, c)


def _meets(m: dict, i: int, tc: TuneConfig) -> list[str]:
    fails = []
    if m["unstable"][i]:
        fails.append("unstable")
    if not m["overshoot"][i] <= tc.spec_overshoot:
        fails.append(f"overshoot {100 * m['overshoot'][i]:.1f} % > {100 * tc.spec_overshoot:.0f} %")
    if not m["settling_time"][i] <= tc.spec_settling:
        fails.append(f"settling {m['settling_time'][i]:.3f} s > {tc.spec_settling} s")
    if not m["steady_state_error"][i] <= tc.spec_ss_error:
        fails.append(f"steady-state error {m['steady_state_error'][i]:.2f} N > {tc.spec_ss_error} N")
    if m["contact_losses"][i] > 0:
        fails.append(f"{int(m['contact_losses'][i])} cycles of contact loss")
    return fails


# -------------------------------------------------------------------------------------------- search
def _grid(env_cfg: ContactEnvConfig, tc: TuneConfig) -> np.ndarray:
    b = env_cfg.bounds
    axes = [np.linspace(*getattr(b, n), tc.grid_points) if tc.grid_points > 1 else [np.mean(getattr(b, n))]
            for n in PARAM_NAMES[:4]]  # fmt: skip
    kd = np.clip(np.asarray(tc.grid_kd, float), *b.kd)
    return np.array([(*p, k) for p in itertools.product(*axes) for k in kd])


def _model_seeds(env_cfg: ContactEnvConfig, tc: TuneConfig, Ks: np.ndarray) -> np.ndarray:
    """One start per stiffness from the linear loop model: best damping × effective mass on a coarse grid.

    With force substitution the normal loop depends on ``b`` and ``m / k_p`` (``k_d`` ≈ 0), so a 2-D search on
    the noise-free loop model (:func:`loop_step_response`) is cheap; the result is mapped back into the five
    bounded parameters (``k_p = 1``, ``K_r`` = ``K_e`` clipped, ``ζ`` from ``b``). Only the analytic plant with
    semi-implicit Euler has this model; otherwise no seeds are returned (NaN rows: no stable point found).
    """
    if env_cfg.plant != "analytic" or env_cfg.integrator != "semi_implicit_euler" or not env_cfg.force_substitution:
        return np.zeros((len(Ks), 0, 5))
    b_lo = env_cfg.bounds
    steps = env_cfg.max_steps
    seeds = []
    for K in Ks:
        best, best_c = None, np.inf
        for b in np.geomspace(10.0, 1e6, 25):
            for m in np.geomspace(10.0 ** b_lo.mass[0], 10.0 ** b_lo.mass[1], 13):
                Kr = float(np.clip(K, 10.0 ** b_lo.stiffness[0], 10.0 ** b_lo.stiffness[1]))
                z = b / (2.0 * math.sqrt(Kr * m))
                lz = float(np.clip(math.log10(z), *b_lo.damping_ratio))
                Kr = (b / (2.0 * 10.0**lz)) ** 2 / m  # keep b exact when ζ was clipped
                lk = math.log10(Kr)
                if not b_lo.stiffness[0] <= lk <= b_lo.stiffness[1]:
                    continue
                y = loop_step_response(env_cfg, LoopCase(float(K), Kr, 10.0**lz, m, 1.0, 10.0 ** b_lo.kd[0]),
                                       tc.target_force, steps)  # fmt: skip
                if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 10 * tc.target_force:
                    continue
                t = (np.arange(steps) + 1) * env_cfg.cycle
                out = np.nonzero(np.abs(y - tc.target_force) > 0.02 * tc.target_force)[0]
                ts = t[out[-1]] if len(out) else 0.0
                os_ = max(0.0, y.max() / tc.target_force - 1.0)
                c = ts + 10.0 * max(0.0, os_ - 0.5 * tc.spec_overshoot) + 10.0 * (y[5:].min() <= 0.05 * tc.target_force)
                if c < best_c:
                    best, best_c = [lk, lz, math.log10(m), 0.0, b_lo.kd[0]], c
        seeds.append([best if best is not None else [np.nan] * 5])
    return np.asarray(seeds, float)


def tune_impedance(
    tc: TuneConfig, device: str | Device | None = "cpu", progress: bool = True, evaluate: Callable = evaluate_params
) -> dict:
    """Grid search then CEM per environment stiffness; returns the best parameters and their metrics.

    Args:
        tc: Tuning config (``quick`` applied here).
        device: Where the worlds run.
        progress: Show ``tqdm`` bars.
        evaluate: Runs the candidate worlds: :func:`evaluate_params` or an equivalent (``envs.ShardedEvaluate``).

    Returns:
        JSON-ready dict: ``per_stiffness`` (best physical and log10 parameters, worst-case metrics over
        ``eval_seeds`` fresh seeds, ``meets_spec``, ``fails``, the loop model's ``K_f,max``), ``history``
        (best cost per CEM iteration), world counts.
    """
    from tqdm.auto import tqdm

    tc = tc.resolved()
    tc.validate()
    env_cfg = dataclasses.replace(
        tc.env, target_force=(tc.target_force, tc.target_force), episode_seconds=tc.episode_seconds, profile="step"
    )
    Ks = np.asarray(tc.stiffnesses, float)
    S = len(Ks)
    grid = _grid(env_cfg, tc)
    G = len(grid)
    lo = np.array([getattr(env_cfg.bounds, n)[0] for n in PARAM_NAMES])
    hi = np.array([getattr(env_cfg.bounds, n)[1] for n in PARAM_NAMES])
    total = S * G + tc.cem_iterations * S * (tc.cem_population // tc.cem_restarts) * tc.cem_restarts * tc.cem_seeds
    total += S * tc.eval_seeds
    bar = tqdm(total=total, desc="tune impedance (worlds)", disable=not progress, leave=False)
    log.info("tuning %d stiffnesses: grid %d + CEM %d×%d per stiffness", S, G, tc.cem_iterations, tc.cem_population)
    lp = np.concatenate([grid] * S)
    Kw = np.repeat(Ks, G)
    m = evaluate(env_cfg, lp, Kw, device, tc.seed, tc.max_batch, progress=bar)
    c = cost(m, tc).reshape(S, G)
    R = tc.cem_restarts
    order = np.argsort(c, 1)
    starts = np.stack([grid[order[i, :R]] for i in range(S)])  # (S, R, 5): the R best grid points
    start_c = np.take_along_axis(c, order[:, :R], 1)
    seeds = _model_seeds(env_cfg, tc, Ks)
    if seeds.shape[1] and R > 1:  # the last restart starts from the loop model's best point instead
        ok = np.all(np.isfinite(seeds[:, 0]), -1)
        starts[ok, -1] = seeds[ok, 0]
        start_c[ok, -1] = np.inf
    best, best_c = starts[:, 0].copy(), start_c[:, 0].copy()
    history = [best_c.tolist()]
    rng = np.random.default_rng(tc.seed)
    inc, inc_c = starts.copy(), start_c.copy()  # incumbents per restart
    mean, std = starts.copy(), np.full((S, R, 5), tc.cem_init_std)
    Pr = tc.cem_population // R
    n_el = max(2, round(tc.cem_elite_frac * Pr))
    for it in range(tc.cem_iterations):
        x = np.clip(mean[:, :, None] + std[:, :, None] * rng.standard_normal((S, R, Pr, 5)), lo, hi)
        x[:, :, 0] = inc  # keep each restart's incumbent in its population
        Q = tc.cem_seeds
        xs = np.repeat(x.reshape(-1, 5), Q, 0)  # each candidate on Q noise seeds, its cost the worst
        mm = evaluate(env_cfg, xs, np.repeat(Ks, R * Pr * Q), device, tc.seed + 7919 * (it + 1), tc.max_batch,
                      progress=bar)  # fmt: skip
        cc = cost(mm, tc).reshape(S, R, Pr, Q).max(-1)
        o = np.argsort(cc, 2)
        elite = np.take_along_axis(x, o[..., :n_el, None], 2)
        mean = 0.3 * mean + 0.7 * elite.mean(2)
        std = np.maximum(0.3 * std + 0.7 * elite.std(2), 0.02)
        top = np.take_along_axis(cc, o[..., :1], 2)[..., 0]  # (S, R)
        top_x = np.take_along_axis(x, o[..., :1, None], 2)[:, :, 0]
        upd = top < inc_c
        inc[upd], inc_c[upd] = top_x[upd], top[upd]
        j = inc_c.argmin(1)
        better = inc_c[np.arange(S), j] < best_c
        best[better] = inc[np.arange(S), j][better]
        best_c = np.minimum(best_c, inc_c[np.arange(S), j])
        history.append(best_c.tolist())
        log.info("CEM iteration %d: best cost per stiffness %s", it + 1, np.round(best_c, 3).tolist())
    # Re-evaluate the winners on fresh seeds; report the worst case.
    lp_e = np.repeat(best, tc.eval_seeds, 0)
    me = evaluate(env_cfg, lp_e, np.repeat(Ks, tc.eval_seeds), device, tc.seed + 10**6, tc.max_batch,
                  record=True, progress=bar)  # fmt: skip
    bar.close()
    R = tc.eval_seeds
    km = sampled_kf_max(
        env_cfg, [LoopCase(float(k), *(10.0 ** best[i, :4]), 10.0 ** best[i, 4]) for i, k in enumerate(Ks)]
    )
    rows = []
    for i, k in enumerate(Ks):
        sl = slice(i * R, (i + 1) * R)
        worst = {
            "overshoot": float(np.max(me["overshoot"][sl])),
            "settling_time": float(np.max(me["settling_time"][sl])),
            "steady_state_error": float(np.max(me["steady_state_error"][sl])),
            "contact_losses": int(np.max(me["contact_losses"][sl])),
            "unstable": bool(np.any(me["unstable"][sl])),
        }
        wm = {kk: np.array([v]) for kk, v in worst.items()}
        fails = _meets(wm, 0, tc)
        phys = dict(zip(PARAM_NAMES, (10.0 ** best[i]).tolist(), strict=True))
        phys["damping"] = 2.0 * phys["damping_ratio"] * math.sqrt(phys["stiffness"] * phys["mass"])
        kfm = float(km[i])
        rows.append(
            {
                "env_stiffness": float(k),
                "params": phys,
                "log10_params": best[i].tolist(),
                "metrics_worst_of_seeds": worst,
                "meets_spec": not fails,
                "fails": fails,
                "loop_model_kf_max": kfm if math.isfinite(kfm) else "inf",
                "kp_over_kf_max": float(phys["kp"] / kfm) if kfm > 0 else "inf",
                "response": me["force"][i * R].tolist(),
            }
        )
    return {
        "per_stiffness": rows,
        "history": history,
        "grid_size": G,
        "worlds_evaluated": int(total),
        "spec": {"overshoot": tc.spec_overshoot, "settling_time_s": tc.spec_settling, "ss_error_N": tc.spec_ss_error},
        "cycle_s": env_cfg.cycle,
        "target_force_N": tc.target_force,
    }


# -------------------------------------------------------------------------------------- stability map
def stability_map(
    tc: TuneConfig, device: str | Device | None = "cpu", progress: bool = True, evaluate: Callable = evaluate_params
) -> dict:
    """Simulated stable/oscillatory/unstable classes over ``K_r/K_e × τ_r/τ_e`` and the loop-model prediction.

    ``evaluate`` runs the worlds: :func:`evaluate_params` or an equivalent (``envs.ShardedEvaluate``).

    Returns:
        JSON-ready dict with the axes, ``simulated`` and ``predicted`` class grids (``[i_time][i_stiff]``),
        the root-locus ``kf_max`` grid, the predicted overshoot grid and the agreement fraction.
    """
    from tqdm.auto import tqdm

    tc = tc.resolved()
    env_cfg = dataclasses.replace(
        tc.env, target_force=(tc.target_force, tc.target_force), episode_seconds=tc.episode_seconds, profile="step"
    )
    n = tc.map_points
    rk = np.geomspace(*tc.map_stiffness_ratio, n)
    rt = np.geomspace(*tc.map_time_ratio, n)
    Ke = tc.map_stiffness
    tau_e = math.sqrt(env_cfg.environment.mass / Ke)
    RK, RT = np.meshgrid(rk, rt)  # [i_time, i_stiff]
    Kr = RK * Ke
    m = Kr * (RT * tau_e) ** 2
    b = env_cfg.bounds
    lp = np.stack(
        [np.log10(Kr), np.full_like(Kr, math.log10(tc.map_zeta)), np.log10(m), np.full_like(Kr, math.log10(tc.map_kp)),
         np.full_like(Kr, b.kd[0])], -1).reshape(-1, 5)  # fmt: skip
    for j, name in enumerate(PARAM_NAMES):
        lo, hi = getattr(b, name)
        if lp[:, j].min() < lo - 1e-9 or lp[:, j].max() > hi + 1e-9:
            raise ValueError(f"stability map: {name} leaves the bounds [{lo}, {hi}] (log10); narrow the map ranges")
    bar = tqdm(total=len(lp), desc="stability map (worlds)", disable=not progress, leave=False)
    sim = evaluate(env_cfg, lp, np.full(len(lp), Ke), device, tc.seed, tc.max_batch, progress=bar)
    bar.close()
    cls_sim = np.where(
        sim["unstable"] | sim["growing"],
        UNSTABLE,
        np.where((sim["overshoot"] > tc.spec_overshoot) | (sim["contact_losses"] > 0), OSCILLATORY, STABLE),
    ).reshape(n, n)
    cases = [LoopCase(Ke, *(10.0 ** row[:4]), 10.0 ** row[4]) for row in lp]
    ivs = stable_intervals(env_cfg, cases)
    kfm = np.array([iv[0][1] if iv else 0.0 for iv in ivs]).reshape(n, n)
    stable_pred = np.array([any(lo <= c.kp < hi for lo, hi in iv) for c, iv in zip(cases, ivs, strict=True)])
    stable_pred = stable_pred.reshape(n, n)
    steps = env_cfg.max_steps
    os_pred = np.empty(len(cases))
    for i, c in enumerate(cases):
        y = loop_step_response(env_cfg, c, tc.target_force, steps)
        os_pred[i] = max(0.0, (np.max(y) - tc.target_force) / tc.target_force) if np.all(np.isfinite(y)) else np.inf
    os_pred = os_pred.reshape(n, n)
    rho = np.array([np.max(np.abs(loop_poles(env_cfg, c))) for c in cases]).reshape(n, n)
    cls_pred = np.where(~stable_pred, UNSTABLE, np.where(os_pred > tc.spec_overshoot, OSCILLATORY, STABLE))
    return {
        "env_stiffness": Ke,
        "tau_e_s": tau_e,
        "zeta": tc.map_zeta,
        "kp": tc.map_kp,
        "stiffness_ratio": rk.tolist(),
        "time_ratio": rt.tolist(),
        "simulated": cls_sim.tolist(),
        "predicted": cls_pred.tolist(),
        "kf_max": np.where(np.isfinite(kfm), kfm, 1e30).tolist(),
        "spectral_radius": rho.tolist(),
        "predicted_overshoot": np.where(np.isfinite(os_pred), os_pred, -1.0).tolist(),
        "simulated_overshoot": np.nan_to_num(sim["overshoot"], posinf=-1.0).reshape(n, n).tolist(),
        "agreement": float(np.mean(cls_sim == cls_pred)),
        "agreement_stable_vs_unstable": float(np.mean((cls_sim == UNSTABLE) == (cls_pred == UNSTABLE))),
        "classes": list(CLASSES),
    }
