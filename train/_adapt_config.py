"""``cfw train adapt``'s config and the seeds of its episode sets (:mod:`train._cmd_train_adapt`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cfw_learn import Config, check

ALGOS = ("ppo", "sac")


@dataclass
class AdaptConfig(Config):
    """``cfw train adapt`` options (the ``quick`` profile is a CPU smoke run).

    Attributes:
        quick: 8 worlds, a few thousand steps, one seed, small baselines: checks the pipeline, not the result.
        known: The material's ``log10 K_e`` observed (the policy around the schedule) or not (around the fixed set).
        algos: ``ppo`` and/or ``sac``.
        seeds: Training seeds (one run per algorithm and seed).
        ppo_timesteps: PPO environment steps per run.
        sac_timesteps: SAC environment steps per run.
        num_envs: Worlds of the PPO vector env.
        sac_envs: Worlds of the SAC vector env.
        residual_scale: Action units of parameter change per unit of residual action.
        log_std_init: Initial log standard deviation of the policies (both algorithms).
        n_steps: PPO rollout length per world.
        batch_size: PPO minibatch size.
        n_epochs: PPO epochs per update.
        learning_rate: Adam step size (both).
        gamma: Discount (both).
        net: Hidden layers of the actor and critic networks.
        sac_batch_size: SAC minibatch size.
        sac_gradient_steps: SAC gradient steps per vector-env step.
        sac_learning_starts: SAC steps of random actions before learning.
        sac_ent_coef: SAC entropy coefficient (``"auto_<init>"``: learned from ``init``; a small start keeps the
            residual near its base while the critic learns).
        train_episodes: Episodes of the task the fixed set is optimized on.
        heldout_episodes: Held-out evaluation episodes.
        schedule_knots: Knots of the oracle schedule (log-spaced stiffnesses; ``log10 [b, M, T_d]`` linear between).
        baselines: A ``baselines.json`` of an earlier run to reuse ('' computes them).
        policy_device: Torch device of the networks (``cpu`` is fastest for small MLPs).
    """

    quick: bool = False
    known: bool = False
    algos: tuple[str, ...] = ALGOS
    seeds: tuple[int, ...] = (0, 1, 2)
    ppo_timesteps: int = 1_000_000
    sac_timesteps: int = 150_000
    num_envs: int = 128
    sac_envs: int = 32
    residual_scale: float = 0.25
    log_std_init: float = -2.0
    n_steps: int = 125
    batch_size: int = 4000
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.99
    net: tuple[int, ...] = (64, 64)
    sac_batch_size: int = 256
    sac_gradient_steps: int = 4
    sac_learning_starts: int = 2000
    sac_ent_coef: str = "auto_0.01"
    train_episodes: int = 32
    heldout_episodes: int = 64
    schedule_knots: int = 5
    baselines: str = ""
    policy_device: str = "cpu"

    def resolved(self) -> AdaptConfig:
        """The config with the ``quick`` profile applied to the fields still at their defaults."""
        if not self.quick:
            return self
        quick = {"seeds": (0,), "ppo_timesteps": 2000, "sac_timesteps": 600, "num_envs": 8, "sac_envs": 4,
                 "n_steps": 50, "batch_size": 200, "n_epochs": 2, "sac_learning_starts": 100, "sac_gradient_steps": 1,
                 "train_episodes": 4, "heldout_episodes": 6}  # fmt: skip
        d = AdaptConfig()
        return dataclasses.replace(
            self, quick=False, **{k: v for k, v in quick.items() if getattr(self, k) == getattr(d, k)}
        )

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        check(len(self.algos) >= 1 and all(a in ALGOS for a in self.algos), "algos", self.algos, f"a subset of {ALGOS}")
        check(len(self.seeds) >= 1 and len(set(self.seeds)) == len(self.seeds), "seeds", self.seeds,
              "distinct training seeds")  # fmt: skip
        for k in (
            "ppo_timesteps",
            "sac_timesteps",
            "num_envs",
            "sac_envs",
            "n_steps",
            "batch_size",
            "n_epochs",
            "sac_batch_size",
            "sac_gradient_steps",
            "sac_learning_starts",
            "train_episodes",
            "heldout_episodes",
        ):
            v = getattr(self, k)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, k, v, "an integer >= 1")
        check(isinstance(self.schedule_knots, int) and self.schedule_knots >= 2, "schedule_knots", self.schedule_knots,
              "an integer >= 2")  # fmt: skip
        check(0 < self.residual_scale <= 1, "residual_scale", self.residual_scale, "in (0, 1]")
        check(self.learning_rate > 0, "learning_rate", self.learning_rate, "> 0")
        check(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        check(not self.baselines or Path(self.baselines).is_file(), "baselines", self.baselines,
              "an existing baselines.json or ''")  # fmt: skip
        # the seed ranges of episode_seeds stay disjoint
        check(all(isinstance(s, int) and s >= 0 for s in self.seeds), "seeds", self.seeds, "integers >= 0")
        for k, n in (("train_episodes", self.train_episodes), ("heldout_episodes", self.heldout_episodes)):
            check(n <= _TRAIN_SEED, k, n, f"<= {_TRAIN_SEED}")
        for k in ("num_envs", "sac_envs"):
            check(getattr(self, k) <= _WORLD_STRIDE, k, getattr(self, k), f"<= {_WORLD_STRIDE}")


# Episode seeds (an episode is a pure function of its world's seed and episode counter, envs._rng), in disjoint
# ranges: the baselines' training episodes (episode 0 of seeds 500 000 + i), the held-out episodes (episode 0 of
# seeds 10⁶ + i) and the policies' training worlds (seeds 2·10⁶ + 10⁵·seed + i, their episodes 0, 1, 2, …).
_TRAIN_SEED, _HELDOUT_SEED, _WORLD_SEED, _WORLD_STRIDE = 500_000, 1_000_000, 2_000_000, 100_000


def episode_seeds(cfg: AdaptConfig) -> dict:
    """The seeds of every episode set: ``train`` (baselines), ``heldout`` and per training seed its worlds' seeds."""
    return {
        "train": _TRAIN_SEED + np.arange(cfg.train_episodes),
        "heldout": _HELDOUT_SEED + np.arange(cfg.heldout_episodes),
        "worlds": {s: _WORLD_SEED + _WORLD_STRIDE * s + np.arange(max(cfg.num_envs, cfg.sac_envs)) for s in cfg.seeds},
    }
