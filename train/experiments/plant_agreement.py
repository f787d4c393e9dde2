"""The MuJoCo plant against the analytic plant in closed loop: the same gains, the same episodes.

Both plants run the one :class:`~controllers.ComplianceController` with the same parameter sets, noise seeds and
0→20 N step episodes (the lateral path moving); the MuJoCo plant with ``mujoco.servo="model"`` (the joints follow
the env's servo model, the contact matched to the sensor, 0.25 ms steps; docs/ENVS.md). Two sets per
stiffness: the set ``cfw tune impedance`` finds for it on the analytic plant (``gains="tuned"``; ``"loop"``: the
loop model's best grid point, faster), and a livelier one with half its damping ``b`` (it overshoots: the
comparison then covers a real transient). Bars (issue 38): overshoot within 3 percentage points, settling time
within 15 %, no contact loss where the analytic plant has none. On the CPU the MuJoCo worlds run on the C backend
(``backend="c"``, the same MJCF and code path as MuJoCo Warp); ``--set backend=warp`` runs MuJoCo Warp (GPU).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from cfw_learn import Config, check

from . import Result, Row

log = logging.getLogger(__name__)


@dataclasses.dataclass
class CONFIG(Config):  # noqa: N801 - the registry's name for an experiment's config class
    """``cfw reproduce plant-agreement``.

    Attributes:
        quick: 1e3 / 1e4 / 1e5 N/m, loop-model gains, 0.6 s episodes, one seed.
        stiffnesses: Environment stiffnesses (N/m).
        gains: ``"tuned"`` (``cfw tune impedance`` on the analytic plant at these stiffnesses, a small budget) or
            ``"loop"`` (the noise-free loop model's best grid point).
        lively: Factor on the damping ``b`` of the second set per stiffness.
        seeds: Noise seeds per set (the worst case is compared).
        episode_seconds: Episode length (s).
        backend: MuJoCo backend, ``"c"`` or ``"warp"``.
        timestep: MuJoCo physics step (s).
        overshoot_tol: Bar on ``|overshoot_mujoco − overshoot_analytic|`` (fraction of the target).
        settling_tol: Bar on ``|settling_mujoco / settling_analytic − 1|``.
    """

    quick: bool = False
    stiffnesses: tuple[float, ...] = (1e3, 3e3, 1e4, 3e4, 1e5)
    gains: str = "tuned"
    lively: float = 0.5
    seeds: int = 2
    episode_seconds: float = 1.0
    backend: str = "c"
    timestep: float = 0.00025
    overshoot_tol: float = 0.03
    settling_tol: float = 0.15

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        check(len(self.stiffnesses) >= 1 and all(k > 0 for k in self.stiffnesses), "stiffnesses", self.stiffnesses,
              "one or more stiffnesses > 0 N/m")  # fmt: skip
        check(self.gains in ("tuned", "loop"), "gains", self.gains, "'tuned' or 'loop'")
        check(0 < self.lively <= 1, "lively", self.lively, "a factor in (0, 1]")
        check(isinstance(self.seeds, int) and self.seeds >= 1, "seeds", self.seeds, "an integer >= 1")
        check(self.episode_seconds > 0, "episode_seconds", self.episode_seconds, "> 0 s")
        check(self.backend in ("c", "warp"), "backend", self.backend, "'c' or 'warp'")


def _sets(cfg: CONFIG, env, ctx) -> tuple[np.ndarray, np.ndarray]:
    """``(identifiable (S, 3), log params (2 S, 5))``: the base set per stiffness, then the lively ones."""
    from envs._params import from_identifiable, identifiable_params
    from envs._tuning import TuneConfig, _grid, _loop_start, _represent, tune_impedance

    K = np.asarray(cfg.stiffnesses, float)
    tc = dataclasses.replace(TuneConfig(), stiffnesses=tuple(K), episode_seconds=cfg.episode_seconds,
                             env=dataclasses.replace(env, plant="analytic"))  # fmt: skip
    if cfg.gains == "tuned":
        tc = dataclasses.replace(tc, cem_population=96, cem_iterations=4, cem_restarts=2, eval_seeds=2, finalists=2)
        res = tune_impedance(tc, ctx.device, progress=not ctx.json)
        x = identifiable_params(np.array([r["log10_params"] for r in res["per_stiffness"]]))
    else:
        gx, glp = _represent(tc.env, tc, _grid(tc))
        x = np.array([_loop_start(tc.env, tc, float(k), gx, glp) for k in K])
    both = np.concatenate([x, x - np.array([-np.log10(cfg.lively), 0.0, 0.0])])
    lp, _ = from_identifiable(both, env.bounds, tc.min_mass)
    return both, lp


def run(cfg: CONFIG, ctx) -> Result:
    """Tune (or pick) the sets, run both plants, compare."""
    from envs import ContactEnvConfig
    from envs._plots import plot_plant_agreement
    from envs._tuning import evaluate_params

    if cfg.quick:
        cfg = dataclasses.replace(cfg, stiffnesses=(1e3, 1e4, 1e5), gains="loop", episode_seconds=0.6, seeds=1)
    cfg.validate()
    env = dataclasses.replace(ContactEnvConfig(plant="mujoco"), episode_seconds=cfg.episode_seconds)
    env.mujoco = dataclasses.replace(env.mujoco, backend=cfg.backend, timestep=cfg.timestep)
    env.validate()
    x, lp = _sets(cfg, env, ctx)
    K = np.concatenate([np.asarray(cfg.stiffnesses, float)] * 2)
    S, E = len(cfg.stiffnesses), cfg.seeds
    lpE, KE = np.repeat(lp, E, 0), np.repeat(K, E)
    mj = evaluate_params(env, lpE, KE, ctx.device, seed=0, record=True)
    an = evaluate_params(dataclasses.replace(env, plant="analytic"), lpE, KE, ctx.device, seed=0, record=True)
    rows, table = [], []
    for i in range(2 * S):
        sl = slice(i * E, (i + 1) * E)
        kind = "tuned" if i < S else f"b × {cfg.lively:g}"
        if cfg.gains == "loop" and i < S:
            kind = "loop model"
        a = {k: (float(np.max(an[k][sl])) if k != "contact_losses" else int(np.max(an[k][sl])))
             for k in ("overshoot", "settling_time", "contact_losses")}  # fmt: skip
        m = {k: (float(np.max(mj[k][sl])) if k != "contact_losses" else int(np.max(mj[k][sl])))
             for k in ("overshoot", "settling_time", "contact_losses")}  # fmt: skip
        d_os = abs(m["overshoot"] - a["overshoot"])
        r_ts = m["settling_time"] / a["settling_time"] - 1.0 if np.isfinite(a["settling_time"]) else np.inf
        loss_ok = a["contact_losses"] > 0 or m["contact_losses"] == 0
        dF = float(np.abs(mj["force"][sl] - an["force"][sl]).max())
        unstable = bool(np.any(an["unstable"][sl]) or np.any(mj["unstable"][sl]))
        tag = f"{K[i]:.0e} N/m, {kind}"
        rows += [
            Row(f"{tag}: overshoot MuJoCo − analytic", 100 * (m["overshoot"] - a["overshoot"]), None, "pp",
                f"|·| ≤ {100 * cfg.overshoot_tol:g}", d_os <= cfg.overshoot_tol and not unstable),
            Row(f"{tag}: settling MuJoCo / analytic − 1", 100 * r_ts, None, "%", f"|·| ≤ {100 * cfg.settling_tol:g}",
                abs(r_ts) <= cfg.settling_tol and not unstable),
            Row(f"{tag}: contact loss (cycles) MuJoCo / analytic", f"{m['contact_losses']} / {a['contact_losses']}",
                None, "", "none where analytic has none", loss_ok),
        ]  # fmt: skip
        table.append({"env_stiffness": float(K[i]), "set": kind, "identifiable": (10.0 ** x[i]).tolist(),
                      "log10_params": lp[i].tolist(), "analytic": a, "mujoco": m, "max_force_difference_N": dF,
                      "unstable": unstable})  # fmt: skip
    png = plot_plant_agreement(K, an["force"][::E], mj["force"][::E], env.cycle, ctx.path("plant_agreement.png"))
    return Result(
        metrics={
            "per_set": table,
            "backend": cfg.backend,
            "timestep_s": cfg.timestep,
            "seeds": E,
            "contact": "matched to the sensor (mujoco.servo='model')",
        },
        rows=rows,
        artifacts=[png.name],
        notes="Same parameter sets, noise seeds and step episodes on both plants; worst case over the seeds.",
    )
