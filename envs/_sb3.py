"""stable-baselines3 ``VecEnv`` adapter of the batched contact env (the only module that imports SB3).

SB3 wants NumPy arrays and a list of info dicts with same-step autoreset. The adapter runs the vector env in
``same_step`` mode with NumPy output (one device→host copy per step, the final observations and episode
metrics included). Done worlds get ``info["terminal_observation"]``,
``info["TimeLimit.truncated"]`` (truncated and not terminated, as SB3's ``TimeLimit`` handling expects) and
``info["episode"] = {"r", "l", "t"}`` (so SB3 logs episode returns without a ``VecMonitor``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from cfw_learn import Device

from ._config import ContactEnvConfig
from ._vector import ContactImpedanceVectorEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """``num_envs`` worlds as an SB3 ``VecEnv`` (see the module docstring).

    Args:
        num_envs: Number of worlds.
        config: Env config (its ``autoreset_mode`` is forced to ``same_step``).
        device: Where the worlds run (``cpu`` or ``cuda``); the policy may live elsewhere.
        seed: Seed of the first reset (world ``i`` gets ``seed + i``); ``None`` draws one.
        torch_threads: See :class:`~envs.ContactImpedanceVectorEnv` (default 1 on the CPU; ``None`` keeps
            torch's setting).
        **overrides: Top-level config fields to replace.
    """

    def __init__(
        self,
        num_envs: int,
        config: ContactEnvConfig | None = None,
        device: str | Device | None = "cpu",
        seed: int | None = None,
        torch_threads: int | None = 1,
        **overrides: Any,
    ):
        cfg = dataclasses.replace(config or ContactEnvConfig(), **overrides, autoreset_mode="same_step")
        self.venv = ContactImpedanceVectorEnv(num_envs, cfg, device, output="numpy", torch_threads=torch_threads)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._first_seed = seed
        self._actions: np.ndarray | None = None
        self._t0 = time.time()

    # -- VecEnv API -------------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Reset all worlds (seeds from :meth:`seed` if set); returns observations ``(B, 12)``."""
        seed = self._seeds[0] if self._seeds[0] is not None else self._first_seed
        self._first_seed = None
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions ``(B, 5)``."""
        self._actions = np.asarray(actions)

    def step_wait(self):
        """Step; returns ``(obs, rewards, dones, infos)``."""
        obs, rew, term, trunc, infos = self.venv.step(self._actions)
        dones = term | trunc
        infos_list: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final, fi = infos["final_obs"], infos["final_info"]
            elapsed = round(time.time() - self._t0, 6)
            for i in np.flatnonzero(dones):
                infos_list[i] = {
                    "terminal_observation": final[i].copy(),
                    "TimeLimit.truncated": bool(trunc[i] and not term[i]),
                    "episode": {"r": float(fi["return"][i]), "l": int(fi["steps"][i]), "t": elapsed},
                }
        return obs, rew, dones, infos_list

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the (shared) vector env, once per selected world."""
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute on the shared vector env (all worlds share one object)."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call a method of the shared vector env once per selected world."""
        fn = getattr(self.venv, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """No gymnasium wrappers are involved."""
        return [False for _ in self._get_indices(indices)]
