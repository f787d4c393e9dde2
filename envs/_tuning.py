"""Batch impedance tuning in the identifiable parameters, with a loop-model check and a gain margin.

**What is searched.** With force substitution the normal loop depends on three numbers (:mod:`envs._params`):
the damping ``b`` (N·s/m), the effective mass ``M = m / k_p`` (kg) and the derivative time ``T_d = k_d / k_p``
(s). The tuner searches ``log10 [b, M, T_d]`` (a grid, then CEM) and runs each candidate as the env's five
parameters with a virtual mass ``m >= min_mass`` (1 kg by default, 1000× the 1 g links of the virtual model, so
the 6-DOF controller equals its 1-DOF loop). Every candidate is one world of a
:class:`~envs._core.ContactBatch` with its own environment stiffness (pinned), run through one 0→``F`` step
episode; all candidates of all stiffnesses run in one batch (chunked to ``max_batch`` worlds).

**Cost.** Feasibility against the spec first — overshoot, settling time (into ±1.5 %, a margin on the spec's
±2 %), steady-state error, contact loss, the impact dip (the force falling back below ``spec_dip`` of the
target after it first reached half of it, with a margin), instability — then settling time. The loop model
(:class:`controllers.SampledLoop` with the env's servo model, :mod:`envs._loop_model`) adds the robustness
term: the candidate's loop must be stable over ``k_p × [1/g, g]`` with ``g`` the required gain margin
(``min_gain_margin_db``, 6 dB: checked at ``k_p × (1/g, 1, √g, g)`` during the search).

**Winners.** Per stiffness, the best candidates (each restart's incumbent and the best of the last CEM
population) are checked exactly on the loop model (the stable ``k_p`` interval around the operating gain by
root locus); those unstable there or with less than the required margin are rejected. The survivors with the
lowest cost are re-run on fresh noise seeds and the best worst case wins. The report gives the parameters an
engineer reads: ``b``, ``M``, ``T_d``, the continuous contact loop ``M s² + b s + K_c`` (``K_c`` = sensor and
environment in series) as ``ζ_c = b / (2 sqrt(K_c M))`` and ``ω_c = sqrt(K_c / M)``, the gain margin (dB), the
``K_f,max`` of the loop model and the stiffness up to which the set stays stable (``K_e,max``).

The stability map runs a grid over robot-to-environment stiffness ratio ``K_r/K_e`` × response-time ratio
``τ_r/τ_e`` (``τ = sqrt(m/K)``) at a fixed damping ratio and force gain, classifies each simulated world
as stable / oscillatory / unstable, and overlays the prediction of the sampled-loop model (root-locus
``K_f,max`` and predicted overshoot, :mod:`envs._loop_model`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from cfw_learn import Config, Device, check, resolve_device

from ._config import PARAM_NAMES, ContactEnvConfig
from ._core import ContactBatch
from ._loop_model import (
    LoopCase,
    gain_margins,
    loop_ke_max,
    loop_poles,
    loop_step_response,
    loop_step_responses,
    spectral_radius,
    stable_intervals,
)
from ._params import IDENTIFIABLE_NAMES, from_identifiable, identifiable_params

__all__ = ["TuneConfig", "cost", "evaluate_params", "spec_failures", "stability_map", "tune_impedance"]

log = logging.getLogger(__name__)

STABLE, OSCILLATORY, UNSTABLE = 0, 1, 2
CLASSES = ("stable", "oscillatory", "unstable")
_SEARCH = ("search_damping", "search_eff_mass", "search_deriv_time")


def _tune_env() -> ContactEnvConfig:
    return ContactEnvConfig(profile="step", action_mode="fixed")


@dataclass
class TuneConfig(Config):
    """``cfw tune impedance`` options (the ``quick`` profile shrinks everything for a CPU run).

    Attributes:
        quick: CPU smoke profile: 3 stiffnesses, 5×5×2 grid, small CEM, 8×8 map, 0.6 s episodes.
        stiffnesses: Environment stiffnesses to tune for (N/m).
        target_force: Step target (N).
        episode_seconds: Length of one evaluation episode (s).
        search_damping: ``[lo, hi]`` of ``log10 b`` (N·s/m) searched.
        search_eff_mass: ``[lo, hi]`` of ``log10 M``, ``M = m / k_p`` (kg).
        search_deriv_time: ``[lo, hi]`` of ``log10 T_d``, ``T_d = k_d / k_p`` (s; the env's ``k_d`` floor
            stands for "no derivative").
        min_mass: Smallest virtual mass ``m`` (kg) of the runs: at least 100× the virtual model's link mass
            (``env.controller.link_mass``), so that the 6-DOF controller is its 1-DOF loop.
        grid_points: Grid points over ``log10 b`` and over ``log10 M``.
        grid_deriv_time: ``log10 T_d`` values of the grid.
        cem_population: CEM samples per stiffness and iteration (shared by the restarts).
        cem_iterations: CEM iterations.
        cem_elite_frac: Fraction of elites.
        cem_init_std: Initial CEM standard deviation (log10 units).
        cem_restarts: Independent CEM searches per stiffness, started from the best grid points and the
            loop model's best grid point.
        cem_seeds: Noise seeds per CEM candidate; its cost is the worst of them (robust to sensor noise).
        eval_seeds: Fresh noise seeds for the final re-evaluation of the finalists (worst case reported).
        finalists: Candidates per stiffness re-evaluated on ``eval_seeds`` after the loop-model check.
        seed: Base seed.
        max_batch: Worlds per batch (0: 4096 on CPU, 65536 on CUDA).
        spec_overshoot: Overshoot limit (fraction).
        spec_settling: Settling-time limit (s, ±2 % band).
        spec_ss_error: Steady-state error limit (N).
        spec_dip: Smallest force allowed after the force first reached half the target (fraction of it).
        min_gain_margin_db: Required gain margin of the loop model at the operating ``k_p`` (dB, both ways).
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
    search_damping: tuple[float, float] = (0.5, 7.0)
    search_eff_mass: tuple[float, float] = (-2.0, 6.0)
    search_deriv_time: tuple[float, float] = (-6.0, -1.5)
    min_mass: float = 1.0
    grid_points: int = 9
    grid_deriv_time: tuple[float, ...] = (-6.0, -2.6, -2.0)
    cem_population: int = 384
    cem_iterations: int = 8
    cem_elite_frac: float = 0.1
    cem_init_std: float = 0.3
    cem_restarts: int = 4
    cem_seeds: int = 2
    eval_seeds: int = 4
    finalists: int = 3
    seed: int = 0
    max_batch: int = 0
    spec_overshoot: float = 0.10
    spec_settling: float = 0.30
    spec_ss_error: float = 0.5
    spec_dip: float = 0.25
    min_gain_margin_db: float = 6.0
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
        quick = {"stiffnesses": (1e3, 1e5, 1e7), "episode_seconds": 0.6, "grid_points": 5,
                 "grid_deriv_time": (-6.0, -2.3), "cem_population": 48, "cem_iterations": 3, "cem_restarts": 2,
                 "cem_seeds": 2, "eval_seeds": 2, "finalists": 2, "map_points": 8}  # fmt: skip
        default = TuneConfig()
        return dataclasses.replace(
            self, quick=False, **{k: v for k, v in quick.items() if getattr(self, k) == getattr(default, k)}
        )

    @property
    def gain_factor(self) -> float:
        """The loop-gain factor of the required margin, ``10**(min_gain_margin_db / 20)``."""
        return 10.0 ** (self.min_gain_margin_db / 20.0)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        ok = len(self.stiffnesses) >= 1 and all(math.isfinite(k) and k > 0 for k in self.stiffnesses)
        check(ok, "stiffnesses", self.stiffnesses, "one or more stiffnesses > 0 N/m")
        check(self.target_force > 0, "target_force", self.target_force, "> 0 N")
        check(self.episode_seconds > 0, "episode_seconds", self.episode_seconds, "> 0 s")
        for k in _SEARCH:
            v = getattr(self, k)
            check(len(v) == 2 and all(math.isfinite(x) for x in v) and v[0] < v[1], k, v, "[lo, hi] (log10), lo < hi")
        link = self.env.controller.link_mass
        check(math.isfinite(self.min_mass) and self.min_mass >= 100 * link, "min_mass", self.min_mass,
              f">= 100 × the virtual model's link mass ({link} kg)")  # fmt: skip
        check(self.grid_points >= 1, "grid_points", self.grid_points, "an integer >= 1")
        check(len(self.grid_deriv_time) >= 1, "grid_deriv_time", self.grid_deriv_time, "one or more log10 T_d values")
        check(self.cem_population >= 4, "cem_population", self.cem_population, "an integer >= 4")
        check(self.cem_iterations >= 0, "cem_iterations", self.cem_iterations, "an integer >= 0")
        check(0 < self.cem_elite_frac < 1, "cem_elite_frac", self.cem_elite_frac, "in (0, 1)")
        check(self.cem_init_std > 0, "cem_init_std", self.cem_init_std, "> 0")
        check(1 <= self.cem_restarts <= self.cem_population // 2, "cem_restarts", self.cem_restarts,
              "an integer in [1, cem_population / 2]")  # fmt: skip
        check(self.eval_seeds >= 1, "eval_seeds", self.eval_seeds, "an integer >= 1")
        check(self.cem_seeds >= 1, "cem_seeds", self.cem_seeds, "an integer >= 1")
        check(self.finalists >= 1, "finalists", self.finalists, "an integer >= 1")
        check(self.max_batch >= 0, "max_batch", self.max_batch, "an integer >= 0")
        check(0 <= self.spec_dip < 1, "spec_dip", self.spec_dip, "a fraction of the target in [0, 1)")
        check(math.isfinite(self.min_gain_margin_db) and self.min_gain_margin_db >= 0, "min_gain_margin_db",
              self.min_gain_margin_db, ">= 0 dB")  # fmt: skip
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


def cost(m: dict[str, np.ndarray], tc: TuneConfig, rho: np.ndarray | None = None) -> np.ndarray:
    """Scalar cost per world: spec violations (weighted) first, then settling time and overshoot.

    Margins against the sensor noise and the sampling of the criteria: settling is measured into ±1.5 %
    (the spec's band is ±2 %; a response that never enters it because of a steady offset counts its ±2 %
    time + 0.1 s); contact loss also counts continuously, as a minimum contact force after the first contact
    below 5 % of the target; the impact dip is penalized below ``spec_dip`` + 5 % of the target.

    Args:
        m: Episode metrics (:func:`evaluate_params`).
        tc: The spec and margins.
        rho: Optional ``(N,)`` largest spectral radius of the loop model over the required gain range: ``>= 1``
            (a pole on or outside the unit circle somewhere in ``k_p × [1/g, g]``) adds a violation.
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
    if "impact_dip" in m:
        want = tc.spec_dip + 0.05
        dip = np.nan_to_num(m["impact_dip"], nan=0.0, posinf=want)  # never reached half: settling says so
        viol = viol + np.clip((want - dip) / want, 0.0, 1.0)
    if rho is not None:
        r = np.nan_to_num(np.asarray(rho, float), nan=10.0, posinf=10.0)
        viol = viol + np.where(r >= 1.0, 1.0 + np.minimum(10.0 * (r - 1.0), 5.0), 0.0)
    c = 10.0 * viol + ts + 0.5 * os_
    return np.where(m["unstable"], 1e3 + c, c)


def spec_failures(m: dict, i: int, tc: TuneConfig) -> list[str]:
    """The spec items world ``i`` of metrics ``m`` fails, in words (empty: it meets the spec)."""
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
    if "impact_dip" in m and not m["impact_dip"][i] >= tc.spec_dip:
        fails.append(f"impact dip to {100 * m['impact_dip'][i]:.1f} % < {100 * tc.spec_dip:.0f} % of the target")
    return fails


# -------------------------------------------------------------------------------------------- search
def _cases(K: np.ndarray, lp: np.ndarray) -> list[LoopCase]:
    p = 10.0 ** np.asarray(lp, float)
    return [LoopCase(float(k), *row) for k, row in zip(np.broadcast_to(K, (len(p),)), p.tolist(), strict=True)]


def _rho(env_cfg: ContactEnvConfig, tc: TuneConfig, K: np.ndarray, lp: np.ndarray) -> np.ndarray:
    """Largest spectral radius of each candidate's loop at ``k_p × (1/g, 1, √g, g)`` (the margin test)."""
    g = tc.gain_factor
    f = (1.0 / g, 1.0, math.sqrt(g), g) if g > 1 else (1.0,)
    return spectral_radius(env_cfg, _cases(K, lp), f).max(-1)


def _response_metrics(y: np.ndarray, target: float, cycle: float) -> dict[str, np.ndarray]:
    """The episode metrics of noise-free loop-model responses ``(N, steps)`` (cycle samples), for :func:`cost`."""
    N, n = y.shape
    ok = np.isfinite(y).all(1) & (np.abs(y).max(1, initial=0.0) < 1e3 * target)
    yy = np.where(ok[:, None], y, 0.0)

    def settle(band):
        out = np.abs(yy - target) > band * target
        last = np.where(out.any(1), n - np.argmax(out[:, ::-1], 1), 0)
        return np.where(last >= n, np.inf, last * cycle)

    half = np.cumsum(yy > 0.5 * target, 1) > 0
    seen = np.cumsum(yy > 0.1 * target, 1) > 0
    return {
        "overshoot": np.where(ok, np.maximum(yy.max(1) / target - 1.0, 0.0), np.inf),
        "settling_time": np.where(ok, settle(0.02), np.inf),
        "settling_time_tight": np.where(ok, settle(0.015), np.inf),
        "steady_state_error": np.where(ok, np.abs(yy[:, int(0.8 * n) :].mean(1) - target), np.inf),
        "contact_losses": (seen & (yy <= 0)).sum(1),
        "impact_dip": np.where(half, yy, np.inf).min(1) / target,
        "min_force": np.where(seen, yy, np.inf).min(1),
        "unstable": ~ok,
    }


def _grid(tc: TuneConfig) -> np.ndarray:
    n = tc.grid_points
    ax = [np.linspace(*getattr(tc, k), n) if n > 1 else [np.mean(getattr(tc, k))] for k in _SEARCH[:2]]
    return np.array([(b, M, t) for b in ax[0] for M in ax[1] for t in tc.grid_deriv_time], float)


def _represent(env_cfg: ContactEnvConfig, tc: TuneConfig, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(x_eff (N, 3), log_params (N, 5))``: the candidates as run (clipped into what the bounds represent)."""
    lp, _ = from_identifiable(x, env_cfg.bounds, tc.min_mass)
    return identifiable_params(lp), lp


def _episode_env(tc: TuneConfig) -> ContactEnvConfig:
    return dataclasses.replace(
        tc.env, target_force=(tc.target_force, tc.target_force), episode_seconds=tc.episode_seconds, profile="step"
    )


def _search_cost(env_cfg, tc, K, lp, device, seed, seeds, bar, evaluate: Callable = evaluate_params) -> np.ndarray:
    """Cost of each candidate: the worst of ``seeds`` noise seeds in the env, with the loop-model margin term."""
    m = evaluate(env_cfg, np.repeat(lp, seeds, 0), np.repeat(K, seeds), device, seed, tc.max_batch,
                        progress=bar)  # fmt: skip
    rho = np.repeat(_rho(env_cfg, tc, K, lp), seeds)
    return cost(m, tc, rho).reshape(len(lp), seeds).max(-1)


def _loop_start(env_cfg: ContactEnvConfig, tc: TuneConfig, K: float, x: np.ndarray, lp: np.ndarray) -> np.ndarray:
    """The grid point with the lowest cost on the noise-free loop model (margin term included)."""
    y = loop_step_responses(env_cfg, _cases(np.array(K), lp), tc.target_force, env_cfg.max_steps)
    m = _response_metrics(y, tc.target_force, env_cfg.cycle)
    c = cost(m, tc, _rho(env_cfg, tc, np.array(K), lp))
    return x[int(np.argmin(c))]


def _verify(env_cfg: ContactEnvConfig, tc: TuneConfig, K: float, lp: np.ndarray) -> tuple[dict, list[str]]:
    """The exact loop-model check of one set: margins, ``K_e,max`` and the reasons to reject it (if any)."""
    case = _cases(np.array(K), lp[None])
    gm = {k: float(v[0]) for k, v in gain_margins(env_cfg, case).items()}
    gm["stable"] = bool(gm["stable"])
    g = gm["gain_margin"]
    gm["gain_margin_db"] = 20.0 * math.log10(g) if g > 0 else -math.inf
    why = []
    if not gm["stable"]:
        why.append("loop model: unstable at the operating k_p")
    elif gm["gain_margin_db"] < tc.min_gain_margin_db - 1e-9:
        why.append(f"loop model: gain margin {gm['gain_margin_db']:.2f} dB < {tc.min_gain_margin_db:g} dB")
    return gm, why


def _finalists(env_cfg, tc, K, pool_x, pool_c) -> tuple[list[np.ndarray], list[dict], int]:
    """Up to ``finalists`` candidates that pass the loop-model check, best search cost first; rejected count."""
    order = np.argsort(pool_c)
    keep, checks, rejected, seen = [], [], 0, set()
    for i in order:
        x_eff, lp = _represent(env_cfg, tc, pool_x[i][None])
        key = tuple(np.round(x_eff[0], 9))
        if key in seen:
            continue
        seen.add(key)
        gm, why = _verify(env_cfg, tc, K, lp[0])
        if why:
            rejected += 1
            continue
        keep.append(x_eff[0])
        checks.append(gm)
        if len(keep) >= tc.finalists:
            break
    return keep, checks, rejected


def tune_impedance(
    tc: TuneConfig, device: str | Device | None = "cpu", progress: bool = True, evaluate: Callable = evaluate_params
) -> dict:
    """Grid search then CEM in ``log10 [b, M, T_d]`` per environment stiffness; the checked winners.

    Args:
        tc: Tuning config (``quick`` applied here).
        device: Where the worlds run.
        progress: Show ``tqdm`` bars.
        evaluate: Runs the candidate worlds: :func:`evaluate_params` or an equivalent (``envs.ShardedEvaluate``).

    Returns:
        JSON-ready dict: ``per_stiffness`` rows (the winner's identifiable and physical parameters, its contact
        loop ``ζ_c, ω_c``, the loop-model check — stable interval of ``k_p``, gain margin, ``K_e,max`` —, the
        worst-case metrics over ``eval_seeds`` fresh seeds, ``meets_spec``, ``fails``, the count of candidates
        the loop model rejected, the response), ``history`` (best search cost per CEM iteration), world counts.
    """
    from tqdm.auto import tqdm

    tc = tc.resolved()
    tc.validate()
    env_cfg = _episode_env(tc)
    Ks = np.asarray(tc.stiffnesses, float)
    S, R, Q = len(Ks), tc.cem_restarts, tc.cem_seeds
    lo = np.array([getattr(tc, k)[0] for k in _SEARCH])
    hi = np.array([getattr(tc, k)[1] for k in _SEARCH])
    grid, lp_grid = _represent(env_cfg, tc, _grid(tc))
    grid, idx = np.unique(np.round(grid, 9), axis=0, return_index=True)
    lp_grid = lp_grid[idx]
    G = len(grid)
    Pr = max(2, tc.cem_population // R)
    total = S * G + tc.cem_iterations * S * R * Pr * Q + S * tc.finalists * tc.eval_seeds
    bar = tqdm(total=total, desc="tune impedance (worlds)", disable=not progress, leave=False)
    log.info("tuning %d stiffnesses in %s: grid %d + CEM %d×%d", S, IDENTIFIABLE_NAMES, G, tc.cem_iterations, R * Pr)
    c = _search_cost(env_cfg, tc, np.repeat(Ks, G), np.tile(lp_grid, (S, 1)), device, tc.seed, 1, bar, evaluate)
    c = c.reshape(S, G)
    order = np.argsort(c, 1)
    starts = np.stack([grid[order[i, :R]] for i in range(S)])  # (S, R, 3): the R best grid points
    start_c = np.take_along_axis(c, order[:, :R], 1)
    if R > 1:  # the last restart starts from the loop model's best grid point instead
        starts[:, -1] = [_loop_start(env_cfg, tc, k, grid, lp_grid) for k in Ks]
        start_c[:, -1] = np.inf
    best_c = start_c.min(1)
    history = [best_c.tolist()]
    rng = np.random.default_rng(tc.seed)
    inc, inc_c = starts.copy(), start_c.copy()  # incumbents per restart
    mean, std = starts.copy(), np.full((S, R, 3), tc.cem_init_std)
    n_el = max(2, round(tc.cem_elite_frac * Pr))
    pool_x = [grid[order[i, : tc.finalists * 3]] for i in range(S)]
    pool_c = [c[i, order[i, : tc.finalists * 3]] for i in range(S)]
    for it in range(tc.cem_iterations):
        x = np.clip(mean[:, :, None] + std[:, :, None] * rng.standard_normal((S, R, Pr, 3)), lo, hi)
        x[:, :, 0] = inc  # keep each restart's incumbent in its population
        xe, lp = _represent(env_cfg, tc, x.reshape(-1, 3))
        x = xe.reshape(S, R, Pr, 3)
        cc = _search_cost(env_cfg, tc, np.repeat(Ks, R * Pr), lp, device, tc.seed + 7919 * (it + 1), Q, bar, evaluate)
        cc = cc.reshape(S, R, Pr)
        o = np.argsort(cc, 2)
        elite = np.take_along_axis(x, o[..., :n_el, None], 2)
        mean = 0.3 * mean + 0.7 * elite.mean(2)
        std = np.maximum(0.3 * std + 0.7 * elite.std(2), 0.02)
        top = np.take_along_axis(cc, o[..., :1], 2)[..., 0]  # (S, R)
        top_x = np.take_along_axis(x, o[..., :1, None], 2)[:, :, 0]
        upd = top < inc_c
        inc[upd], inc_c[upd] = top_x[upd], top[upd]
        best_c = np.minimum(best_c, inc_c.min(1))
        history.append(best_c.tolist())
        log.info("CEM iteration %d: best cost per stiffness %s", it + 1, np.round(best_c, 3).tolist())
        if it == tc.cem_iterations - 1:  # the last population's best of all restarts join the incumbents
            flat_c, flat_x = cc.reshape(S, -1), x.reshape(S, -1, 3)
            k = np.argsort(flat_c, 1)[:, : tc.finalists * 3]
            pool_x = [flat_x[i, k[i]] for i in range(S)]
            pool_c = [flat_c[i, k[i]] for i in range(S)]
    # Finalists: the loop-model check, then fresh seeds; the best worst case wins.
    fin, checks, rejected = [], [], []
    for i, K in enumerate(Ks):
        px = np.concatenate([inc[i], pool_x[i]])
        pc = np.concatenate([inc_c[i], pool_c[i]])
        keep, chk, rej = _finalists(env_cfg, tc, float(K), px, pc)
        if not keep:  # none passes: report the best search point with its failed check
            x_eff, lp = _represent(env_cfg, tc, px[np.argmin(pc)][None])
            keep, chk = [x_eff[0]], [_verify(env_cfg, tc, float(K), lp[0])[0]]
        fin.append(keep)
        checks.append(chk)
        rejected.append(rej)
    E = tc.eval_seeds
    flat = np.concatenate([np.asarray(f) for f in fin])
    Kf = np.concatenate([np.full(len(f), K) for f, K in zip(fin, Ks, strict=True)])
    _, lp_f = _represent(env_cfg, tc, flat)
    me = evaluate(env_cfg, np.repeat(lp_f, E, 0), np.repeat(Kf, E), device, tc.seed + 10**6, tc.max_batch,
                  record=True, progress=bar)  # fmt: skip
    bar.close()
    ce = cost(me, tc).reshape(-1, E).max(-1)
    rows, o = [], 0
    for i, K in enumerate(Ks):
        n = len(fin[i])
        j = o + int(np.argmin(ce[o : o + n]))
        rows.append(_row(env_cfg, tc, float(K), lp_f[j], checks[i][j - o], me, slice(j * E, (j + 1) * E), rejected[i]))
        o += n
    return {
        "per_stiffness": rows,
        "history": history,
        "grid_size": G,
        "worlds_evaluated": int(total),
        "search": {k: list(getattr(tc, k)) for k in _SEARCH} | {"min_mass": tc.min_mass},
        "spec": {
            "overshoot": tc.spec_overshoot,
            "settling_time_s": tc.spec_settling,
            "ss_error_N": tc.spec_ss_error,
            "impact_dip": tc.spec_dip,
            "gain_margin_db": tc.min_gain_margin_db,
        },
        "servo": env_cfg.servo.model().label,
        "cycle_s": env_cfg.cycle,
        "target_force_N": tc.target_force,
    }


def _row(env_cfg, tc, K: float, lp: np.ndarray, check_: dict, me: dict, sl: slice, rejected: int) -> dict:
    """The report of one winner (see :func:`tune_impedance`)."""
    worst = {
        "overshoot": float(np.max(me["overshoot"][sl])),
        "settling_time": float(np.max(me["settling_time"][sl])),
        "steady_state_error": float(np.max(me["steady_state_error"][sl])),
        "contact_losses": int(np.max(me["contact_losses"][sl])),
        "unstable": bool(np.any(me["unstable"][sl])),
        "impact_dip": float(np.min(me["impact_dip"][sl])),
        "min_force": float(np.min(me["min_force"][sl])),
    }
    fails = spec_failures({k: np.array([v]) for k, v in worst.items()}, 0, tc)
    _, why = _verify(env_cfg, tc, K, lp)
    fails += why
    phys = dict(zip(PARAM_NAMES, (10.0**lp).tolist(), strict=True))
    phys["damping"] = 2.0 * phys["damping_ratio"] * math.sqrt(phys["stiffness"] * phys["mass"])
    b, M, Td = (10.0 ** identifiable_params(lp[None])[0]).tolist()
    K_s = env_cfg.sensor.stiffness
    K_c = K_s * K / (K_s + K)
    ke = float(loop_ke_max(env_cfg, _cases(np.array(K), lp[None]))[0])
    loop = dict(check_, ke_max=ke if math.isfinite(ke) else "inf")
    kfh = loop["kf_hi"]
    return {
        "env_stiffness": K,
        "params": phys,
        "log10_params": lp.tolist(),
        "identifiable": {"damping": b, "eff_mass": M, "deriv_time": Td},
        "contact_loop": {"stiffness": K_c, "zeta": b / (2.0 * math.sqrt(K_c * M)), "omega": math.sqrt(K_c / M)},
        "loop_model": {k: (v if not (isinstance(v, float) and math.isinf(v)) else "inf") for k, v in loop.items()},
        "metrics_worst_of_seeds": worst,
        "meets_spec": not fails,
        "fails": fails,
        "rejected_by_loop_model": rejected,
        "loop_model_kf_max": kfh if math.isfinite(kfh) else "inf",
        "kp_over_kf_max": float(phys["kp"] / kfh) if kfh > 0 and math.isfinite(kfh) else 0.0,
        "response": me["force"][sl.start].tolist(),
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
