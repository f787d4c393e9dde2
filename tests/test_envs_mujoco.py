"""The MuJoCo Warp plant: per-world plate stiffness, sensor conventions, the documented stiffness limit.

MuJoCo Warp runs its kernels on the CPU here (slow but the same code as on the GPU); worlds stay few.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv
from envs._mujoco_plant import effective_stiffness

pytest.importorskip("mujoco_warp")


def _cfg(**kw) -> ContactEnvConfig:
    cfg = dataclasses.replace(ContactEnvConfig(plant="mujoco"), path_speed=0.0, **kw)
    cfg.sensor.noise_std = 0.0
    return cfg


def test_static_press_measures_plate_stiffness_and_the_limit():
    K = np.array([1e4, 1e5, 1e7])
    r = effective_stiffness(_cfg(), K, force=10.0, seconds=1.0)
    # Quasi-static: the contact force equals the plate spring's force K_e x_plate (independent reference).
    np.testing.assert_allclose(r["plate_spring"][:2], 1.0, rtol=0.02, err_msg="F = K_e x_plate")
    # Below the limit the tool sees the environment; above it contact and servos in series dominate.
    assert 0.9 < r["ratio"][0] <= 1.02, r["ratio"]
    assert r["ratio"][1] < r["ratio"][0]
    assert not r["stable"][2] or r["ratio"][2] < 0.2, (r["stable"], r["ratio"])


def test_contact_wrench_equals_wrist_ft_sensor_at_rest():
    forces = {}
    for sensor in ("contact", "ft"):
        cfg = _cfg()
        cfg.mujoco.sensor = sensor
        r = effective_stiffness(cfg, [2e4], force=10.0, seconds=0.6)
        forces[sensor] = r["effective"][0] * 10.0 / 2e4
    assert forces["contact"] > 1.0
    np.testing.assert_allclose(forces["ft"], forces["contact"], rtol=0.02, err_msg="F/T sensor vs contact force")


def test_mujoco_env_api_and_per_world_stiffness():
    env = ContactImpedanceEnv(_cfg(episode_seconds=0.04))
    check_env(env, skip_render_check=True)
    v = ContactImpedanceVectorEnv(2, _cfg(episode_seconds=0.2), output="torch")
    v.reset(seed=0)
    v.batch.pin(env_stiffness=[3e3, 3e4], log_params=np.log10([[3e4, 2.0, 20.0, 1.0, 1e-6]] * 2))
    v.reset(seed=0)
    np.testing.assert_allclose(v.batch.plant.stiff[:, v.batch.plant.j_plate].numpy(), [3e3, 3e4])
    for _ in range(40):
        obs, r, te, tr, _ = v.step(torch.zeros(2, 5))
        assert torch.isfinite(obs).all()
    F = v.batch.F_true.numpy()
    assert np.all(F > 2.0), F  # pressing
    # each world's plate has its own spring: force per plate deflection ≈ its K_e (10× apart; dynamic, ±30 %)
    x_plate = -v.batch.plant.qpos[:, v.batch.plant.q_plate].double().numpy()
    k_seen = F / x_plate
    np.testing.assert_allclose(k_seen, [3e3, 3e4], rtol=0.3, err_msg="per-world plate stiffness")
