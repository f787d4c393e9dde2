"""``gymnasium.vector.VectorEnv`` of the contact task: all worlds in one batch on the device.

Two output modes (``output=``):

* ``"numpy"`` (default, what gymnasium's vector wrappers expect): observations ``(B, 12)`` float32,
  rewards ``(B,)`` float32, terminations/truncations ``(B,)`` bool and every info value as NumPy arrays on
  the host, in the NumPy spaces, with one device→host copy per step (the infos included).
* ``"torch"``: the same values as torch tensors on the env's device, with no host copy (GPU training loops).

Actions may be a NumPy array or a torch tensor (any device) in both modes. Autoreset is explicit
(``metadata["autoreset_mode"]``, from ``ContactEnvConfig.autoreset_mode``):

* ``next_step`` (default, gymnasium's default): a world that terminated or truncated is reset on the
  following ``step``, which ignores its action and returns reward 0 and no termination.
* ``same_step``: the world is reset inside the same ``step``; the returned observation is the first of the
  new episode, the last one is in ``infos["final_obs"]`` (rows valid where ``infos["_final_obs"]``), its
  episode metrics in ``infos["final_info"]``.

Seeding: ``reset(seed=s)`` seeds world ``i`` with ``s + i`` (a list seeds each world), exactly as a
:class:`~envs.ContactImpedanceEnv` seeded with ``s + i`` — the two produce the same trajectories.
``reset(options=...)``: see :func:`reset_overrides`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from cfw_learn import Device

from ._config import ContactEnvConfig
from ._core import OBS_NAMES, ContactBatch

__all__ = [
    "ContactImpedanceVectorEnv",
    "OUTPUTS",
    "RESET_OPTIONS",
    "env_config",
    "make_spaces",
    "reset_overrides",
    "set_torch_threads",
]

log = logging.getLogger(__name__)

OUTPUTS = ("numpy", "torch")
RESET_OPTIONS = ("env_stiffness", "target_force", "reset_mask")
"""Keys of ``reset(options=...)``; ``reset_mask`` only for the vector env."""


def make_spaces(cfg: ContactEnvConfig) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
    """Single-world ``(observation_space, action_space)``: ``Box(-10, 10, (12,))`` and ``Box(-1, 1, (5,))``."""
    obs = gymnasium.spaces.Box(-10.0, 10.0, (len(OBS_NAMES),), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (5,), np.float32)
    return obs, act


def env_config(config: ContactEnvConfig | None, overrides: dict, max_episode_steps: int | None) -> ContactEnvConfig:
    """The env's config: ``config`` (default :class:`ContactEnvConfig`) with top-level ``overrides``.

    ``max_episode_steps`` (what ``gymnasium.make_vec`` passes from the registered spec) sets
    ``episode_seconds = max_episode_steps * cycle`` unless the episode length was given explicitly (a
    ``config`` or an ``episode_seconds`` override), where the two must agree.

    Raises:
        ValueError: a bad ``max_episode_steps`` or one that disagrees with an explicit episode length.
    """
    cfg = dataclasses.replace(config or ContactEnvConfig(), **overrides)
    if max_episode_steps is None:
        return cfg
    n = max_episode_steps
    if not (isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1):
        raise ValueError(f"max_episode_steps = {n!r}: expected an integer >= 1 (cycles of {cfg.cycle} s)")
    if config is None and "episode_seconds" not in overrides:
        return dataclasses.replace(cfg, episode_seconds=int(n) * cfg.cycle)
    if cfg.max_steps != n:
        raise ValueError(
            f"max_episode_steps = {n} disagrees with episode_seconds = {cfg.episode_seconds} s "
            f"({cfg.max_steps} cycles of {cfg.cycle} s); gymnasium.make_vec passes the registered spec's "
            f"max_episode_steps unless given: pass max_episode_steps={cfg.max_steps} as well"
        )
    return cfg


def set_torch_threads(n: int | None, device: Device, who: str) -> None:
    """``torch.set_num_threads(n)`` (process-wide) for an env on the CPU, logged when it changes the setting.

    One env step is a few hundred small torch ops: on a shared CPU, torch's default of one intra-op thread per
    core makes the threads wait on each other (several times slower than one thread). ``None`` leaves torch's
    setting; a CUDA env leaves it too.
    """
    if n is None:
        return
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise ValueError(f"torch_threads = {n!r}: expected an integer >= 1 or None (keep torch's setting)")
    if device.is_cuda or torch.get_num_threads() == n:
        return
    log.info("%s: torch.set_num_threads(%d) (process-wide; torch_threads=None keeps torch's setting)", who, n)
    torch.set_num_threads(n)


def _per_world(name: str, value, n: int, lo: float, hi: float, unit: str) -> np.ndarray:
    """A scalar or ``(n,)`` option value as ``(n,)`` float64, each finite and in ``(lo, hi)``."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"options[{name!r}] = {value!r}: expected a number or {n} numbers ({unit})") from None
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"options[{name!r}] has shape {a.shape}: expected a number or shape ({n},) ({unit})")
    bad = ~(np.isfinite(a) & (a > lo) & (a < hi))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"options[{name!r}][{i}] = {float(a[i])!r}: expected a finite value in ({lo:g}, {hi:g}) {unit}"
        )
    return a


def reset_overrides(options: dict | None, cfg: ContactEnvConfig, n: int, vector: bool, device: torch.device):
    """Validate ``reset(options=...)``; returns ``(reset_mask, env_stiffness, target_force)`` tensors or ``None``.

    Keys (all optional):

    * ``"env_stiffness"``: ``K_e`` of the episodes this reset starts (N/m, > 0, finite): a number, or one
      per world ``(B,)`` in the vector env (entries of worlds not reset are ignored). Any stiffness: it need
      not lie in ``environment.stiffness`` (the observation's scale is fixed, see docs/ENVS.md).
    * ``"target_force"``: the target force of those episodes (N, in ``(0, reward.force_limit)``), likewise.
    * ``"reset_mask"`` (vector env): ``(B,)`` bool NumPy array (or tensor), the worlds to reset (gymnasium's
      partial reset); the others keep their episode and are returned unchanged.

    The values apply to the episodes started by this call; later autoresets draw from the world's stream again
    (for every episode use ``environment.stiffness = (K, K)`` / ``target_force = (F, F)``).

    Raises:
        TypeError: ``options`` is not a dict, or a value of the wrong type.
        ValueError: an unknown key, a wrong shape, or a value out of range (naming key, world and range).
    """
    if options is None:
        return None, None, None
    if not isinstance(options, dict):
        raise TypeError(f"options = {options!r}: expected a dict with keys from {RESET_OPTIONS} or None")
    allowed = RESET_OPTIONS if vector else RESET_OPTIONS[:2]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"options has unknown keys {unknown}: expected keys from {allowed}")
    mask = None
    if "reset_mask" in options:
        m = options["reset_mask"]
        m = m.detach().cpu().numpy() if isinstance(m, torch.Tensor) else m
        if not (isinstance(m, np.ndarray) and m.dtype == np.bool_ and m.shape == (n,)):
            got = f"{type(m).__name__} {getattr(m, 'dtype', '')} {getattr(m, 'shape', '')}".strip()
            raise ValueError(f"options['reset_mask'] = {got}: expected a bool array of shape ({n},)")
        if not m.any():
            raise ValueError("options['reset_mask'] selects no world: expected at least one True")
        mask = torch.as_tensor(m, device=device)
    out = [mask]
    limits = {"env_stiffness": (0.0, math.inf, "N/m"), "target_force": (0.0, cfg.reward.force_limit, "N")}
    for key, (lo, hi, unit) in limits.items():
        v = options.get(key)
        out.append(None if v is None else torch.as_tensor(_per_world(key, v, n, lo, hi, unit), device=device))
    return tuple(out)


def _host(tree: dict) -> dict:
    """The tensors ``(B, ...)`` of a nested dict as NumPy arrays of their dtypes, with one device→host copy."""
    leaves: list[torch.Tensor] = []

    def collect(x):
        for v in x.values():
            if isinstance(v, dict):
                collect(v)
            elif isinstance(v, torch.Tensor):
                leaves.append(v)

    collect(tree)
    if not leaves:
        return tree
    B = leaves[0].shape[0]
    flat = torch.cat([t.reshape(B, -1).double() for t in leaves], 1).cpu().numpy()  # float64 holds every value
    parts, col = iter(leaves), 0

    def rebuild(x):
        nonlocal col
        out = {}
        for k, v in x.items():
            if isinstance(v, dict):
                out[k] = rebuild(v)
            elif isinstance(v, torch.Tensor):
                t = next(parts)
                w = t[0].numel() if t.ndim > 1 else 1
                dtype = torch.empty(0, dtype=t.dtype).numpy().dtype
                out[k] = flat[:, col : col + w].reshape(t.shape).astype(dtype)
                col += w
            else:
                out[k] = v
        return out

    return rebuild(tree)


class ContactImpedanceVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` worlds of ``cfw/ContactImpedance-v0`` stepped as one batch (see the module docstring).

    Args:
        num_envs: Number of worlds.
        config: Env config (default :class:`ContactEnvConfig`).
        device: ``auto|cpu|cuda[:N]``.
        output: ``"numpy"`` (default) or ``"torch"`` (tensors on ``device``).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns one image per world).
        max_episode_steps: Episode length in cycles (``gymnasium.make_vec`` passes the spec's; see
            :func:`env_config`).
        torch_threads: On the CPU, ``torch.set_num_threads`` (process-wide, logged) to this (default 1; see
            :func:`set_torch_threads`); ``None`` keeps torch's setting.
        render_size: ``(width, height)`` of rendered images (pixels).
        **overrides: Top-level config fields to replace (e.g. ``plant="mujoco"``).
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: ContactEnvConfig | None = None,
        device: str | Device | None = "cpu",
        *,
        output: str = "numpy",
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        torch_threads: int | None = 1,
        render_size: tuple[int, int] = (480, 480),
        **overrides: Any,
    ):
        if output not in OUTPUTS:
            raise ValueError(f"output = {output!r}: expected one of {OUTPUTS}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}: expected None or 'rgb_array'")
        cfg = env_config(config, overrides, max_episode_steps)
        self.batch = ContactBatch(cfg, num_envs, device)
        self.config = cfg
        self.num_envs = num_envs
        self.device = self.batch.device
        self.output = output
        set_torch_threads(torch_threads, self.device, type(self).__name__)
        mode = AutoresetMode.SAME_STEP if cfg.autoreset_mode == "same_step" else AutoresetMode.NEXT_STEP
        self.metadata = {"autoreset_mode": mode, "render_modes": ["rgb_array"], "render_fps": round(1 / cfg.cycle)}
        self.render_mode = render_mode
        self.single_observation_space, self.single_action_space = make_spaces(cfg)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._pending = torch.zeros(num_envs, dtype=torch.bool, device=self.device.torch)
        self._started = False
        self._renderer = None
        if render_mode == "rgb_array":
            from ._render import SceneRenderer

            self._renderer = SceneRenderer(self.batch, *render_size)

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every world (or those of ``options["reset_mask"]``); returns ``(obs (B, 12), infos)``.

        Args:
            seed: ``int`` (world ``i`` gets ``seed + i``), a list of one seed per world, or ``None`` (keep the
                streams; a first reset without seed draws one from :attr:`np_random`). With a ``reset_mask``
                only the masked worlds are re-seeded.
            options: See :func:`reset_overrides` (``env_stiffness``, ``target_force``, ``reset_mask``).

        Returns:
            Observations, and ``infos`` with ``env_stiffness`` (N/m) and ``target_force`` (N) of every world
            (``_env_stiffness``/``_target_force``: the worlds reset by this call).
        """
        B, b = self.num_envs, self.batch
        mask, K, F = reset_overrides(options, self.config, B, True, self.device.torch)
        if mask is not None and not self._started and not bool(mask.all()):
            raise ValueError("options['reset_mask'] on the first reset: expected every world (all True)")
        if seed is not None:
            seeds = [seed + i for i in range(B)] if isinstance(seed, int | np.integer) else list(seed)
            if len(seeds) != B:
                raise ValueError(f"seed has {len(seeds)} entries: expected one per world ({B})")
            self._np_random, _ = gymnasium.utils.seeding.np_random(int(seeds[0]))
            b.seed(seeds, mask if self._started else None)
        elif not self._started:
            s = int(self.np_random.integers(0, 2**62))
            b.seed([s + i for i in range(B)])
        self._started = True
        if mask is None:
            self._pending.zero_()
        else:
            self._pending &= ~mask
        obs = b.reset(mask, K, F)
        done = torch.ones(B, dtype=torch.bool, device=self.device.torch) if mask is None else mask
        infos = {
            "env_stiffness": b.env_stiffness.clone(),
            "_env_stiffness": done.clone(),
            "target_force": b.F_target.clone(),
            "_target_force": done.clone(),
        }
        if self.output == "numpy":
            h = _host({"obs": obs, "infos": infos})
            return h["obs"], h["infos"]
        return obs, infos

    def step(self, actions):
        """One cycle of every world; returns ``(obs, rewards, terminations, truncations, infos)``."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rew, term, trunc, infos = self._step(actions)
        if self.output == "torch":
            return obs, rew, term, trunc, infos
        h = _host({"obs": obs, "rew": rew, "term": term, "trunc": trunc, "infos": infos})  # one copy
        return h["obs"], h["rew"], h["term"], h["trunc"], h["infos"]

    def _step(self, actions):
        """The step on the device (torch tensors)."""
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

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One ``(H, W, 3)`` uint8 image of the MuJoCo scene per world (``render_mode="rgb_array"``), else ``None``."""
        if self._renderer is None:
            return None
        return tuple(self._renderer.render(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        """Release the renderer and the plant's resources."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        close = getattr(self.batch.plant, "close", None)
        if close is not None:
            close()

    # -- extras for tuning ----------------------------------------------------------------------------
    def metrics(self) -> dict[str, torch.Tensor]:
        """Per-world metrics of the current episodes (see :meth:`ContactBatch.metrics`)."""
        return self.batch.metrics()
