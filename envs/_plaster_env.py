"""``cfw/Plastering-v0``: the plastering batch as a gymnasium vector env (one step = one 100 ms pattern).

The agent acts at 10 Hz on top of the loops of :class:`envs.PlasterBatch` (which keep running at their rates):

* ``action_mode="inclination"`` — ``Box(-1, 1, (1,))``: a residual on the inclination reference, ``±3°``;
* ``action_mode="gains"`` — ``Box(-1, 1, (2,))``: the PI's ``kp`` and ``ki`` scaled by ``4**a`` around the
  designed gains.

Observation ``(7,)`` float32: the estimated inclination error (/5°), the estimated shape (Δx/20 mm, Δz/50 mm,
Δφ/50°), the PI's integral (/0.1 rad), the normal force (/10 N) and the episode phase. Reward: minus the true
inclination error in degrees at the end of the step (what an operator would grade), minus 10 for an unstable world.
All worlds share one clock, so every episode has ``duration_s / 0.1`` steps and they truncate together; with
gymnasium's ``next_step`` autoreset the following ``step`` starts a new batch episode (reward 0). Outputs as NumPy
(default) or torch (``output="torch"``), like :class:`envs.ContactImpedanceVectorEnv`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from cfw_learn import check

from ._plaster import PlasterBatch, PlasterConfig

__all__ = ["ACTION_MODES", "PlasteringEnv", "PlasteringVectorEnv"]

ACTION_MODES = ("inclination", "gains")
_RESIDUAL_DEG = 3.0


class PlasteringVectorEnv(gymnasium.vector.VectorEnv):
    """The plastering cell for ``num_envs`` worlds (see the module docstring).

    Args:
        num_envs: worlds.
        config: the cell (default :class:`envs.PlasterConfig`, ``oracle`` estimator).
        device: where the batch runs.
        action_mode: ``inclination`` or ``gains``.
        output: ``numpy`` or ``torch``.
        max_episode_steps: steps per episode (sets ``duration_s = 0.1 · steps``; from the registered spec).
        batch_kwargs: passed to :class:`envs.PlasterBatch` (an ``estimator`` or ``stream`` for ``cnn``).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        config: PlasterConfig | None = None,
        device: str | None = "cpu",
        action_mode: str = "inclination",
        output: str = "numpy",
        max_episode_steps: int | None = None,
        **batch_kwargs: Any,
    ) -> None:
        check(action_mode in ACTION_MODES, "action_mode", action_mode, f"one of {ACTION_MODES}")
        check(output in ("numpy", "torch"), "output", output, "'numpy' or 'torch'")
        cfg = config or PlasterConfig()
        if max_episode_steps is not None:
            check(isinstance(max_episode_steps, int) and max_episode_steps >= 1, "max_episode_steps",
                  max_episode_steps, "an int >= 1")  # fmt: skip
            cfg = dataclasses.replace(cfg, duration_s=0.1 * max_episode_steps)
        self.cfg, self.action_mode, self.output = cfg, action_mode, output
        self.num_envs = num_envs
        self.batch = PlasterBatch(cfg, num_envs, device, **batch_kwargs)
        self.steps = round(cfg.duration_s / 0.1)
        n_act = 1 if action_mode == "inclination" else 2
        self.single_observation_space = gymnasium.spaces.Box(-10.0, 10.0, (7,), np.float32)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._kp0 = self.batch.pi.kp.clone()
        self._ki0 = self.batch.pi.ki.clone()
        self._t = 0
        self._needs_reset = True

    # ------------------------------------------------------------------------------------------ gymnasium
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """New batch episode; ``seed`` seeds world ``i`` with ``seed + i`` (a list seeds each world)."""
        if options:
            raise ValueError(f"options {sorted(options)}: Plastering-v0 takes no reset options")
        b = self.batch
        if seed is not None:
            s = np.asarray(seed if isinstance(seed, list | tuple) else np.arange(self.num_envs) + int(seed))
            check(s.shape == (self.num_envs,), "seed", seed, f"an int or {self.num_envs} ints")
            b.seed_t.copy_(torch.as_tensor(s, dtype=torch.int64))
            from . import _rng

            b.key.copy_(_rng.episode_key(b.seed_t, torch.zeros_like(b.seed_t)))
        b.pi.kp.copy_(self._kp0)
        b.pi.ki.copy_(self._ki0)
        b.set_reference_residual(torch.zeros(self.num_envs, **b.tk))
        b.reset()
        self._t = 0
        self._needs_reset = False
        return self._out(self._obs()), {}

    def step(self, actions):
        """One 100 ms pattern under ``actions`` ``(num_envs, n)`` in ``[-1, 1]`` (clipped)."""
        b = self.batch
        z = torch.zeros(self.num_envs, **b.tk)
        if self._needs_reset:
            obs, _ = self.reset()
            f = torch.zeros(self.num_envs, dtype=torch.bool, device=b.device.torch)
            return obs, self._out(z.float()), self._out(f), self._out(f), {}
        a = torch.as_tensor(np.asarray(actions) if not isinstance(actions, torch.Tensor) else actions)
        a = torch.nan_to_num(a.to(**b.tk), nan=0.0).reshape(self.num_envs, -1).clamp(-1, 1)
        if self.action_mode == "inclination":
            b.set_reference_residual(torch.deg2rad(_RESIDUAL_DEG * a[:, 0]))
        else:
            b.pi.kp.copy_(self._kp0 * 4.0 ** a[:, 0])
            b.pi.ki.copy_(self._ki0 * 4.0 ** a[:, 1])
        b.step_pattern()
        self._t += 1
        err = (b.true_inclination_deg() - self.cfg.inclination_deg).abs()
        reward = torch.where(b.unstable, torch.full_like(err, -10.0), -torch.nan_to_num(err, nan=10.0))
        trunc = torch.full((self.num_envs,), self._t >= self.steps, dtype=torch.bool, device=b.device.torch)
        term = torch.zeros_like(trunc)
        self._needs_reset = bool(self._t >= self.steps)
        return self._out(self._obs()), self._out(reward.float()), self._out(term), self._out(trunc), {}

    # ------------------------------------------------------------------------------------------ helpers
    def _obs(self) -> torch.Tensor:
        b = self.batch
        est = torch.rad2deg(b._theta_mount) - b.shape_est[:, 2] - self.cfg.inclination_deg
        sh = b.shape_est / torch.tensor([20.0, 50.0, 50.0], **b.tk)
        cols = [est[:, None] / 5.0, sh, b.pi.integral[:, None] / 0.1, b.normal_n[:, None] / 10.0,
                torch.full_like(est[:, None], self._t / max(1, self.steps))]  # fmt: skip
        return torch.nan_to_num(torch.cat(cols, -1)).clamp(-10, 10).float()

    def _out(self, t: torch.Tensor):
        return t if self.output == "torch" else t.cpu().numpy()


class PlasteringEnv(gymnasium.Env):
    """One world of :class:`PlasteringVectorEnv` as a ``gymnasium.Env`` (NumPy, for ``gymnasium.make``)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: PlasterConfig | None = None,
        device: str | None = "cpu",
        action_mode: str = "inclination",
        **batch_kwargs: Any,
    ) -> None:
        self._v = PlasteringVectorEnv(1, config, device, action_mode, "numpy", **batch_kwargs)
        self.observation_space = self._v.single_observation_space
        self.action_space = self._v.single_action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """New episode (``seed``: the world's seed)."""
        super().reset(seed=seed)
        obs, info = self._v.reset(seed=seed, options=options)
        return obs[0], info

    def step(self, action):
        """One 100 ms pattern."""
        obs, r, term, trunc, info = self._v.step(np.asarray(action, np.float32)[None])
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), info
