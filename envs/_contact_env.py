"""``cfw/ContactImpedance-v0``: the single-world ``gymnasium.Env`` (numpy in, numpy out).

The compliant KR10 presses its tool on an environment (1e3–1e7 N/m), must reach and hold a desired force
(step, ramp or sine) while its desired pose moves along the surface. The action sets the impedance of the
normal axis; see docs/ENVS.md for observation, action, reward, termination and the two plants.

It is a batch of one world of :class:`~envs._core.ContactBatch` (the same code as the vector env), so a
vector env seeded with ``s`` equals single envs seeded with ``s + i``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import numpy as np

from cfw_learn import Device

from ._config import ContactEnvConfig
from ._core import OBS_NAMES, ContactBatch
from ._vector import make_spaces

__all__ = ["ContactImpedanceEnv"]


class ContactImpedanceEnv(gymnasium.Env):
    """One world of the contact task.

    Args:
        config: Env config (default :class:`ContactEnvConfig`).
        device: ``auto|cpu|cuda[:N]`` (default CPU: one world gains nothing from a GPU).
        render_mode: Not supported (``None``); use :mod:`cfw_learn.viz` on the recorded signals.
        **overrides: Top-level config fields to replace (``plant="mujoco"``, ``action_mode="variable"`` …).

    Attributes:
        obs_names: Names of the observation entries.
    """

    metadata = {"render_modes": []}
    obs_names = OBS_NAMES

    def __init__(
        self,
        config: ContactEnvConfig | None = None,
        device: str | Device | None = "cpu",
        render_mode: str | None = None,
        **overrides: Any,
    ):
        if render_mode is not None:
            raise ValueError(f"render_mode = {render_mode!r}: expected None (no rendering)")
        self.config = dataclasses.replace(config or ContactEnvConfig(), **overrides)
        self.batch = ContactBatch(self.config, 1, device)
        self.observation_space, self.action_space = make_spaces(self.config)
        self.render_mode = None
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; returns ``(obs (12,) float32, info)``.

        ``seed`` fixes the world's random stream (environment stiffness, target force, sensor noise); later
        resets without a seed continue it with the next episode.
        """
        super().reset(seed=seed)
        if seed is not None:
            self.batch.seed([int(seed)])
            self._seeded = True
        elif not self._seeded:
            self.batch.seed([int(self.np_random.integers(0, 2**62))])
            self._seeded = True
        obs = self.batch.reset()
        return obs[0].cpu().numpy(), self._info()

    def step(self, action):
        """One 4 ms cycle; returns ``(obs, reward, terminated, truncated, info)``.

        Raises:
            ValueError: a NaN/inf action with ``invalid_action="raise"`` (default), or a wrong shape.
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}: expected {self.action_space.shape}")
        obs, rew, term, trunc = self.batch.step(a[None])
        return obs[0].cpu().numpy(), float(rew[0]), bool(term[0]), bool(trunc[0]), self._info()

    def _info(self) -> dict[str, Any]:
        b = self.batch
        m = {k: v[0].item() for k, v in b.metrics().items()}
        m["contact_force"] = float(b.F_true[0])
        m["force_ref"] = float(b.force_reference(b.t.double() * self.config.cycle)[0])
        m["invalid_action"] = int(b.invalid[0])
        m["log_params"] = b.log_params[0].cpu().numpy().copy()
        return m

    def close(self) -> None:
        """Release the plant's resources."""
        close = getattr(self.batch.plant, "close", None)
        if close is not None:
            close()
