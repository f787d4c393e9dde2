"""envs — gymnasium environments around the compliant KR10, batched on the device.

Public API (see docs/ENVS.md):

* :class:`ContactImpedanceEnv` — ``cfw/ContactImpedance-v0`` (registered with gymnasium on import):
  press the tool against an environment of 1e3–1e7 N/m, reach and hold a desired force while following a
  path; the action sets the normal-axis impedance (stiffness, damping ratio, virtual mass, PD gains).
* ``cfw/ChangingMaterial-v0``: the same env with two material changes per episode (docs/ENVS.md,
  ``envs._adaptation.task_config``).
* :class:`ContactImpedanceVectorEnv` — the same task for ``num_envs`` worlds as one batch on the device
  (``gymnasium.vector.VectorEnv``, explicit autoreset mode); NumPy outputs (default) or torch tensors.
* :class:`SB3VecEnv` — stable-baselines3 adapter (one device→host copy per step); stable-baselines3 is
  imported only when it is first used (``import envs`` does not import it).
* :class:`ContactEnvConfig` and its parts; :data:`PARAM_NAMES`, :data:`OBS_NAMES`.
* Tuning: :func:`tune_impedance` (grid + CEM over thousands of worlds), :func:`stability_map`,
  :func:`evaluate_params`; the loop model :func:`sampled_kf_max` / :func:`stable_intervals` (root locus of
  the sampled force loop), :func:`loop_step_response`, :func:`loop_poles`.
* Sharding (docs/SCALE.md): :class:`ShardedEvaluate` — :func:`evaluate_params` cut into shards of any size with
  the same per-world numbers; :class:`PinnedWorlds` — the warm worker of one shard runner; :func:`local_map`.
* :func:`demo_step` — the small tuning sweep of ``cfw demo``.
"""

import gymnasium as _gym

from ._config import (
    PARAM_NAMES,
    ContactEnvConfig,
    EnvironmentConfig,
    ImpedanceBounds,
    LateralConfig,
    MujocoConfig,
    RewardConfig,
    SensorConfig,
    ServoConfig,
    default_config,
)
from ._contact_env import ContactImpedanceEnv
from ._core import OBS_NAMES, ContactBatch
from ._demo import demo_step
from ._loop_model import LoopCase, loop_poles, loop_step_response, sampled_kf_max, stable_intervals
from ._params import ImpedanceSpace
from ._plaster import PlasterBatch, PlasterConfig, episode_metrics
from ._plaster import summarize as plaster_summary
from ._plaster_env import PlasteringEnv, PlasteringVectorEnv
from ._shard import PinnedWorlds, ShardedEvaluate, chunk_worlds, local_map
from ._tuning import TuneConfig, evaluate_params, stability_map, tune_impedance
from ._vector import ContactImpedanceVectorEnv

ENV_ID = "cfw/ContactImpedance-v0"

if ENV_ID not in _gym.registry:
    _gym.register(
        id=ENV_ID,
        entry_point="envs._contact_env:ContactImpedanceEnv",
        vector_entry_point="envs._vector:ContactImpedanceVectorEnv",
        max_episode_steps=ContactEnvConfig().max_steps,  # the default 1 s episode; the env also truncates itself
    )

ADAPT_ENV_ID = "cfw/ChangingMaterial-v0"

if ADAPT_ENV_ID not in _gym.registry:
    from ._adaptation import TASK_SECONDS, task_config

    _gym.register(
        id=ADAPT_ENV_ID,
        entry_point="envs._contact_env:ContactImpedanceEnv",
        vector_entry_point="envs._vector:ContactImpedanceVectorEnv",
        max_episode_steps=round(TASK_SECONDS / ContactEnvConfig().cycle),
        kwargs={"config": task_config()},  # two material changes per episode, the material not observed
    )

PLASTER_ENV_ID = "cfw/Plastering-v0"

if PLASTER_ENV_ID not in _gym.registry:
    _gym.register(
        id=PLASTER_ENV_ID,
        entry_point="envs._plaster_env:PlasteringEnv",
        vector_entry_point="envs._plaster_env:PlasteringVectorEnv",
        max_episode_steps=200,
    )


def __getattr__(name: str):
    """``envs.SB3VecEnv`` on first use: the adapter (and stable-baselines3) is imported only then."""
    if name == "SB3VecEnv":
        from ._sb3 import SB3VecEnv

        return SB3VecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ADAPT_ENV_ID",
    "ENV_ID",
    "PLASTER_ENV_ID",
    "OBS_NAMES",
    "PARAM_NAMES",
    "ContactBatch",
    "ContactEnvConfig",
    "ContactImpedanceEnv",
    "ContactImpedanceVectorEnv",
    "EnvironmentConfig",
    "ImpedanceBounds",
    "ImpedanceSpace",
    "LateralConfig",
    "LoopCase",
    "MujocoConfig",
    "PlasterBatch",
    "PlasterConfig",
    "PlasteringEnv",
    "PlasteringVectorEnv",
    "PinnedWorlds",
    "RewardConfig",
    "SB3VecEnv",
    "SensorConfig",
    "ServoConfig",
    "ShardedEvaluate",
    "TuneConfig",
    "default_config",
    "chunk_worlds",
    "episode_metrics",
    "local_map",
    "plaster_summary",
    "demo_step",
    "evaluate_params",
    "loop_poles",
    "loop_step_response",
    "sampled_kf_max",
    "stability_map",
    "stable_intervals",
    "tune_impedance",
]
