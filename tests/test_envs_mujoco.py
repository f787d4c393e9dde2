"""The MuJoCo plant: the closed-loop-faithful servo model, its contact matched to the sensor, both backends.

The C ``mujoco`` backend steps the same MJCF with the same servo, kinematics and read-out code as MuJoCo Warp, so
the closed-loop comparisons run on it (fast on the CPU); MuJoCo Warp runs its kernels on the CPU here (slow but
the same code as on the GPU) with few worlds, and is checked against the C backend.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv, MujocoConfig
from envs._mujoco_plant import effective_stiffness
from envs._params import from_identifiable
from envs._tuning import TuneConfig, _grid, _loop_start, _represent, evaluate_params

pytest.importorskip("mujoco_warp")


def _cfg(backend: str = "c", timestep: float = 0.00025, **kw) -> ContactEnvConfig:
    cfg = dataclasses.replace(ContactEnvConfig(plant="mujoco"), **{"path_speed": 0.0, **kw})
    cfg.sensor.noise_std = 0.0
    cfg.mujoco.backend, cfg.mujoco.timestep = backend, timestep
    return cfg


def test_static_press_sees_the_sensor_in_series_with_the_plate():
    K = np.array([1e4, 1e5, 1e7])
    r = effective_stiffness(_cfg(), K, force=10.0, seconds=0.5)
    assert r["stable"].all(), r
    # quasi-static, an independent relation: the contact force is the plate spring's K_e x_plate ...
    np.testing.assert_allclose(r["plate_spring"], 1.0, rtol=0.01, err_msg="F = K_e x_plate")
    # ... and the tool sees K_e in series with the F/T sensor's K_s, as in the analytic plant (the contact *is* the
    # sensor spring; its impedance d adds ~d_eff of the plate's force, < 0.5 %)
    np.testing.assert_allclose(r["effective"], r["series"], rtol=0.01, err_msg="K_s K_e / (K_s + K_e)")
    # MuJoCo's own position servos are a compliant arm in series: the stiff plate is not seen
    act = _cfg(timestep=0.001)
    act.mujoco.servo = "actuators"
    ra = effective_stiffness(act, K[:2], force=10.0, seconds=0.5)
    assert ra["ratio"][1] < 0.95 * r["ratio"][1], (ra["ratio"], r["ratio"])


def test_contact_wrench_equals_wrist_ft_sensor_at_rest():
    forces = {}
    for sensor in ("contact", "ft"):
        cfg = _cfg(timestep=0.001)
        cfg.mujoco.servo, cfg.mujoco.sensor = "actuators", sensor
        r = effective_stiffness(cfg, [2e4], force=10.0, seconds=0.6)
        forces[sensor] = r["effective"][0] * 10.0 / r["series"][0]  # F = effective × depth
    assert forces["contact"] > 1.0
    np.testing.assert_allclose(forces["ft"], forces["contact"], rtol=0.02, err_msg="F/T sensor vs contact force")
    with pytest.raises(ValueError, match="mujoco.sensor"):
        MujocoConfig(sensor="ft").validate()  # the prescribed arm has no wrist dynamics


def _sets(cfg: ContactEnvConfig, K: np.ndarray) -> np.ndarray:
    """Per stiffness the loop model's best grid point, and a livelier set (half its damping): ``(2 len(K), 5)``."""
    tc = TuneConfig(grid_points=7)
    x, lp = _represent(cfg, tc, _grid(tc))
    best = np.array([_loop_start(dataclasses.replace(cfg, plant="analytic"), tc, k, x, lp) for k in K])
    lively = best - np.array([np.log10(2.0), 0.0, 0.0])
    out, _ = from_identifiable(np.concatenate([best, lively]), cfg.bounds, tc.min_mass)
    return out


def test_closed_loop_agrees_with_the_analytic_plant():
    """Same gains, 1e3–1e5 N/m: overshoot within 3 points, settling within 15 %, contact loss where analytic has it."""
    K = np.array([1e3, 1e4, 1e5])
    cfg = _cfg(path_speed=0.02, episode_seconds=0.6)
    cfg.sensor.noise_std = 0.1
    lp = _sets(cfg, K)
    KK = np.concatenate([K, K])
    mj = evaluate_params(cfg, lp, KK, record=True)
    an = evaluate_params(dataclasses.replace(cfg, plant="analytic"), lp, KK, record=True)
    assert not an["unstable"].any() and not mj["unstable"].any()
    assert an["overshoot"][3:].max() > 0.05, an["overshoot"]  # the lively sets do overshoot: a real transient
    np.testing.assert_allclose(mj["overshoot"], an["overshoot"], rtol=0, atol=0.03, err_msg="overshoot")
    np.testing.assert_allclose(mj["settling_time"], an["settling_time"], rtol=0.15, err_msg="settling")
    assert np.all(mj["contact_losses"][an["contact_losses"] == 0] == 0), (mj["contact_losses"], an["contact_losses"])
    # the whole force trajectory, not only the metrics (the 3-D tcp vs the 1-DOF normal: ≤ 5 % of the target)
    assert np.abs(mj["force"] - an["force"]).max() < 0.05 * 20.0


def test_mujoco_warp_equals_the_c_backend_and_the_env_api():
    env = ContactImpedanceEnv(_cfg("warp", episode_seconds=0.02))
    check_env(env, skip_render_check=True)
    lp = np.log10([[3e4, 2.0, 20.0, 1.0, 1e-6]] * 2)
    v = ContactImpedanceVectorEnv(2, _cfg("warp", episode_seconds=0.1, path_speed=0.02), output="torch")
    v.reset(seed=0)
    v.batch.pin(env_stiffness=[3e3, 3e4], log_params=lp)
    v.reset(seed=0)
    np.testing.assert_allclose(v.batch.plant.stiff[:, v.batch.plant.j_plate].numpy(), [3e3, 3e4])
    F = []
    for _ in range(25):
        obs, r, te, tr, _ = v.step(torch.zeros(2, 5))
        assert torch.isfinite(obs).all()
        F.append(v.batch.F_true.numpy().copy())
    ref = evaluate_params(_cfg("c", episode_seconds=0.1, path_speed=0.02), lp, [3e3, 3e4], record=True)["force"]
    # float32 kernels vs float64: the same model, servo and read-out
    np.testing.assert_allclose(np.stack(F, 1), ref, rtol=0, atol=0.1, err_msg="MuJoCo Warp vs C")
    assert np.all(ref[:, -1] > 1.0), ref[:, -1]  # pressing: the comparison is not of zeros
