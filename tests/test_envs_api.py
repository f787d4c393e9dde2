"""cfw/ContactImpedance-v0: gymnasium API, vector env == single envs, seeding, bad actions, SB3."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import envs
from controllers import ComplianceConfig
from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv, SB3VecEnv


def _short(**kw) -> ContactEnvConfig:
    """Short episodes (50 cycles) so that autoresets happen within a test."""
    return dataclasses.replace(ContactEnvConfig(), episode_seconds=0.2, **kw)


@pytest.mark.parametrize("mode", ["fixed", "variable"])
def test_check_env_passes(mode):
    env = gym.make(envs.ENV_ID, action_mode=mode)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (len(envs.OBS_NAMES),) and obs.dtype == np.float32
    assert 1e3 <= info["env_stiffness"] <= 1e7
    env.close()


def test_registered_vector_entry_point():
    v = gym.make_vec(envs.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    obs, _ = v.reset(seed=0)
    assert isinstance(obs, np.ndarray) and obs.shape == (2, len(envs.OBS_NAMES))
    assert v.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP  # gymnasium's default


def _np(x):
    return x.cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _compare_vector_and_singles(autoreset: str, output: str, steps: int = 130, B: int = 3):
    cfg = _short(action_mode="variable", profile="random", autoreset_mode=autoreset)
    v = ContactImpedanceVectorEnv(B, cfg, output=output)
    singles = [ContactImpedanceEnv(cfg) for _ in range(B)]
    obs, _ = v.reset(seed=11)
    ref = np.stack([s.reset(seed=11 + i)[0] for i, s in enumerate(singles)])
    np.testing.assert_allclose(_np(obs), ref, rtol=0, atol=1e-6, err_msg="reset observations")
    rng = np.random.default_rng(0)
    pending = [False] * B
    n_done = 0
    for k in range(steps):
        a = rng.uniform(-1, 1, (B, 5)).astype(np.float32)
        o, r, te, tr, info = v.step(torch.as_tensor(a) if output == "torch" else a)
        assert all(isinstance(x, torch.Tensor if output == "torch" else np.ndarray) for x in (o, r, te, tr))
        o, r, te, tr = _np(o), _np(r), _np(te), _np(tr)
        for i, s in enumerate(singles):
            if autoreset == "next_step" and pending[i]:
                so, sr, ste, st_ = s.reset()[0], 0.0, False, False
            else:
                so, sr, ste, st_, _ = s.step(a[i])
            done = ste or st_
            if done and autoreset == "same_step":
                np.testing.assert_allclose(_np(info["final_obs"])[i], so, atol=1e-6, err_msg=f"final obs {k},{i}")
                assert bool(info["_final_obs"][i])
                so = s.reset()[0]
            pending[i] = done
            n_done += done
            np.testing.assert_allclose(o[i], so, rtol=0, atol=1e-5, err_msg=f"obs step {k} world {i}")
            np.testing.assert_allclose(float(r[i]), sr, rtol=1e-5, atol=1e-5, err_msg=f"reward step {k} world {i}")
            assert bool(te[i]) == ste and bool(tr[i]) == st_, (k, i)
    return n_done


@pytest.mark.parametrize("autoreset, output", [("same_step", "torch"), ("next_step", "numpy")])
def test_vector_env_equals_single_envs(autoreset, output):
    n_done = _compare_vector_and_singles(autoreset, output)
    assert n_done >= 6  # autoresets were exercised (time limit every 50 cycles, plus instabilities)


def test_vector_env_returns_device_tensors_and_is_reproducible():
    cfg = _short(action_mode="variable")
    a = torch.full((4, 5), 0.3)
    runs = []
    for seed in (5, 5, 6):
        v = ContactImpedanceVectorEnv(4, cfg, output="torch")
        obs, _ = v.reset(seed=seed)
        assert isinstance(obs, torch.Tensor) and obs.device.type == "cpu"
        K = v.metrics()["env_stiffness"].clone()
        for _ in range(10):
            obs, r, te, tr, _ = v.step(a)
        assert isinstance(r, torch.Tensor) and r.dtype == torch.float32
        runs.append((K, obs))
    torch.testing.assert_close(runs[0][0], runs[1][0], rtol=0, atol=0)
    torch.testing.assert_close(runs[0][1], runs[1][1], rtol=0, atol=0)
    assert not torch.equal(runs[0][0], runs[2][0])


def test_nan_action_is_rejected_by_default():
    env = ContactImpedanceEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action\[0\].*finite"):
        env.step(np.array([0, np.nan, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, np.float32))


def test_invalid_actions_clipped_never_nan():
    env = ContactImpedanceEnv(invalid_action="clip", action_mode="variable")
    env.reset(seed=1)
    bad = [
        np.array([np.nan] * 5, np.float32),
        np.array([np.inf, -np.inf, np.nan, 1e30, -1e30], np.float32),
        np.array([5.0, -7.0, 3.0, -2.0, 9.0], np.float32),
    ]
    for a in bad:
        obs, r, te, tr, info = env.step(a)
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        st = env.batch.state
        for t in (st.q, st.u, env.batch.plant.x, env.batch.F_meas, env.batch.log_params):
            assert bool(torch.isfinite(t).all())
    assert info["invalid_action"] == 2  # the two actions with NaN/inf entries
    # Out-of-range finite actions are clipped to the bounds: +5 → upper bound, −7 → lower bound.
    lo, hi = env.batch.space.lo.numpy(), env.batch.space.hi.numpy()
    np.testing.assert_allclose(info["log_params"], [hi[0], lo[1], hi[2], lo[3], hi[4]], rtol=0, atol=1e-12)


def test_fixed_mode_latches_first_action():
    env = ContactImpedanceEnv(action_mode="fixed")
    env.reset(seed=2)
    env.step(np.full(5, 0.5, np.float32))
    p0 = env.batch.log_params.clone()
    env.step(np.full(5, -0.9, np.float32))
    torch.testing.assert_close(env.batch.log_params, p0, rtol=0, atol=0)
    env.reset()
    env.step(np.full(5, -0.9, np.float32))
    assert not torch.equal(env.batch.log_params, p0)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"plant": "bullet"}, "plant"),
        ({"action_mode": "sometimes"}, "action_mode"),
        ({"target_force": (20.0, 10.0)}, "target_force"),
        ({"controller": ComplianceConfig(cycle=-0.004)}, "cycle"),
        ({"invalid_action": "ignore"}, "invalid_action"),
    ],
)
def test_bad_config_names_the_field(override, field):
    with pytest.raises(ValueError, match=field):
        ContactImpedanceEnv(**override)


_SCHEDULE = ((3.0, 2.5, -0.3, 0.7, -0.5, -2.5), (5.0, 3.5, -0.2, 0.7, -1.0, -2.5), (7.0, 4.5, 0.0, 0.7, -2.0, -3.0))


def test_residual_mode_zero_action_is_the_nearest_schedule_row():
    """Zero residual == variable mode with the schedule row nearest each world's log10 K_e (same episodes)."""
    B, K = 4, torch.tensor([1.5e3, 2.0e5, 4.0e5, 6.0e6], dtype=torch.float64)
    res = envs.ContactBatch(_short(action_mode="residual", schedule=_SCHEDULE), B)
    var = envs.ContactBatch(_short(action_mode="variable"), B)
    rows = torch.tensor(_SCHEDULE, dtype=torch.float64)
    near = (torch.log10(K)[:, None] - rows[:, 0]).abs().argmin(-1)  # brute force: 3, 5, 5, 7
    assert near.tolist() == [0, 1, 1, 2]
    a_var = var.space.to_action(rows[near, 1:])
    for b in (res, var):
        b.pin(env_stiffness=K)
        b.reset()
    for _ in range(20):
        o1, r1, *_ = res.step(torch.zeros(B, 5))
        o2, r2, *_ = var.step(a_var)
        torch.testing.assert_close(r1, r2, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.log_params, rows[near, 1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(o1, o2, rtol=0, atol=1e-6)


def test_residual_mode_scales_and_clips_the_action():
    cfg = _short(action_mode="residual", schedule=_SCHEDULE, residual_scale=2.0)
    b = envs.ContactBatch(cfg, 2)
    b.pin(env_stiffness=torch.tensor([1e3, 1e7], dtype=torch.float64))
    b.reset()
    a = torch.tensor([[0.2] * 5, [1.0] * 5], dtype=torch.float64)
    b.step(a)
    base = b.space.to_action(torch.tensor(_SCHEDULE, dtype=torch.float64)[[0, 2], 1:])
    expect = b.space.to_log((base + 2.0 * a).clamp(-1, 1))
    assert bool((base[1] + 2.0 * a[1] > 1).any()), "the second world must exercise the clip"
    torch.testing.assert_close(b.log_params, expect, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"action_mode": "residual"}, "schedule"),
        ({"action_mode": "residual", "schedule": ((3.0, 2.5, -0.3, 0.7),)}, "schedule"),
        ({"action_mode": "residual", "schedule": ((3.0, 99.0, -0.3, 0.7, -0.5, -2.5),)}, r"schedule \(stiffness\)"),
        ({"action_mode": "residual", "schedule": _SCHEDULE, "residual_scale": 0.0}, "residual_scale"),
    ],
)
def test_bad_residual_config_names_the_field(override, match):
    with pytest.raises(ValueError, match=match):
        ContactImpedanceEnv(**override)


def test_bad_sensor_rate_names_the_field():
    cfg = ContactEnvConfig()
    cfg.sensor.rate = 300.0  # not an integer number of samples per 4 ms cycle
    with pytest.raises(ValueError, match="sensor.rate"):
        ContactImpedanceEnv(cfg)


def test_sb3_adapter_terminal_observation_and_truncation():
    cfg = dataclasses.replace(ContactEnvConfig(), episode_seconds=0.02)  # 5 cycles
    venv = SB3VecEnv(3, cfg, seed=4)
    obs = venv.reset()
    assert obs.shape == (3, len(envs.OBS_NAMES)) and obs.dtype == np.float32
    a = np.zeros((3, 5), np.float32)
    for _k in range(4):
        obs, rew, dones, infos = venv.step(a)
        assert not dones.any() and all(i == {} for i in infos)
    last = venv.venv.batch.observation().numpy()
    obs, rew, dones, infos = venv.step(a)
    assert dones.all()
    for i in range(3):
        assert infos[i]["TimeLimit.truncated"] is True
        assert infos[i]["episode"]["l"] == 5
        assert infos[i]["terminal_observation"].shape == obs[i].shape
        # the terminal observation is the last of the episode, the returned one the first of the next
        assert infos[i]["terminal_observation"][5] == pytest.approx(1.0)  # time fraction at the end
        assert obs[i][5] == pytest.approx(0.0)
    assert not np.allclose(last, obs)


def test_sb3_ppo_learns_2048_steps():
    from stable_baselines3 import PPO

    venv = SB3VecEnv(8, _short(action_mode="variable"), seed=0)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=256, n_epochs=2, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    assert len(model.ep_info_buffer) > 0  # episodes were reported through info["episode"]
    act, _ = model.predict(venv.reset(), deterministic=True)
    assert act.shape == (8, 5) and np.all(np.isfinite(act))


def test_vector_env_on_device_matches_cpu(device):
    """The same worlds on the device fixture (cpu; cuda when present) and on the CPU."""
    cfg = _short(action_mode="variable", invalid_action="clip")
    runs = []
    for dev in (device, "cpu"):
        v = ContactImpedanceVectorEnv(4, cfg, dev, output="torch")
        obs, _ = v.reset(seed=21)
        a = torch.linspace(-0.5, 0.5, 20).reshape(4, 5)
        for _ in range(30):
            obs, r, te, tr, _ = v.step(a.to(v.device.torch))
        assert obs.device.type == v.device.torch.type
        runs.append((obs.cpu(), r.cpu(), v.batch.F_true.cpu()))
    for x, y in zip(runs[0], runs[1], strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)


def test_cuda_graph_step_matches_eager(device):
    """``capture``/``step_graph`` (CUDA only; on the CPU it falls back to ``step``) equals eager stepping."""
    cfg = dataclasses.replace(ContactEnvConfig(), invalid_action="clip")
    cfg.sensor.noise_std = 0.0
    eager, graph = (envs.ContactBatch(cfg, 8, device) for _ in range(2))
    for b in (eager, graph):
        b.seed(torch.arange(8))
        b.reset()
    used = graph.capture()
    assert used == (device.is_cuda)
    graph.reset()
    eager.reset()  # both at episode 2 of every stream
    a = torch.linspace(-0.8, 0.8, 40, device=device.torch).reshape(8, 5)
    for _ in range(20):
        o1, r1, _, _ = eager.step(a)
        o2, r2, _, _ = graph.step_graph(a)
    torch.testing.assert_close(o2, o1, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(r2, r1, rtol=1e-6, atol=1e-6)
