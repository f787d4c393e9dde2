"""The changing-material task: material changes in the analytic plant, the baselines, ``cfw train adapt``.

* at a change the new material carries the current force (exact algebra on the plant's state) and its stiffness
  is the one the env reports and observes; a naive switch would multiply the force by ``K_new / K_old``;
* the oracle schedule as the ``residual`` mode's zero action equals the same schedule applied by a policy that
  reads ``K_e`` from the observation (what the schedule optimization runs): identical returns;
* ``cfw train adapt --quick`` writes its outputs, its policy env with a zero action *is* the fixed set (identical
  returns on the held-out episodes), and its verdict follows from its numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from cfw_learn import resolve_device
from envs import ContactBatch, ContactEnvConfig, EnvironmentConfig, ImpedanceSpace
from envs._adaptation import run_episodes, schedule_rows, task_config
from envs._params import from_identifiable
from train._command import RunContext

PNG = b"\x89PNG\r\n\x1a\n"


def test_material_change_keeps_the_force_and_switches_the_stiffness():
    env = EnvironmentConfig(stiffness=(4e4, 4.0001e4), changes=1, change_jitter=0.0)
    cfg = dataclasses.replace(ContactEnvConfig(), path_speed=0.0, episode_seconds=0.8, environment=env)
    cfg.sensor.noise_std = 0.0
    lp, _ = from_identifiable(np.log10([[607.0, 3.22, 1e-6]] * 2), cfg.bounds)  # the tuned 1e4 set (stable to 6e4)
    b = ContactBatch(cfg, 2)
    b.pin(env_stiffness=[1e4, 4e4], log_params=lp)  # world 0: 1e4 → 4e4 N/m (4×); world 1: 4e4 → 4e4
    b.seed(torch.arange(2))
    b.reset()
    at = int(b.materials.at[0, 0])
    assert at == cfg.max_steps // 2
    F, K, obs_k, x_e, f_env = [], [], [], [], []
    zero = torch.zeros(2, 5, dtype=torch.float64)
    for _ in range(cfg.max_steps):
        obs, _, term, _ = b.step(zero)
        assert not term.any()
        F.append(b.F_true.numpy().copy())
        K.append(b.env_stiffness.numpy().copy())
        obs_k.append(obs[:, 6].numpy().copy())
        st = b.plant.state_dict()
        x_e.append(st["x_e"].numpy().copy())
        f_env.append((b.plant.K_e * (st["x_e"] - b.plant.x0)).numpy().copy())
    F, K, obs_k, x_e, f_env = map(np.asarray, (F, K, obs_k, x_e, f_env))
    # the stiffness jumps in the cycle of the change, to the drawn level, and the observation follows it
    k_new = float(b.plant.levels[b.materials.index[0, 0]])
    np.testing.assert_allclose(K[:at, 0], 1e4)
    np.testing.assert_allclose(K[at:, 0], k_new)
    np.testing.assert_allclose(obs_k[at:, 0], (math.log10(k_new) - 5.0) / 2.0, atol=1e-6)
    # the plate does not jump, and the environment force just after the change is the one just before it
    assert abs(x_e[at, 0] - x_e[at - 1, 0]) < 1e-4 * abs(x_e[at - 1, 0])
    assert abs(f_env[at, 0] - f_env[at - 1, 0]) < 0.01 * abs(f_env[at - 1, 0]), (f_env[at - 1, 0], f_env[at, 0])
    # near equilibrium at the change, the contact force stays at the target (a naive switch: × 4 → ~80 N)
    assert abs(F[at - 1, 0] - 20.0) < 0.5 and np.abs(F[at:, 0] - F[at - 1, 0]).max() < 0.5, F[at - 3 : at + 5, 0]
    np.testing.assert_allclose(F[:, 1], F[:, 1][-1], atol=25.0)  # world 1 (no real change) is a plain step


def test_switch_algebra_on_the_plant_state():
    """The switch itself, on a live state: K_new (x_e − x0') = K_old (x_e − x0), positions/velocities unchanged."""
    env = EnvironmentConfig(stiffness=(1e3, 1e7), changes=1)
    cfg = dataclasses.replace(ContactEnvConfig(), path_speed=0.0, episode_seconds=0.8, environment=env)
    lp, _ = from_identifiable(np.log10([[607.0, 3.22, 1e-6]] * 3), cfg.bounds)
    b = ContactBatch(cfg, 3)
    b.pin(env_stiffness=[1e4, 2e4, 3e4], log_params=lp)
    b.seed(torch.arange(3))
    b.reset()
    for _ in range(40):  # a loaded, moving state (before the change at cycle 100)
        b.step(torch.zeros(3, 5, dtype=torch.float64))
    pl = b.plant
    before = {k: v.clone() for k, v in pl.state_dict().items()}
    x0, K_old = pl.x0.clone(), pl.K_e.clone()
    f_old = K_old * (before["x_e"] - x0)
    assert bool((f_old.abs() > 1.0).all())  # the environment carries a force
    index = torch.tensor([0, pl.levels.numel() - 1, 0])  # 1e4 → 1e3 (softer), 2e4 → 1e7 (stiffer); world 2 masked out
    pl.switch(index, torch.tensor([True, True, False]))
    after = pl.state_dict()
    K_new = torch.tensor([1e3, 1e7, 3e4], dtype=torch.float64)
    np.testing.assert_allclose(pl.K_e.numpy(), K_new.numpy(), rtol=1e-12)
    np.testing.assert_allclose((K_new * (after["x_e"] - pl.x0)).numpy(), f_old.numpy(), rtol=1e-9)
    for k in before:  # the reported (absolute) positions and the velocities do not move
        np.testing.assert_allclose(after[k].numpy(), before[k].numpy(), rtol=0, atol=1e-15)
    assert float(pl.x0[2]) == float(x0[2])  # the masked-out world is untouched
    # the rest position of the new material, by hand: x0 + x_e,rel (1 − K_old / K_new)
    rel = (before["x_e"] - x0).numpy()
    np.testing.assert_allclose(pl.x0[:2].numpy(), (x0.numpy() + rel * (1 - K_old.numpy() / K_new.numpy()))[:2])


def test_drawn_materials_and_boundaries():
    """Levels log-uniform over the range, boundaries within their jitter window, per world and episode."""
    env = EnvironmentConfig(changes=2, change_jitter=0.2)
    cfg = dataclasses.replace(task_config(), environment=env)
    b = ContactBatch(cfg, 4000)
    b.seed(torch.arange(4000) + 77)
    b.reset()
    steps, seg = cfg.max_steps, cfg.max_steps / 3
    at = b.materials.at.numpy()
    for j in range(2):
        assert (np.abs(at[:, j] - (j + 1) * seg) <= 0.2 * seg + 0.5).all()
        assert np.abs(at[:, j] - (j + 1) * seg).max() > 0.15 * seg  # the jitter is used
    lk = np.log10(b.plant.levels[b.materials.index].numpy())  # (B, 2)
    assert lk.min() >= 3.0 - 1e-9 and lk.max() <= 7.0 + 1e-9
    for j in range(2):  # log-uniform on [3, 7]: quartiles at 4, 5, 6 (±0.1: 4000 draws)
        np.testing.assert_allclose(np.quantile(lk[:, j], [0.25, 0.5, 0.75]), [4.0, 5.0, 6.0], atol=0.1)
    assert abs(np.corrcoef(lk[:, 0], lk[:, 1])[0, 1]) < 0.05  # independent segments
    # reproducible per (seed, episode), and a new episode draws anew
    b2 = ContactBatch(cfg, 4)
    b2.seed(torch.arange(4) + 77)
    b2.reset()
    np.testing.assert_array_equal(b2.materials.at.numpy(), at[:4])
    b2.reset()
    assert (b2.materials.at.numpy() != at[:4]).any()
    assert steps == 375


def test_schedule_row_follows_the_change():
    """``residual`` mode: after a change the base action is the row nearest the new log10 K_e (by hand)."""
    cfg = task_config(known=True, episode_seconds=0.6)
    knots = np.log10([[100.0, 1.5, 3e-3], [5e3, 25.0, 1e-6], [2.6e5, 1e3, 1e-6]])
    rows = schedule_rows(np.array([3.0, 5.0, 7.0]), knots, cfg, 9, 1.0)
    rcfg = dataclasses.replace(cfg, action_mode="residual", schedule=rows)
    b = ContactBatch(rcfg, 16)
    b.seed(torch.arange(16) + 5)
    b.reset()
    table = ImpedanceSpace(cfg.bounds).to_action(torch.tensor([r[1:] for r in rows], dtype=torch.float64)).numpy()
    logk = np.array([r[0] for r in rows])
    changed = 0
    for _ in range(cfg.max_steps):
        b.step(torch.zeros(16, 5, dtype=torch.float64))
        lk = np.log10(b.env_stiffness.numpy())
        near = np.array([int(np.argmin(np.abs(v - logk))) for v in lk])
        np.testing.assert_allclose(b.base_action.numpy(), table[near], rtol=1e-12)
        changed += int((b.t.numpy() - 1 == b.materials.at.numpy().T).any(0).sum())
    assert changed == 32  # two changes in every world


def test_bad_change_config_is_named():
    with pytest.raises(ValueError, match="environment.changes"):
        EnvironmentConfig(changes=-1).validate()
    with pytest.raises(ValueError, match="environment.changes"):
        EnvironmentConfig(changes=1.5).validate()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="environment.change_jitter"):
        EnvironmentConfig(change_jitter=0.5).validate()
    with pytest.raises(ValueError, match="environment.changes"):
        task_config(episode_seconds=0.008)  # 2 cycles: too few for 2 changes
    from train._cmd_train_adapt import AdaptConfig

    bads = [({"seeds": (0, 0)}, "seeds"), ({"seeds": (-1,)}, "seeds"), ({"num_envs": 200_000}, "num_envs"),
            ({"heldout_episodes": 600_000}, "heldout_episodes"), ({"algos": ("td3",)}, "algos")]  # fmt: skip
    for bad, field in bads:
        with pytest.raises(ValueError, match=field):
            AdaptConfig(**bad).validate()


def test_oracle_schedule_as_residual_equals_the_schedule_read_from_the_observation():
    cfg = task_config(known=True, episode_seconds=0.6)
    knots_k = np.array([3.0, 5.0, 7.0])
    knots = np.log10([[100.0, 1.5, 3e-3], [5e3, 25.0, 1e-6], [2.6e5, 1e3, 1e-6]])
    rows = schedule_rows(knots_k, knots, cfg, 17, 1.0)
    seeds = np.arange(6) + 321
    res = run_episodes(dataclasses.replace(cfg, action_mode="residual", schedule=rows), seeds)
    table = ImpedanceSpace(cfg.bounds).to_action(torch.tensor([r[1:] for r in rows], dtype=torch.float64)).numpy()
    logk = np.array([r[0] for r in rows])

    def act(obs):
        lk = 3.0 + 4.0 * (obs[:, 6].astype(np.float64) + 1.0) / 2.0
        return table[np.abs(lk[:, None] - logk).argmin(-1)]

    var = run_episodes(dataclasses.replace(cfg, action_mode="variable"), seeds, act=act, record=True)
    np.testing.assert_allclose(var["return"], res["return"], rtol=1e-12, err_msg="one schedule, two ways")
    fixed = run_episodes(dataclasses.replace(cfg, action_mode="fixed"), seeds, record=True,
                         log_params=np.tile(rows[4][1:], (len(seeds), 1)))  # fmt: skip
    np.testing.assert_array_equal(fixed["env_stiffness_t"], var["env_stiffness_t"])  # same materials, same times
    assert not np.allclose(fixed["return"], var["return"])  # (a different controller)
    assert (np.diff(run_episodes(cfg, seeds[:1], record=True)["env_stiffness_t"][0]) != 0).sum() == 2  # two changes


def test_registered_env_changes_material_twice_per_episode():
    import gymnasium as gym

    import envs

    env = gym.make(envs.ADAPT_ENV_ID)
    assert env.unwrapped.config == task_config()
    env.reset(seed=3)
    K, done, n = [], False, 0
    while not done:
        _, _, term, trunc, _ = env.step(np.zeros(5, np.float32))
        K.append(float(env.unwrapped.batch.env_stiffness[0]))
        done, n = term or trunc, n + 1
    assert n == 375 and (np.diff(K) != 0).sum() == 2 and 1e3 <= min(K) and max(K) <= 1e7


def test_mujoco_plant_refuses_material_changes():
    with pytest.raises(ValueError, match="environment.changes"):
        task_config(plant="mujoco")


def test_train_adapt_quick(tmp_path):
    from train._cmd_train_adapt import AdaptConfig, train_adapt

    out = tmp_path / "adapt"
    out.mkdir()
    ctx = RunContext(device=resolve_device("cpu"), out=out, rerun=None, json=True, name="train adapt")
    m = train_adapt(AdaptConfig(quick=True), ctx)
    for f in m["files"]:
        assert (out / f).is_file(), f
        if f.endswith(".png"):
            assert (out / f).read_bytes()[:8] == PNG
    res = json.loads((out / "results.json").read_text())
    # the policy's env with a zero action is the fixed set: identical returns on the same held-out episodes
    # (1e-9: the residual mode's base set makes a round trip through the action space)
    np.testing.assert_allclose(res["policy_base"]["returns"], res["baselines"]["fixed"]["returns"], rtol=1e-9)
    # the held-out episodes are disjoint from the baselines' training episodes and from every training world
    held = set(res["episode_seeds"]["heldout"])
    assert len(held) == 6 and not held & set(res["episode_seeds"]["train"])
    for runs in res["learned"].values():
        for r in runs:
            assert not held & set(r["world_seeds"]) and sum(r["world_episodes"]) >= len(r["world_seeds"])
    best = max(res["baselines"][k]["mean_return"] for k in ("fixed", "schedule"))
    for algo, runs in res["learned"].items():
        assert (out / runs[0]["dir"] / "policy.zip").is_file() and (out / runs[0]["dir"] / "progress.csv").is_file()
        beats = all(r["heldout"]["mean_return"] > best for r in runs)
        assert res["verdict"][algo].startswith("beats" if beats else "does not beat"), res["verdict"]
        assert len(runs[0]["heldout"]["returns"]) == 6 and runs[0]["timesteps"] >= 600
    assert res["all_beat_both"] == all(v.startswith("beats") for v in res["verdict"].values())
    table = (out / "results.md").read_text()  # per seed and mean, every method
    for name in ("fixed", "schedule"):
        assert f"| {name} (" in table and f"| {res['baselines'][name]['mean_return']:.2f} |" in table
    for algo, runs in res["learned"].items():
        r = runs[0]["heldout"]
        assert f"| {algo.upper()} seed 0 | {r['mean_return']:.2f} | {100 * r['mean_overshoot']:.1f} / " in table
        assert f"| **{algo.upper()} (1 seeds)** | {r['mean_return']:.2f} ± 0.00 |" in table
