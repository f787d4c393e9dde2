"""Gymnasium conventions of cfw/ContactImpedance-v0: NumPy output and gymnasium's vector wrappers, the torch mode,
``reset(options=...)``, a fixed stiffness scale in the observation, ``max_episode_steps``, lazy SB3, torch threads,
the rendering error without a display (the images: ``test_envs_gym_render.py``).

The wrapper tests run each wrapper stack on the vector env and check it against a NumPy re-computation of
gymnasium's definitions from the raw stream (tapped below the wrappers), and against the env's own episode
accounting (``ContactBatch.metrics``: float64 returns and cycle counts on the device).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.wrappers import vector as vw

import envs
from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv

STEPS = 50  # cycles per episode of the short config
# log10 (K_r, ζ, m, k_p, k_d) that is stable from 1e3 to 1e7 N/m (the 3e6 N/m tuned set of docs/ENVS.md)
STABLE = np.log10([1.39e3, 87.5, 312.0, 1.28, 1.4e-6])


def _short(**kw) -> ContactEnvConfig:
    return dataclasses.replace(ContactEnvConfig(), episode_seconds=STEPS * 0.004, **kw)


def _stable_action(env) -> np.ndarray:
    space = env.unwrapped.batch.space
    return space.to_action(torch.as_tensor(STABLE)).numpy().astype(np.float32)


class _Tap(VectorWrapper):
    """Records the raw outputs of the env below the wrappers under test (and the env's own episode metrics)."""

    def __init__(self, env):
        super().__init__(env)
        self.obs, self.rew, self.term, self.trunc, self.ret, self.len = [], [], [], [], [], []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.obs.append(obs.copy())
        return obs, info

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        for lst, x in zip((self.obs, self.rew, self.term, self.trunc), (obs, rew, term, trunc), strict=True):
            lst.append(x.copy())
        m = self.env.unwrapped.metrics()  # before the next step's autoreset (next_step) / after it (same_step)
        if "final_info" in info:
            m = {k: np.where(info["_final_info"], info["final_info"][k], m[k].numpy()) for k in ("return", "steps")}
        self.ret.append(np.asarray(m["return"], float).copy())
        self.len.append(np.asarray(m["steps"]).copy())
        return obs, rew, term, trunc, info


def _rollout(autoreset: str, stack, steps: int = 130, B: int = 4, seed: int = 3):
    """Random fixed-mode actions (≈ 70 % of episodes end unstable, the rest truncate) through ``stack(env)``."""
    env = ContactImpedanceVectorEnv(B, _short(autoreset_mode=autoreset, invalid_action="clip"))
    tap = _Tap(env)
    top = stack(tap)
    top.reset(seed=seed)
    rng = np.random.default_rng(seed)
    outs = []
    for _ in range(steps):
        outs.append(top.step(rng.uniform(-1, 1, (B, 5)).astype(np.float32)))
    return tap, top, outs


def _stats_then_norms(env):
    return vw.NormalizeReward(vw.NormalizeObservation(vw.RecordEpisodeStatistics(env)), gamma=0.9)


@pytest.fixture(scope="module")
def next_step_run():
    return _rollout("next_step", _stats_then_norms)


@pytest.fixture(scope="module")
def same_step_run():
    return _rollout("same_step", lambda e: vw.NormalizeReward(vw.RecordEpisodeStatistics(e), gamma=0.9))


# -- NumPy output ------------------------------------------------------------------------------------------
def test_numpy_output_is_in_the_spaces_and_equals_torch_output():
    B, cfg = 3, _short(action_mode="variable", invalid_action="clip", autoreset_mode="same_step")
    vn, vt = ContactImpedanceVectorEnv(B, cfg), ContactImpedanceVectorEnv(B, cfg, output="torch")
    on, info_n = vn.reset(seed=8)
    ot, info_t = vt.reset(seed=8)
    assert isinstance(on, np.ndarray) and on.dtype == np.float32 and vn.observation_space.contains(on)
    np.testing.assert_array_equal(on, ot.numpy())
    np.testing.assert_array_equal(info_n["env_stiffness"], info_t["env_stiffness"].numpy())
    rng = np.random.default_rng(1)
    ends = 0
    for _ in range(60):
        a = rng.uniform(-1.5, 1.5, (B, 5)).astype(np.float32)
        on, rn, ten, trn, info_n = vn.step(a)
        ot, rt, tet, trt, info_t = vt.step(torch.as_tensor(a))
        assert vn.observation_space.contains(on), on
        assert rn.dtype == np.float32 and rn.shape == (B,) and ten.dtype == np.bool_ and trn.dtype == np.bool_
        for x, y in ((on, ot), (rn, rt), (ten, tet), (trn, trt)):
            np.testing.assert_array_equal(x, y.numpy())  # one packed copy, bit-exact
        assert set(info_n) == set(info_t)
        if "final_obs" in info_n:
            ends += int(info_n["_final_obs"].sum())
            np.testing.assert_array_equal(info_n["final_obs"], info_t["final_obs"].numpy())
            for k, v in info_t["final_info"].items():
                assert isinstance(info_n["final_info"][k], np.ndarray)
                np.testing.assert_array_equal(info_n["final_info"][k], v.numpy())
    assert ends >= 3, "episode ends were exercised"


def test_bad_output_mode_names_it():
    with pytest.raises(ValueError, match="output = 'jax'"):
        ContactImpedanceVectorEnv(2, output="jax")


# -- gymnasium's vector wrappers -----------------------------------------------------------------------------
def _episodes_from_definition(tap, same_step: bool):
    """(step, world, return, length) of every episode that ended, recounted in NumPy from the raw stream.

    Gymnasium's definition: ``next_step`` — the step after a done is the autoreset step and belongs to no
    episode; ``same_step`` — every step belongs to an episode.
    """
    rew, term, trunc = np.array(tap.rew, float), np.array(tap.term), np.array(tap.trunc)
    B = rew.shape[1]
    ret, length, prev, out = np.zeros(B), np.zeros(B, int), np.zeros(B, bool), []
    for k in range(len(rew)):
        live = np.ones(B, bool) if same_step else ~prev
        if not same_step:
            ret[prev], length[prev] = 0.0, 0
        ret[live] += rew[k, live]
        length[live] += 1
        done = term[k] | trunc[k]
        out += [(k, i, ret[i], length[i]) for i in np.flatnonzero(done)]
        if same_step:
            ret[done], length[done] = 0.0, 0
        prev = done
    return out


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_record_episode_statistics_equals_recount_and_env_metrics(mode, next_step_run, same_step_run):
    tap, top, outs = next_step_run if mode == "next_step" else same_step_run
    ref = _episodes_from_definition(tap, same_step=mode == "same_step")
    assert len(ref) >= 8 and any(tap.trunc[k][i] for k, i, *_ in ref) and any(tap.term[k][i] for k, i, *_ in ref)
    stats = top.env if mode == "same_step" else top.env.env  # RecordEpisodeStatistics
    assert isinstance(stats, vw.RecordEpisodeStatistics)
    for k, i, r, n in ref:
        info = outs[k][4]
        assert info["_episode"][i], (k, i)
        assert info["episode"]["l"][i] == n == tap.len[k][i], (k, i)  # env's own cycle count
        np.testing.assert_allclose(info["episode"]["r"][i], r, rtol=1e-12, err_msg=f"return step {k} world {i}")
        np.testing.assert_allclose(r, tap.ret[k][i], rtol=1e-5, atol=1e-4, err_msg="float32 rewards vs env return")
        if tap.trunc[k][i]:
            assert n == STEPS
    assert stats.episode_count == len(ref)
    np.testing.assert_allclose(list(stats.return_queue), [r for *_, r, _ in ref][-100:], rtol=1e-12)
    assert list(stats.length_queue) == [n for *_, n in ref][-100:]


def _running(prior_count: float, x: np.ndarray):
    """Mean and variance of ``x`` merged with gymnasium's ``RunningMeanStd`` prior (mean 0, var 1)."""
    n, m, v = len(x), x.mean(0), x.var(0)
    tot = prior_count + n
    mean = n * m / tot
    var = (prior_count * 1.0 + n * v + m**2 * prior_count * n / tot) / tot
    return mean, var


def test_normalize_observation_has_gymnasiums_running_moments(next_step_run):
    tap, top, outs = next_step_run
    norm = top.env
    assert isinstance(norm, vw.NormalizeObservation)
    raw = np.array(tap.obs, float)  # (1 + steps, B, 12): reset, then every step
    for k in (0, 1, 17, len(outs) - 1):
        mean, var = _running(1e-4, raw[: k + 2].reshape(-1, raw.shape[-1]))
        expect = (raw[k + 1] - mean) / np.sqrt(var + 1e-8)
        np.testing.assert_allclose(outs[k][0], expect, rtol=1e-4, atol=2e-3, err_msg=f"normalized obs step {k}")
    mean, var = _running(1e-4, raw.reshape(-1, raw.shape[-1]))
    np.testing.assert_allclose(norm.obs_rms.mean, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.obs_rms.var, var, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_normalize_reward_matches_gymnasiums_definition(mode, next_step_run, same_step_run):
    tap, top, outs = next_step_run if mode == "next_step" else same_step_run
    assert isinstance(top, vw.NormalizeReward)
    gamma, B = 0.9, tap.rew[0].shape[0]
    acc, prev, seen = np.zeros(B), np.zeros(B, bool), []
    for k, (r, te, tr) in enumerate(zip(tap.rew, tap.term, tap.trunc, strict=True)):
        live = np.ones(B, bool) if mode == "same_step" else ~prev
        acc[live] = acc[live] * gamma * (1 - te[live]) + r[live]
        seen.append(acc[live].copy())
        _, var = _running(1e-4, np.concatenate(seen))
        np.testing.assert_allclose(outs[k][1], r / np.sqrt(var + 1e-8), rtol=1e-5, err_msg=f"reward step {k}")
        prev = te | tr
        if mode == "same_step":
            acc[prev] = 0.0
    np.testing.assert_allclose(top.return_rms.var, var, rtol=1e-5)


def test_normalize_observation_needs_next_step_autoreset():
    """Why ``next_step`` is the default: gymnasium's NormalizeObservation refuses ``same_step``."""
    NormalizeObservation = vw.NormalizeObservation
    NormalizeObservation(ContactImpedanceVectorEnv(2))
    with pytest.raises(ValueError, match="NEXT_STEP"):
        NormalizeObservation(ContactImpedanceVectorEnv(2, autoreset_mode="same_step"))


def test_rescale_action_and_dict_info_to_list():
    B = 2
    base = ContactImpedanceVectorEnv(B, _short(autoreset_mode="same_step"))
    env = vw.DictInfoToList(vw.RescaleAction(base, np.float32(0.0), np.float32(1.0)))
    env.reset(seed=0)
    _, _, _, _, infos = env.step(np.full((B, 5), 0.25, np.float32))  # [0, 1] → [-1, 1]: 0.25 → -0.5
    assert isinstance(infos, list) and len(infos) == B
    lo, hi = base.batch.space.lo.numpy(), base.batch.space.hi.numpy()
    np.testing.assert_allclose(base.batch.log_params.numpy(), np.tile(lo + 0.25 * (hi - lo), (B, 1)), atol=1e-6)
    for _ in range(STEPS):
        _, _, te, tr, infos = env.step(np.full((B, 5), 0.25, np.float32))
        if (te | tr).any():
            break
    i = int(np.flatnonzero(te | tr)[0])
    assert infos[i]["final_info"]["steps"] == base.batch.cfg.max_steps or infos[i]["final_info"]["unstable"]
    assert infos[i]["final_obs"].shape == (len(envs.OBS_NAMES),)


# -- reset(options=...) ----------------------------------------------------------------------------------------
def test_single_env_reset_options_set_stiffness_and_target():
    env = ContactImpedanceEnv(_short(target_force=(5.0, 20.0)))
    obs, info = env.reset(seed=2, options={"env_stiffness": 3.3e4, "target_force": 12.5})
    assert info["env_stiffness"] == 3.3e4 and info["target_force"] == 12.5
    assert env.batch.plant.K_e[0].item() == 3.3e4  # the plant was re-discretized at that stiffness
    assert obs[6] == pytest.approx((math.log10(3.3e4) - 5.0) / 2.0, abs=1e-6)
    assert obs[2] == pytest.approx(12.5 / 20.0, abs=1e-6)  # force_ref / F_scale (the config's upper target)


def test_reset_options_episode_equals_the_pinned_batch_and_later_resets_draw_again():
    env = ContactImpedanceEnv(_short())
    obs, _ = env.reset(seed=2, options={"env_stiffness": 3.3e4})
    ref = envs.ContactBatch(_short(), 1)  # the tuning path: a pinned stiffness, same seed
    ref.seed([2])
    ref.pin(env_stiffness=[3.3e4])
    np.testing.assert_array_equal(ref.reset()[0].numpy(), obs)
    a = _stable_action(env)
    for _ in range(30):
        o, r, *_ = env.step(a)
        o_ref, r_ref, *_ = ref.step(a[None])
        np.testing.assert_array_equal(o, o_ref[0].numpy())
        assert r == r_ref[0].item()
    _, info2 = env.reset()  # no options: episode 1 of seed 2's stream, as in an env that never had options
    fresh = ContactImpedanceEnv(_short())
    _, info0 = fresh.reset(seed=2)
    _, info3 = fresh.reset()
    assert info2["env_stiffness"] == info3["env_stiffness"] != 3.3e4
    assert info0["env_stiffness"] != 3.3e4


def test_vector_reset_options_per_world_and_partial_reset():
    B = 4
    v = ContactImpedanceVectorEnv(B, _short())
    K = np.array([1e3, 2e4, 5e5, 8e6])
    _, info = v.reset(seed=0, options={"env_stiffness": K, "target_force": 15.0})
    np.testing.assert_array_equal(info["env_stiffness"], K)
    np.testing.assert_array_equal(info["target_force"], np.full(B, 15.0))
    np.testing.assert_array_equal(v.batch.plant.K_e.numpy(), K)
    a = np.tile(_stable_action(v), (B, 1))
    for _ in range(5):
        obs, *_ = v.step(a)
    np.testing.assert_allclose(obs[:, 6], (np.log10(K) - 5.0) / 2.0, atol=1e-6)
    mask = np.array([False, True, False, True])
    obs2, info2 = v.reset(options={"reset_mask": mask, "env_stiffness": 7e3})
    np.testing.assert_array_equal(info2["_env_stiffness"], mask)
    np.testing.assert_array_equal(info2["env_stiffness"], np.where(mask, 7e3, K))
    np.testing.assert_array_equal(obs2[~mask], obs[~mask])  # untouched worlds keep their episode
    np.testing.assert_array_equal(obs2[mask, 5], 0.0)  # reset worlds start at t = 0
    np.testing.assert_array_equal(v.batch.t.numpy(), np.where(mask, 0, 5))
    # a seed with a mask re-seeds only the masked worlds: world i starts episode 0 of seed 10 + i
    before = v.batch.seed_t.numpy().copy()
    _, info3 = v.reset(seed=10, options={"reset_mask": mask})
    np.testing.assert_array_equal(v.batch.seed_t.numpy(), np.where(mask, 10 + np.arange(B), before))
    for i in np.flatnonzero(mask):
        _, ref = ContactImpedanceEnv(_short()).reset(seed=10 + int(i))
        assert info3["env_stiffness"][i] == ref["env_stiffness"], i


@pytest.mark.parametrize(
    "options, err, match",
    [
        ({"stiffness": 1e4}, ValueError, r"unknown keys \['stiffness'\]"),
        ({"env_stiffness": -1.0}, ValueError, r"options\['env_stiffness'\]\[0\] = -1.0"),
        ({"env_stiffness": float("nan")}, ValueError, r"env_stiffness.*finite"),
        ({"env_stiffness": [1e4, 2e4, 3e4]}, ValueError, r"shape \(3,\).*\(2,\)"),
        ({"env_stiffness": "soft"}, TypeError, "env_stiffness"),
        ({"target_force": 150.0}, ValueError, r"target_force.*\(0, 100\) N"),
        ({"target_force": [10.0, 0.0]}, ValueError, r"target_force'\]\[1\] = 0.0"),
        ({"reset_mask": [True, False]}, ValueError, "reset_mask.*bool array"),
        ({"reset_mask": np.zeros(2, bool)}, ValueError, "selects no world"),
        ("env_stiffness=1e4", TypeError, "expected a dict"),
    ],
)
def test_bad_reset_options_are_named(options, err, match):
    v = ContactImpedanceVectorEnv(2, _short())
    v.reset(seed=0)
    with pytest.raises(err, match=match):
        v.reset(options=options)


def test_single_env_rejects_reset_mask_and_vectors():
    env = ContactImpedanceEnv(_short())
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(options={"reset_mask": np.ones(1, bool)})
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.reset(options={"env_stiffness": [1e4, 2e4]})


# -- the stiffness observation has a fixed scale -----------------------------------------------------------------
@pytest.mark.parametrize("k", [1e3, 1e5, 3e6, 1e7])
def test_pinned_stiffness_range_is_observed_on_the_fixed_scale(k):
    env = ContactImpedanceEnv(_short(), environment=dataclasses.replace(ContactEnvConfig().environment,
                                                                        stiffness=(k, k)))  # fmt: skip
    obs, info = env.reset(seed=0)
    assert info["env_stiffness"] == pytest.approx(k, rel=1e-12)
    assert obs[6] == pytest.approx((math.log10(k) - 5.0) / 2.0, abs=1e-6)  # not 0 (which reads as 1e5 N/m)


def test_stiffness_observation_is_the_same_in_every_range():
    narrow = dataclasses.replace(ContactEnvConfig().environment, stiffness=(1e4, 1e6))
    v = ContactImpedanceVectorEnv(8, _short(environment=narrow))
    obs, info = v.reset(seed=5)
    assert np.all((info["env_stiffness"] >= 1e4) & (info["env_stiffness"] <= 1e6))
    np.testing.assert_allclose(obs[:, 6], (np.log10(info["env_stiffness"]) - 5.0) / 2.0, atol=1e-6)


# -- max_episode_steps -------------------------------------------------------------------------------------------
def test_spec_max_episode_steps_is_the_episode_length():
    spec = gym.spec(envs.ENV_ID)
    assert spec.max_episode_steps == ContactEnvConfig().max_steps == 250
    env = gym.make(envs.ENV_ID)
    assert env.spec.max_episode_steps == 250
    env.reset(seed=0, options={"env_stiffness": 1e5})
    a = _stable_action(env)
    for k in range(1, 251):
        _, _, te, tr, _ = env.step(a)
        assert not te and tr == (k == 250), k


def test_make_vec_passes_max_episode_steps():
    v = gym.make_vec(envs.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=20)
    assert v.unwrapped.config.max_steps == 20
    v.reset(seed=0, options={"env_stiffness": 1e5})
    a = np.tile(_stable_action(v), (2, 1))
    trunc = [v.step(a)[3] for _ in range(20)]
    assert not np.any(trunc[:19]) and np.all(trunc[19])
    kw = {"num_envs": 2, "vectorization_mode": "vector_entry_point"}
    v2 = gym.make_vec(envs.ENV_ID, **kw, config=_short(), max_episode_steps=STEPS)
    assert v2.unwrapped.config.max_steps == STEPS  # a config's episode length, consistent with the kwarg
    with pytest.raises(ValueError, match=r"max_episode_steps = 250 disagrees with episode_seconds = 0.2 s"):
        gym.make_vec(envs.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", episode_seconds=0.2)
    with pytest.raises(ValueError, match="max_episode_steps = 0"):
        ContactImpedanceVectorEnv(2, max_episode_steps=0)


# -- imports and threads -----------------------------------------------------------------------------------------
_FRESH = (
    "import sys, gymnasium as gym, envs\n"
    "env = gym.make(envs.ENV_ID); env.reset(seed=0)\n"
    "v = gym.make_vec(envs.ENV_ID, num_envs=2, vectorization_mode='vector_entry_point'); v.reset(seed=0)\n"
    "print('sb3 after envs:', 'stable_baselines3' in sys.modules)\n"
    "try:\n"
    "    envs.ContactImpedanceEnv(render_mode='rgb_array')\n"
    "except RuntimeError as e:\n"
    "    print('render error:', e)\n"
    "from envs import SB3VecEnv\n"
    "print('sb3 after SB3VecEnv:', 'stable_baselines3' in sys.modules, SB3VecEnv.__module__)\n"
)


@pytest.fixture(scope="module")
def fresh_interpreter() -> str:
    """stdout of :data:`_FRESH` in a new interpreter with MuJoCo's default OpenGL backend (glfw) and no display."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    env.update(MUJOCO_GL="glfw", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _FRESH], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_import_envs_does_not_import_stable_baselines3(fresh_interpreter):
    assert "sb3 after envs: False" in fresh_interpreter, fresh_interpreter
    assert "sb3 after SB3VecEnv: True envs._sb3" in fresh_interpreter, fresh_interpreter


def test_render_without_a_display_names_the_backend(fresh_interpreter):
    """glfw (MuJoCo's default backend) needs a display: the env says so and names the headless backends."""
    line = next((x for x in fresh_interpreter.splitlines() if x.startswith("render error:")), "")
    for part in ("render_mode='rgb_array'", "MUJOCO_GL='glfw'", "MUJOCO_GL=egl", "MUJOCO_GL=osmesa"):
        assert part in line, (part, fresh_interpreter)


def test_torch_threads_option(caplog):
    n0 = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with caplog.at_level(logging.INFO, logger="envs._vector"):
            ContactImpedanceVectorEnv(1, _short())
        assert torch.get_num_threads() == 1
        assert any("torch.set_num_threads(1)" in r.getMessage() for r in caplog.records)
        torch.set_num_threads(2)
        ContactImpedanceEnv(_short(), torch_threads=None)
        assert torch.get_num_threads() == 2
        for bad in (0, 1.5, True):
            with pytest.raises(ValueError, match="torch_threads"):
                ContactImpedanceEnv(_short(), torch_threads=bad)
    finally:
        torch.set_num_threads(n0)


def test_vector_env_metadata():
    v = ContactImpedanceVectorEnv(2)
    assert v.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert v.metadata["render_fps"] == 250 and v.render_mode is None and v.render() is None
    with pytest.raises(ValueError, match="render_mode = 'human'"):
        ContactImpedanceVectorEnv(2, render_mode="human")
