"""``render_mode="rgb_array"``: the MuJoCo scene through ``mujoco.Renderer`` (the error without a display is in
``test_envs_gym.py``).

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported, so each case runs in a fresh
interpreter. The image test needs EGL (``MUJOCO_GL=egl``; Mesa's software driver suffices) and is skipped,
naming EGL, where no EGL context can be made.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

_RENDER = textwrap.dedent(
    """
    import dataclasses, numpy as np, torch, mujoco
    from gymnasium.utils.env_checker import check_env
    from controllers import Q_TOOL_DOWN
    from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv
    from envs._mujoco_plant import build_mjcf

    W, H = 320, 240
    cfg = dataclasses.replace(ContactEnvConfig(), episode_seconds=0.4)
    try:
        env = ContactImpedanceEnv(cfg, render_mode="rgb_array", render_size=(W, H))
    except RuntimeError as e:
        print("NO-BACKEND", e)
        raise SystemExit(0)

    # an independent reference: the scene MJCF with the pose set here, the env's camera, a renderer of our own
    xml, _ = build_mjcf(cfg, env.batch.ctrl.model, np.asarray(Q_TOOL_DOWN))
    model = mujoco.MjModel.from_xml_string(xml)
    model.vis.global_.offwidth, model.vis.global_.offheight = 640, 480
    model.vis.headlight.ambient[:], model.vis.headlight.diffuse[:] = 0.35, 0.75
    data, ref = mujoco.MjData(model), mujoco.Renderer(model, H, W)
    q_plate = model.jnt_qposadr[model.joint("plate_slide").id]

    def reference(q_arm, plate):
        data.qpos[:6], data.qpos[q_plate] = q_arm, plate
        mujoco.mj_kinematics(model, data)
        ref.update_scene(data, env._renderer.camera)
        return ref.render()

    env.reset(seed=0, options={"env_stiffness": 1e3})
    f0 = env.render()
    assert f0.shape == (H, W, 3) and f0.dtype == np.uint8, (f0.shape, f0.dtype)
    assert f0.std() > 10, "an empty frame"
    np.testing.assert_array_equal(f0, reference(np.asarray(Q_TOOL_DOWN), 0.0), err_msg="reset frame")

    # press into a soft environment (1e3 N/m: ~2 cm of plate travel at 20 N) with its tuned set (docs/ENVS.md)
    soft = torch.log10(torch.tensor([8.7e5, 0.464, 0.0132, 0.0164, 1.7e-6], dtype=torch.float64))
    a = env.batch.space.to_action(soft)
    for _ in range(60):
        env.step(a.numpy().astype(np.float32))
    x_e = float(env.batch.plant.state_dict()["x_e"][0])
    assert x_e > 0.01, x_e
    f1 = env.render()
    q = env.batch.state.q[0].numpy()
    np.testing.assert_array_equal(f1, reference(q, -x_e), err_msg="pressed frame")
    assert not np.array_equal(f1, reference(q, 0.0)), "the plate's travel is not drawn"
    assert not np.array_equal(f1, reference(q, +x_e)), "the plate moves the wrong way"
    check_env(ContactImpedanceEnv(cfg, render_mode="rgb_array", render_size=(64, 48)))
    env.close()

    # the vector env renders each world as the single env seeded s + i does
    B = 3
    v = ContactImpedanceVectorEnv(B, cfg, render_mode="rgb_array", render_size=(W, H))
    v.reset(seed=4)
    singles = [ContactImpedanceEnv(cfg, render_mode="rgb_array", render_size=(W, H)) for _ in range(B)]
    for i, s in enumerate(singles):
        s.reset(seed=4 + i)
    stable = torch.log10(torch.tensor([1.39e3, 87.5, 312.0, 1.28, 1.4e-6], dtype=torch.float64))  # 1e3-1e7 N/m
    acts = np.tile(v.batch.space.to_action(stable).numpy().astype(np.float32), (B, 1))
    for _ in range(20):
        _, _, te, tr, _ = v.step(acts)
        assert not (te | tr).any(), "no autoreset within the comparison"
        for i, s in enumerate(singles):
            s.step(acts[i])
    frames = v.render()
    assert isinstance(frames, tuple) and len(frames) == B
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(frames[i], s.render(), err_msg=f"world {i}")
    print("ok")
    """
)


def _run(code: str, **env_vars) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    env.update(env_vars, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)


def test_rgb_array_renders_the_mujoco_scene():
    r = _run(_RENDER, MUJOCO_GL="egl")
    assert r.returncode == 0, r.stderr[-3000:]
    if "NO-BACKEND" in r.stdout:
        pytest.skip(f"no EGL OpenGL context on this machine (MUJOCO_GL=egl): {r.stdout.strip()[-300:]}")
    assert r.stdout.strip().endswith("ok"), r.stdout[-2000:] + r.stderr[-2000:]
