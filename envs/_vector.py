"""``gymnasium.vector.VectorEnv`` of the contact task: all worlds in one batch on the device.

Observations, rewards and flags are torch tensors on the env's device (no host copies); actions may be a
torch tensor (any device) or an array. Autoreset is explicit (``metadata["autoreset_mode"]``):

* ``same_step`` (default): a world that terminates or truncates is reset inside the same ``step``; the
  returned observation is the first of the new episode, the last one is in ``infos["final_obs"]`` (rows
  valid where ``infos["_final_obs"]``), its episode metrics in ``infos["final_info"]``.
* ``next_step`` (gymnasium's default): the world is reset on the following ``step``, which ignores its
  action and returns reward 0 and no termination.

Seeding: ``reset(seed=s)`` seeds world ``i`` with ``s + i`` (a list seeds each world), exactly as a
:class:`~envs.ContactImpedanceEnv` seeded with ``s + i`` — the two produce the same trajectories.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from cfw_learn import Device

from ._config import ContactEnvConfig
from ._core import OBS_NAMES, ContactBatch

__all__ = ["ContactImpedanceVectorEnv", "make_spaces"]

log = logging.getLogger(__name__)


def make_spaces(cfg: ContactEnvConfig) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
    """Single-world ``(observation_space, action_space)``: ``Box(-10, 10, (12,))`` and ``Box(-1, 1, (5,))``."""
    obs = gymnasium.spaces.Box(-10.0, 10.0, (len(OBS_NAMES),), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (5,), np.float32)
    return obs, act


class ContactImpedanceVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` worlds of ``cfw/ContactImpedance-v0`` stepped as one batch (see the module docstring).

    Args:
        num_envs: Number of worlds.
        config: Env config (default :class:`ContactEnvConfig`).
        device: ``auto|cpu|cuda[:N]``.
        **overrides: Top-level config fields to replace (e.g. ``plant="mujoco"``).
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: ContactEnvConfig | None = None,
        device: str | Device | None = "cpu",
        **overrides: Any,
    ):
        import dataclasses

        cfg = dataclasses.replace(config or ContactEnvConfig(), **overrides)
        self.batch = ContactBatch(cfg, num_envs, device)
        self.config = cfg
        self.num_envs = num_envs
        self.device = self.batch.device
        mode = AutoresetMode.SAME_STEP if cfg.autoreset_mode == "same_step" else AutoresetMode.NEXT_STEP
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.render_mode = None
        self.single_observation_space, self.single_action_space = make_spaces(cfg)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._pending = torch.zeros(num_envs, dtype=torch.bool, device=self.device.torch)
        self._started = False

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every world; returns ``(obs (B, 12) tensor, infos)``.

        Args:
            seed: ``int`` (world ``i`` gets ``seed + i``), a list of one seed per world, or ``None`` (keep the
                streams; a first reset without seed draws one from :attr:`np_random`).
            options: Unused.
        """
        B = self.num_envs
        if seed is not None:
            seeds = [seed + i for i in range(B)] if isinstance(seed, int | np.integer) else list(seed)
            if len(seeds) != B:
                raise ValueError(f"seed has {len(seeds)} entries: expected one per world ({B})")
            self._np_random, _ = gymnasium.utils.seeding.np_random(int(seeds[0]))
            self.batch.seed(seeds)
        elif not self._started:
            s = int(self.np_random.integers(0, 2**62))
            self.batch.seed([s + i for i in range(B)])
        self._started = True
        self._pending.zero_()
        obs = self.batch.reset()
        return obs, {}

    def step(self, actions):
        """One cycle of every world; returns ``(obs, rewards, terminations, truncations, infos)`` tensors."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        b = self.batch
        obs, rew, term, trunc = b.step(actions)
        infos: dict[str, Any] = {}
        done = term | trunc
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
            if bool(done.any()):
                infos["final_obs"] = obs.clone()
                infos["_final_obs"] = done.clone()
                infos["final_info"] = {k: v.clone() for k, v in b.metrics().items()}
                infos["_final_info"] = done.clone()
                obs = torch.where(done[:, None], b.reset(done), obs)
        else:
            pend = self._pending
            if bool(pend.any()):
                obs = torch.where(pend[:, None], b.reset(pend), obs)
                zero = torch.zeros_like(rew)
                rew = torch.where(pend, zero, rew)
                term, trunc = term & ~pend, trunc & ~pend
            self._pending.copy_(term | trunc)
        return obs, rew.to(torch.float32), term, trunc, infos

    def close_extras(self, **kwargs: Any) -> None:
        """Release the plant's resources."""
        close = getattr(self.batch.plant, "close", None)
        if close is not None:
            close()

    # -- extras for tuning ----------------------------------------------------------------------------
    def metrics(self) -> dict[str, torch.Tensor]:
        """Per-world metrics of the current episodes (see :meth:`ContactBatch.metrics`)."""
        return self.batch.metrics()
