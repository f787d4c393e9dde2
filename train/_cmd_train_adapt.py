"""``cfw train adapt``: SB3 PPO and SAC on the changing-material task against two baselines, over training seeds.

The baselines are a return-optimized fixed set and the oracle gain schedule; all methods run the same held-out
episodes.

The construction (docs/ENVS.md, :mod:`envs._adaptation`):

1. baselines — :func:`envs._adaptation.optimize_fixed` (one set, CEM for the mean return over ``train_episodes``
   episodes of the task) and :func:`envs._adaptation.optimize_schedule` (the oracle schedule: ``log10 [b, M, T_d]``
   piecewise linear in ``log10 K_e``, its knots by CEM for the mean return over the same training episodes, started
   from per-stiffness optima; in the task the row of the true current ``K_e``), written to ``baselines.json``
   (``--set baselines=FILE`` reuses one);
2. the policy acts in the ``residual`` mode (``residual_scale`` × its action added to a base set every cycle): with
   ``known=false`` (the material unknown, ``observe_stiffness=false``) around the fixed set, with ``known=true``
   around the schedule; a zero action is the base, so every policy starts from its baseline;
3. per algorithm and seed: train, then evaluate the deterministic policy on ``heldout_episodes`` episodes whose seeds
   no optimization or training saw; the baselines run on the same episodes (same materials, boundaries, noise).

Writes ``results.json``, ``results.md``, ``learning_curves.png``, ``episode.png``, per run ``<algo>_seed<k>/``
(policy ``.zip``, SB3 ``progress.csv``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np

from cfw_learn import atomic_write_json, atomic_write_text

from ._adapt_config import _WORLD_SEED, _WORLD_STRIDE, ALGOS, AdaptConfig, episode_seeds
from ._command import RunContext, command

log = logging.getLogger(__name__)

__all__ = ["ALGOS", "AdaptConfig", "episode_seeds", "train_adapt"]


def _baselines(cfg: AdaptConfig, task, ctx: RunContext) -> dict:
    if cfg.baselines:
        return json.loads(Path(cfg.baselines).read_text())
    from envs._adaptation import optimize_fixed, optimize_schedule

    t0 = time.perf_counter()
    train = episode_seeds(cfg)["train"]
    small = cfg.train_episodes < 8  # the quick profile: the pipeline, not the result
    fixed = optimize_fixed(task, train, ctx.device, **({"population": 8, "iterations": 1} if small else {}))
    kw = {"knots": 2, "rows": 5, "level_seeds": 1, "population": 6, "iterations": 1, "joint_population": 4,
          "joint_iterations": 1} if small else {"knots": cfg.schedule_knots}  # fmt: skip
    sched = optimize_schedule(task, train, ctx.device, **kw)
    out = {"fixed": fixed, "schedule": sched, "seconds": time.perf_counter() - t0}
    atomic_write_json(ctx.path("baselines.json"), out)
    return out


def _policy_env(cfg: AdaptConfig, task, base: dict):
    """The residual env of the policy: around the fixed set (material unknown) or the schedule (known)."""
    if cfg.known:
        rows = tuple(tuple(r) for r in base["schedule"]["schedule"])
    else:
        rows = ((5.0, *base["fixed"]["log10_params"]),)  # one row: every stiffness gets the fixed set
    env = dataclasses.replace(task, action_mode="residual", schedule=rows, residual_scale=cfg.residual_scale)
    env.validate()
    return env


def _summary(m: dict) -> dict:
    return {
        "mean_return": float(np.mean(m["return"])),
        "mean_overshoot": float(np.mean(m["overshoot"])),
        "max_overshoot": float(np.max(m["overshoot"])),
        "mean_force_error_N": float(np.mean(m["force_error"])),
        "unstable_episodes": int(np.sum(m["unstable"])),
        "contact_loss_episodes": int(np.sum(m["contact_losses"] > 0)),
        "returns": m["return"].tolist(),
    }


def _train(algo: str, seed: int, cfg: AdaptConfig, env, ctx: RunContext):
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.logger import configure

    from envs import SB3VecEnv

    run = ctx.path(f"{algo}_seed{seed}")
    run.mkdir(exist_ok=True)
    kw = {"learning_rate": cfg.learning_rate, "gamma": cfg.gamma, "seed": seed, "device": cfg.policy_device,
          "verbose": 0}  # fmt: skip
    if algo == "ppo":
        venv = SB3VecEnv(cfg.num_envs, env, ctx.device)
        model = PPO("MlpPolicy", venv, n_steps=cfg.n_steps, batch_size=min(cfg.batch_size, cfg.n_steps * cfg.num_envs),
                    n_epochs=cfg.n_epochs, policy_kwargs={"net_arch": list(cfg.net), "log_std_init": cfg.log_std_init},
                    **kw)  # fmt: skip
        steps = cfg.ppo_timesteps
    else:
        venv = SB3VecEnv(cfg.sac_envs, env, ctx.device)
        model = SAC("MlpPolicy", venv, batch_size=cfg.sac_batch_size, gradient_steps=cfg.sac_gradient_steps,
                    learning_starts=cfg.sac_learning_starts, buffer_size=max(10_000, cfg.sac_timesteps),
                    ent_coef=cfg.sac_ent_coef,
                    policy_kwargs={"net_arch": list(cfg.net), "log_std_init": cfg.log_std_init}, **kw)  # fmt: skip
        steps = cfg.sac_timesteps
    venv.seed(int(_WORLD_SEED + _WORLD_STRIDE * seed))  # after the model (SB3 seeds its env with `seed` itself)
    model.set_logger(configure(str(run), ["csv"]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, log_interval=1 if algo == "ppo" else 4)
    wall = time.perf_counter() - t0
    b = venv.venv.batch  # the seeds and episode counters the worlds actually ran
    worlds = {"world_seeds": b.seed_t.cpu().tolist(), "world_episodes": (b.episode + 1).cpu().tolist()}
    model.save(run / "policy.zip")
    venv.close()
    return model, {"timesteps": int(model.num_timesteps), "train_wall_s": wall, "dir": run.name, **worlds}


def _row(name: str, ret: str, overshoot: float, max_overshoot: float, force_error: float, unstable, losses) -> str:
    o = f"{100 * overshoot:.1f} / {100 * max_overshoot:.1f} %"
    return f"| {name} | {ret} | {o} | {force_error:.3f} | {unstable} | {losses} |"


def _table(res: dict) -> str:
    lines = [
        f"Changing-material task ({'known' if res['known'] else 'unknown'} material): {res['heldout_episodes']} "
        "held-out episodes, the same for every method; learned rows: per training seed, then mean ± std over seeds.",
        "",
        "| method | mean return | mean / max overshoot | mean force error (N) | unstable episodes | contact-loss "
        "episodes |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("fixed", "schedule"):
        s = res["baselines"][name]
        lines.append(_row(f"{name} ({res['baseline_labels'][name]})", f"{s['mean_return']:.2f}", s["mean_overshoot"],
                          s["max_overshoot"], s["mean_force_error_N"], s["unstable_episodes"],
                          s["contact_loss_episodes"]))  # fmt: skip
    for algo, runs in res["learned"].items():
        r = np.array([x["heldout"]["mean_return"] for x in runs])
        o = np.array([x["heldout"]["mean_overshoot"] for x in runs])
        mo = max(x["heldout"]["max_overshoot"] for x in runs)
        fe = np.mean([x["heldout"]["mean_force_error_N"] for x in runs])
        un = sum(x["heldout"]["unstable_episodes"] for x in runs)
        cl = sum(x["heldout"]["contact_loss_episodes"] for x in runs)
        for x in runs:
            h = x["heldout"]
            lines.append(_row(f"{algo.upper()} seed {x['seed']}", f"{h['mean_return']:.2f}", h["mean_overshoot"],
                              h["max_overshoot"], h["mean_force_error_N"], h["unstable_episodes"],
                              h["contact_loss_episodes"]))  # fmt: skip
        lines.append(_row(f"**{algo.upper()} ({len(runs)} seeds)**", f"{r.mean():.2f} ± {r.std():.2f}", o.mean(), mo,
                          fe, f"{un} (all seeds)", f"{cl} (all seeds)"))  # fmt: skip
    lines.append("")
    for algo, v in res["verdict"].items():
        lines.append(f"{algo.upper()}: {v}")
    return "\n".join(lines) + "\n"


def _args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke profile")


@command("train adapt", AdaptConfig, add_arguments=_args)
def train_adapt(cfg: AdaptConfig, ctx: RunContext) -> dict:
    """Baselines, training runs and the held-out comparison; returns the summary."""
    from envs._adaptation import run_episodes, task_config
    from envs._plots import plot_adaptation_episode, plot_learning_curves

    cfg = cfg.resolved()
    cfg.validate()
    task = task_config(known=cfg.known)
    base = _baselines(cfg, task, ctx)
    env = _policy_env(cfg, task, base)
    seeds = episode_seeds(cfg)
    held = seeds["heldout"]
    fixed_lp = np.tile(base["fixed"]["log10_params"], (len(held), 1))
    sched_env = dataclasses.replace(task, action_mode="residual", schedule=tuple(tuple(r) for r in
                                    base["schedule"]["schedule"]))  # fmt: skip
    ev = {
        "fixed": run_episodes(dataclasses.replace(task, action_mode="fixed"), held, ctx.device, log_params=fixed_lp,
                              record=True),
        "schedule": run_episodes(sched_env, held, ctx.device, record=True),
        "base": run_episodes(env, held, ctx.device),  # the policy's env with a zero action: its baseline, exactly
    }  # fmt: skip
    learned: dict[str, list] = {}
    traces = {}
    curves = []
    for algo in cfg.algos:
        for seed in cfg.seeds:
            model, info = _train(algo, seed, cfg, env, ctx)
            m = run_episodes(env, held, ctx.device, act=lambda o, mdl=model: mdl.predict(o, deterministic=True)[0],
                             record=seed == cfg.seeds[0])  # fmt: skip
            if seed == cfg.seeds[0]:
                traces[algo] = m
            learned.setdefault(algo, []).append({"seed": seed, **info, "heldout": _summary(m)})
            curves.append((f"{algo.upper()} seed {seed}", ctx.path(info["dir"]) / "progress.csv"))
            log.info("%s seed %d: held-out mean return %.2f", algo, seed, learned[algo][-1]["heldout"]["mean_return"])
    best = max(_summary(ev["fixed"])["mean_return"], _summary(ev["schedule"])["mean_return"])
    verdict = {}
    for algo, runs in learned.items():
        r = [x["heldout"]["mean_return"] for x in runs]
        n_beat = sum(v > best for v in r)
        verdict[algo] = (
            f"{'beats' if n_beat == len(r) else 'does not beat'} both baselines on every seed "
            f"({n_beat}/{len(r)} seeds above the better baseline's {best:.2f}; mean {np.mean(r):.2f})"
        )
    labels = {"fixed": "one set, return-optimized on the task", "schedule": "oracle: the row of the true K_e"}
    res = {
        "known": cfg.known,
        "heldout_episodes": cfg.heldout_episodes,
        "episode_seeds": {"train": seeds["train"].tolist(), "heldout": held.tolist()},
        "baselines": {k: _summary(ev[k]) for k in ("fixed", "schedule")},
        "baseline_labels": labels,
        "policy_base": _summary(ev["base"]),
        "baseline_params": base,
        "learned": learned,
        "verdict": verdict,
        "all_beat_both": all(v.startswith("beats") for v in verdict.values()),
    }
    files = [plot_learning_curves(curves, {k: res["baselines"][k]["mean_return"] for k in ("fixed", "schedule")},
                                  ctx.path("learning_curves.png")).name]  # fmt: skip
    files.append(plot_adaptation_episode(ev["fixed"], ev["schedule"], traces, task.cycle, ctx.path("episode.png")).name)
    table = _table(res)
    atomic_write_text(ctx.path("results.md"), table)
    atomic_write_json(ctx.path("results.json"), res)
    log.info("changing-material task:\n%s", table)
    return {k: res[k] for k in ("known", "baselines", "verdict", "all_beat_both")} | {
        "learned_mean_return": {
            a: float(np.mean([x["heldout"]["mean_return"] for x in runs])) for a, runs in learned.items()
        },
        "policy_base_mean_return": res["policy_base"]["mean_return"],
        "files": sorted([*files, "results.json", "results.md"]),
    }
