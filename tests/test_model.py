"""The KR10 model: facts table → MJCF and URDF that agree; tools; limits; the position servos."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from cfw_learn import FRAMES, TOOLS, Kinematics, Tool, load_kr10
from cfw_learn._model import _facts


def test_model_matches_facts_file(kr10):
    facts = _facts()
    assert kr10.joint_names == [j["name"] for j in facts["joints"]]
    np.testing.assert_array_equal(kr10.q_lower, [j["lower"] for j in facts["joints"]])
    np.testing.assert_array_equal(kr10.qd_max, [j["velocity"] for j in facts["joints"]])
    np.testing.assert_allclose(np.rad2deg(kr10.qd_max), [300, 225, 225, 381, 311, 492], atol=1e-3)
    total = sum(i.mass for i in kr10.inertials.values())
    # the facts file states the total to 0.01 kg
    assert total == pytest.approx(facts["inertials"]["kr10_r1100_2_proxy_S6"]["total_mass"], abs=0.005)
    assert kr10.capsules["link_2"].radius == 0.135


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_mjcf_compiles_and_matches_model(tool):
    model = load_kr10(tool)
    m = mujoco.MjModel.from_xml_string(model.to_mjcf())
    assert m.nq == 6 and m.nu == 6 and m.nsensor == 2
    np.testing.assert_allclose(m.jnt_range, np.stack([model.q_lower, model.q_upper], 1))
    np.testing.assert_allclose(m.actuator_ctrlrange, np.stack([model.q_lower, model.q_upper], 1))
    np.testing.assert_allclose(m.body("tool").mass[0], model.tool.inertial.mass, rtol=1e-9)
    np.testing.assert_allclose(m.body("link_2").mass[0], model.inertials["link_2"].mass, rtol=1e-9)
    # capsule geoms: one per link (+ sensor, + tool when it has a volume)
    n_caps = int(np.sum(m.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE))
    assert n_caps == 7 + 1 + (model.tool.capsule is not None)
    for name in ("flange", "tool0", "ft_sensor", "tcp"):
        assert m.site(name).id >= 0


def test_urdf_is_wellformed_and_matches_model(kr10):
    root = ET.fromstring(kr10.to_urdf())
    links = {e.get("name") for e in root.findall("link")}
    assert set(FRAMES) <= links
    revolute = [j for j in root.findall("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in revolute] == kr10.joint_names
    lim = [float(j.find("limit").get("upper")) for j in revolute]
    np.testing.assert_allclose(lim, kr10.q_upper)


def test_tool_changes_tcp_only_beyond_sensor():
    q = load_kr10().random_q(20, rng=5)
    F0 = Kinematics(load_kr10("none")).fk(q).numpy()
    Fd = Kinematics(load_kr10("drill")).fk(q).numpy()
    np.testing.assert_array_equal(F0[:, :-1], Fd[:, :-1])
    # drill tcp is 0.200 m along the sensor frame z
    dz = np.einsum("nij,nj->ni", np.linalg.inv(F0[:, -2]), np.c_[Fd[:, -1, :3, 3], np.ones(20)])[:, :3]
    np.testing.assert_allclose(dz, np.tile([0, 0, 0.2], (20, 1)), atol=1e-12)


def test_with_tool_validation(kr10):
    with pytest.raises(ValueError, match="tool 'hammer' is not a preset"):
        kr10.with_tool("hammer")
    bad = Tool("massless", TOOLS["drill"].inertial.__class__(0.0, (0, 0, 0), ((1, 0, 0), (0, 1, 0), (0, 0, 1))))
    with pytest.raises(ValueError, match="tool.inertial.mass"):
        kr10.with_tool(bad)


def test_position_servos_hold_pose_under_gravity():
    """MuJoCo with the generated servos: the arm holds a commanded pose against gravity (stiff arm)."""
    model = load_kr10("sander")
    m = mujoco.MjModel.from_xml_string(model.to_mjcf(timestep=0.002))
    d = mujoco.MjData(m)
    q_cmd = np.array([0.3, -1.2, 1.4, 0.4, 0.8, -0.5])
    d.qpos[:] = q_cmd
    d.ctrl[:] = q_cmd
    for _ in range(1000):  # 2 s
        mujoco.mj_step(m, d)
    assert np.isfinite(d.qpos).all()
    err = np.abs(d.qpos - q_cmd).max()
    assert err < 5e-3, f"servo steady-state error {err:.2e} rad (gravity sag of a stiff position-controlled arm)"
    assert np.abs(d.qvel).max() < 1e-3
