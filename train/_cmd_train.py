"""``cfw train ppo``: SB3 PPO learns a variable-impedance policy on the batched contact env.

``--evaluate`` then compares the policy with the best fixed parameters of ``cfw tune impedance`` (its
``results.json`` via ``--tune-results``, or a quick tuning run) on held-out stiffnesses: same 0→20 N step
episodes, same noise seeds. ``--model FILE`` evaluates a saved policy without training.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cfw_learn import Config, atomic_write_json, atomic_write_text, check
from envs import PARAM_NAMES, ContactEnvConfig

from ._command import RunContext, command
from ._ppo_report import _table

log = logging.getLogger(__name__)


def _train_env() -> ContactEnvConfig:
    return ContactEnvConfig(action_mode="variable", profile="step")


@dataclass
class TrainPPOConfig(Config):
    """``cfw train ppo`` options.

    Attributes:
        quick: CPU smoke profile (16 worlds, 4096 steps, 2 held-out stiffnesses, 1 seed).
        num_envs: Worlds of the vector env.
        total_timesteps: PPO environment steps.
        n_steps: Rollout length per world per update.
        batch_size: Minibatch size.
        n_epochs: Epochs per update.
        learning_rate: Adam step size.
        gamma: Discount.
        net: Hidden layer sizes of policy and value networks.
        log_std_init: Initial log standard deviation of the Gaussian policy (−2: σ ≈ 0.14 in action units,
            so the impedance does not jump across its whole range every 4 ms at the start).
        residual: Residual policy (``action_mode="residual"``): the action adjusts, per cycle, the gain schedule
            built from the tuned sets (:func:`envs._policy_eval.gain_schedule`); a zero action is the schedule.
            Off: the action sets the parameters directly (``env.action_mode``).
        residual_scale: Action units of parameter change per unit of residual action.
        schedule_points: Log-spaced stiffnesses of the schedule over ``env.environment.stiffness``.
        schedule_seeds: Selection episodes per schedule point and candidate set.
        seed: Seed of env and PPO.
        policy_device: Torch device of the policy (``cpu`` is fastest for small MLPs).
        evaluate: Compare with the best fixed parameters on ``heldout_stiffness`` after training.
        model: A saved policy (``.zip``) to evaluate instead of training.
        tune_results: ``results.json`` of ``cfw tune impedance`` (default: run a quick tuning).
        heldout_stiffness: Evaluation stiffnesses (N/m), none of them in the tuning list.
        eval_seeds: Episodes per held-out stiffness.
        env: Training env config (variable impedance).
    """

    quick: bool = False
    num_envs: int = 256
    total_timesteps: int = 5_000_000
    n_steps: int = 250
    batch_size: int = 8000
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.99
    net: tuple[int, ...] = (64, 64)
    log_std_init: float = -2.0
    residual: bool = True
    residual_scale: float = 0.25
    schedule_points: int = 17
    schedule_seeds: int = 2
    seed: int = 0
    policy_device: str = "cpu"
    evaluate: bool = False
    model: str = ""
    tune_results: str = ""
    heldout_stiffness: tuple[float, ...] = (2e3, 2e4, 2e5, 2e6, 5e6)
    eval_seeds: int = 4
    env: ContactEnvConfig = field(default_factory=_train_env)

    def resolved(self) -> TrainPPOConfig:
        """The config with the ``quick`` profile applied to the fields still at their defaults."""
        if not self.quick:
            return self
        quick = {"num_envs": 16, "total_timesteps": 4096, "n_steps": 64, "batch_size": 256, "n_epochs": 2,
                 "heldout_stiffness": (2e3, 2e6), "eval_seeds": 1, "schedule_points": 5,
                 "schedule_seeds": 1}  # fmt: skip
        default = TrainPPOConfig()
        return dataclasses.replace(
            self, quick=False, **{k: v for k, v in quick.items() if getattr(self, k) == getattr(default, k)}
        )

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        ints = ("num_envs", "total_timesteps", "n_steps", "batch_size", "n_epochs", "eval_seeds", "schedule_points")
        for k in (*ints, "schedule_seeds"):
            v = getattr(self, k)
            check(isinstance(v, int) and v >= 1, k, v, "an integer >= 1")
        check(self.residual_scale > 0, "residual_scale", self.residual_scale, "> 0")
        check(self.learning_rate > 0, "learning_rate", self.learning_rate, "> 0")
        check(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        check(len(self.net) >= 1 and all(n >= 1 for n in self.net), "net", self.net, "hidden sizes >= 1")
        check(all(k > 0 for k in self.heldout_stiffness), "heldout_stiffness", self.heldout_stiffness, "> 0 N/m")
        check(not self.model or Path(self.model).is_file(), "model", self.model, "an existing .zip file or ''")
        check(
            not self.tune_results or Path(self.tune_results).is_file(),
            "tune_results",
            self.tune_results,
            "an existing results.json or ''",
        )


def _args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke profile")
    p.add_argument("--evaluate", dest="cfg_evaluate", action="store_const", const=True, default=None,
                   help="compare with the best fixed parameters on held-out stiffnesses")  # fmt: skip
    p.add_argument("--model", dest="cfg_model", default=None, metavar="ZIP", help="evaluate a saved policy")
    p.add_argument("--tune-results", dest="cfg_tune_results", default=None, metavar="JSON",
                   help="results.json of cfw tune impedance")  # fmt: skip


def _tune_rows(cfg: TrainPPOConfig, ctx: RunContext) -> list[dict]:
    if cfg.tune_results:
        data = json.loads(Path(cfg.tune_results).read_text())
        return data["tune"]["per_stiffness"]
    from envs._tuning import TuneConfig, tune_impedance

    log.info("no --tune-results given: running a quick impedance tuning for the fixed baseline")
    res = tune_impedance(TuneConfig(quick=True), ctx.device, progress=not ctx.json)
    atomic_write_json(ctx.path("tune_quick.json"), res)
    return res["per_stiffness"]


@command("train ppo", TrainPPOConfig, add_arguments=_args)
def train_ppo(cfg: TrainPPOConfig, ctx: RunContext) -> dict:
    """Train (or load) the policy and optionally evaluate it; returns the metrics."""
    from stable_baselines3 import PPO

    from envs import SB3VecEnv

    cfg = cfg.resolved()
    out: dict = {}
    rows = _tune_rows(cfg, ctx) if cfg.evaluate or cfg.model or cfg.residual else []
    env = _policy_env(cfg, rows, ctx)
    if cfg.model:
        model = PPO.load(cfg.model, device=cfg.policy_device)
        out["model"] = cfg.model
    else:
        venv = SB3VecEnv(cfg.num_envs, env, ctx.device, seed=cfg.seed)
        model = PPO(
            "MlpPolicy",
            venv,
            n_steps=cfg.n_steps,
            batch_size=min(cfg.batch_size, cfg.n_steps * cfg.num_envs),
            n_epochs=cfg.n_epochs,
            learning_rate=cfg.learning_rate,
            gamma=cfg.gamma,
            policy_kwargs={"net_arch": list(cfg.net), "log_std_init": cfg.log_std_init},
            seed=cfg.seed,
            device=cfg.policy_device,
            verbose=0,
        )
        from stable_baselines3.common.logger import configure

        model.set_logger(configure(str(ctx.path("sb3")), ["csv"]))  # progress.csv next to the outputs
        t0 = time.perf_counter()
        model.learn(total_timesteps=cfg.total_timesteps, progress_bar=not ctx.json and _has_rich())
        wall = time.perf_counter() - t0
        path = ctx.path("ppo_policy.zip")
        model.save(path)
        ep = [e["r"] for e in model.ep_info_buffer]
        out.update(
            model=str(path),
            timesteps=int(model.num_timesteps),
            train_wall_s=wall,
            env_steps_per_s=model.num_timesteps / wall,
            last_mean_episode_return=float(np.mean(ep)) if ep else None,
        )
        venv.close()
        from envs._plots import plot_learning_curve

        plot_learning_curve(ctx.path("sb3") / "progress.csv", ctx.path("learning_curve.png"))
        log.info(
            "PPO: %d steps in %.1f s, mean episode return %s",
            model.num_timesteps,
            wall,
            out["last_mean_episode_return"],
        )
    if cfg.evaluate or cfg.model:
        from envs._policy_eval import compare_with_fixed

        def act(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

        ev = compare_with_fixed(env, act, rows, np.asarray(cfg.heldout_stiffness, float), cfg.eval_seeds, ctx.device)
        table = _table(ev)
        from envs._plots import plot_policy_vs_fixed

        plot_policy_vs_fixed(ev, env.cycle, ctx.path("evaluation.png"))
        atomic_write_text(ctx.path("evaluation.md"), table)
        atomic_write_json(ctx.path("evaluation.json"), ev)
        log.info("evaluation:\n%s", table)
        out["evaluation"] = {k: v for k, v in ev.items() if not k.startswith("force")}
    return out


def _policy_env(cfg: TrainPPOConfig, rows: list[dict], ctx: RunContext) -> ContactEnvConfig:
    """The env the policy acts in: ``cfg.env``, or with ``residual`` its residual mode around the gain schedule.

    A new schedule is written to ``schedule.json`` beside the policy; ``--model`` reads the one beside its file.
    """
    if not cfg.residual:
        return cfg.env
    if cfg.model:
        path = Path(cfg.model).with_name("schedule.json")
        if not path.is_file():
            raise ValueError(f"model {cfg.model!r} is a residual policy: expected its schedule.json at {path}")
        schedule = tuple(tuple(r) for r in json.loads(path.read_text())["schedule"])
    else:
        from envs._policy_eval import gain_schedule

        schedule = gain_schedule(cfg.env, rows, cfg.schedule_points, cfg.schedule_seeds, ctx.device, cfg.seed + 999)
        atomic_write_json(ctx.path("schedule.json"), {"columns": ["log10_env_stiffness", *PARAM_NAMES],
                                                      "schedule": [list(r) for r in schedule]})  # fmt: skip
    env = dataclasses.replace(cfg.env, action_mode="residual", schedule=schedule, residual_scale=cfg.residual_scale)
    env.validate()
    return env


def _has_rich() -> bool:
    try:
        import rich  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True
