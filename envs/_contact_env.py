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
from ._vector import make_spaces, reset_overrides, set_torch_threads

__all__ = ["ContactImpedanceEnv"]


class ContactImpedanceEnv(gymnasium.Env):
    """One world of the contact task.

    Args:
        config: Env config (default :class:`ContactEnvConfig`).
        device: ``auto|cpu|cuda[:N]`` (default CPU: one world gains nothing from a GPU).
        render_mode: ``None`` or ``"rgb_array"``: :meth:`render` returns the MuJoCo scene as an
            ``(H, W, 3)`` uint8 image (needs an OpenGL backend, see :mod:`envs._render`).
        torch_threads: On the CPU, ``torch.set_num_threads`` (process-wide, logged) to this (default 1); ``None``
            keeps torch's setting.
        render_size: ``(width, height)`` of rendered images (pixels).
        **overrides: Top-level config fields to replace (``plant="mujoco"``, ``action_mode="variable"`` …).

    Attributes:
        obs_names: Names of the observation entries.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 250}
    obs_names = OBS_NAMES

    def __init__(
        self,
        config: ContactEnvConfig | None = None,
        device: str | Device | None = "cpu",
        render_mode: str | None = None,
        *,
        torch_threads: int | None = 1,
        render_size: tuple[int, int] = (480, 480),
        **overrides: Any,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}: expected None or 'rgb_array'")
        self.config = dataclasses.replace(config or ContactEnvConfig(), **overrides)
        self.batch = ContactBatch(self.config, 1, device)
        set_torch_threads(torch_threads, self.batch.device, type(self).__name__)
        self.observation_space, self.action_space = make_spaces(self.config)
        self.metadata = {**self.metadata, "render_fps": round(1 / self.config.cycle)}
        self.render_mode = render_mode
        self._renderer = None
        if render_mode == "rgb_array":
            from ._render import SceneRenderer

            self._renderer = SceneRenderer(self.batch, *render_size)
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; returns ``(obs (12,) float32, info)``.

        ``seed`` fixes the world's random stream (environment stiffness, target force, sensor noise); later
        resets without a seed continue it with the next episode. ``options``: ``{"env_stiffness": N/m,
        "target_force": N}`` (either optional) replace this episode's draws (see
        :func:`envs._vector.reset_overrides`).
        """
        super().reset(seed=seed)
        _, K, F = reset_overrides(options, self.config, 1, False, self.batch.device.torch)
        if seed is not None:
            self.batch.seed([int(seed)])
            self._seeded = True
        elif not self._seeded:
            self.batch.seed([int(self.np_random.integers(0, 2**62))])
            self._seeded = True
        obs = self.batch.reset(None, K, F)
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

    def render(self) -> np.ndarray | None:
        """The MuJoCo scene ``(H, W, 3)`` uint8 with ``render_mode="rgb_array"``, else ``None``."""
        return None if self._renderer is None else self._renderer.render(0)

    def _info(self) -> dict[str, Any]:
        b = self.batch
        m = {k: v[0].item() for k, v in b.metrics().items()}
        m["contact_force"] = float(b.F_true[0])
        m["force_ref"] = float(b.force_reference(b.t.double() * self.config.cycle)[0])
        m["target_force"] = float(b.F_target[0])
        m["invalid_action"] = int(b.invalid[0])
        m["log_params"] = b.log_params[0].cpu().numpy().copy()
        return m

    def close(self) -> None:
        """Release the renderer and the plant's resources."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        close = getattr(self.batch.plant, "close", None)
        if close is not None:
            close()
