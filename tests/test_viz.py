"""cfw_learn.viz: headless rerun recordings written, read back and checked numerically (CPU)."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
import torch

from cfw_learn import FRAMES, LINKS, Capsule, Kinematics, load_kr10, quat_to_matrix, viz

pytest.importorskip("rerun")

CAPSULE_TOL = 1e-9  # capsule_poses vs an independent FK transform of p0/p1, float64
FLOAT32_TOL = 1e-6  # what rerun stores (float32) vs the float64 poses, metres
N_SCALAR_STEPS = 5


@pytest.fixture(scope="module")
def drill():
    return load_kr10(tool="drill")


@pytest.fixture(scope="module")
def frames_two_steps(drill):
    q = drill.random_q(2, rng=0)
    return Kinematics(drill).fk(q)  # (2, 11, 4, 4) torch float64


def _endpoints(poses: viz.CapsulePoses) -> tuple[np.ndarray, np.ndarray]:
    R = quat_to_matrix(poses.quaternions)
    tip = poses.translations + R[:, :, 2] * poses.lengths[:, None]
    return poses.translations, tip


@pytest.fixture(scope="module")
def rrd(tmp_path_factory, drill, frames_two_steps):
    """One recording with everything the helpers log; closed before the tests read it."""
    path = tmp_path_factory.mktemp("viz") / "nested" / "all.rrd"
    rec = viz.recording("cfw_test_viz", path)
    for step in range(2):
        viz.set_time(rec, "step", sequence=step)
        viz.set_time(rec, "sim_time", seconds=0.01 * step)
        viz.log_robot(rec, "robot", drill, frames_two_steps[step])
    rng = np.random.default_rng(1)
    viz.log_points(rec, "world/cloud", rng.uniform(-1, 1, (50, 3)), colors=(0, 200, 255), radii=0.005)
    viz.log_voxels(rec, "world/voxels", torch.tensor(rng.integers(0, 10, (20, 3)) * 0.05), 0.05)
    for step in range(N_SCALAR_STEPS):
        viz.set_time(rec, "step", sequence=step)
        viz.log_scalars(rec, "metrics/loss", 1.0 / (step + 1))
        viz.log_scalars(rec, "metrics/wrench", np.arange(6.0) * step)
    viz.log_image(rec, "camera/rgb", np.zeros((12, 16, 3), np.uint8))
    viz.log_depth(rec, "camera/depth", np.full((12, 16), 750, np.uint16))
    viz.log_text(rec, "log", "done")
    viz.close(rec)
    return path


def test_capsule_poses_match_fk_endpoints(drill, frames_two_steps):
    T = frames_two_steps[1].numpy()
    poses = viz.capsule_poses(drill, frames_two_steps[1])
    assert poses.names == (*LINKS, "tool")
    p0, p1 = _endpoints(poses)
    caps = [drill.capsules[n] for n in LINKS] + [drill.tool.capsule]
    frames = [T[FRAMES.index(n)] for n in LINKS] + [T[FRAMES.index("ft_sensor")]]
    for k, (cap, Tf) in enumerate(zip(caps, frames, strict=True)):
        want0 = (Tf @ np.array([*cap.p0, 1.0]))[:3]
        want1 = (Tf @ np.array([*cap.p1, 1.0]))[:3]
        np.testing.assert_allclose(p0[k], want0, atol=CAPSULE_TOL, err_msg=f"p0 of {poses.names[k]}")
        np.testing.assert_allclose(p1[k], want1, atol=CAPSULE_TOL, err_msg=f"p1 of {poses.names[k]}")
        np.testing.assert_allclose(poses.radii[k], cap.radius, err_msg=poses.names[k])
    np.testing.assert_allclose(np.linalg.norm(poses.quaternions, axis=1), 1.0, atol=1e-12)


def test_capsule_poses_antiparallel_and_zero_length():
    model = load_kr10()
    caps = dict(model.capsules)
    caps["link_1"] = Capsule((0.0, 0.0, 0.3), (0.0, 0.0, 0.1), 0.05)  # along -z
    caps["link_2"] = Capsule((0.1, 0.2, 0.3), (0.1, 0.2, 0.3), 0.05)  # a sphere
    model = dataclasses.replace(model, capsules=caps)
    T = np.broadcast_to(np.eye(4), (len(FRAMES), 4, 4)).copy()
    poses = viz.capsule_poses(model, T)
    p0, p1 = _endpoints(poses)
    np.testing.assert_allclose(p1[1], [0.0, 0.0, 0.1], atol=CAPSULE_TOL)
    np.testing.assert_allclose(p0[2], p1[2], atol=CAPSULE_TOL)
    assert poses.lengths[2] == 0.0
    assert poses.names == LINKS  # no tool capsule without a tool


def test_recording_entities_and_archetypes(rrd):
    assert rrd.is_file()
    got = viz.read_recording(rrd)
    expected = {
        "/robot/capsules": {"Capsules3D", "Capsules3D:translations", "Capsules3D:quaternions"},
        "/world/cloud": {"Points3D", "Points3D:positions", "Points3D:colors", "Points3D:radii"},
        "/world/voxels": {"Boxes3D", "Boxes3D:centers", "Boxes3D:half_sizes"},
        "/metrics/loss": {"Scalars", "Scalars:scalars"},
        "/metrics/wrench": {"Scalars"},
        "/camera/rgb": {"Image", "Image:buffer"},
        "/camera/depth": {"DepthImage", "DepthImage:meter"},
        "/log": {"TextLog", "TextLog:text"},
    }
    expected.update({f"/robot/frames/{n}": {"Transform3D", "TransformAxes3D"} for n in FRAMES})
    assert set(got) == set(expected), sorted(set(got) ^ set(expected))
    for ent, names in expected.items():
        assert names <= got[ent], f"{ent}: missing {names - got[ent]}"


def test_summary_rows_and_time_points(rrd):
    s = viz.read_summary(rrd)
    assert s.rows["/metrics/loss"] == N_SCALAR_STEPS
    np.testing.assert_array_equal(s.times["/metrics/loss"]["step"], np.arange(N_SCALAR_STEPS))
    assert s.rows["/robot/capsules"] == 2
    np.testing.assert_array_equal(s.times["/robot/capsules"]["step"], [0, 1])
    np.testing.assert_allclose(s.times["/robot/capsules"]["sim_time"], [0.0, 0.01], atol=1e-9)
    assert s.rows["/robot/frames/tcp"] == 2


def test_logged_values_read_back(rrd, drill, frames_two_steps):
    loss = viz.read_component(rrd, "metrics/loss", "Scalars:scalars", timeline="step")
    np.testing.assert_allclose(np.concatenate(loss), 1.0 / np.arange(1, N_SCALAR_STEPS + 1))
    wrench = viz.read_component(rrd, "/metrics/wrench", "Scalars:scalars")  # logging order
    np.testing.assert_allclose(np.stack(wrench), np.arange(N_SCALAR_STEPS)[:, None] * np.arange(6.0))
    assert viz.read_component(rrd, "world/cloud", "Points3D:positions")[0].shape == (50, 3)
    half = viz.read_component(rrd, "world/voxels", "Boxes3D:half_sizes")[0]
    np.testing.assert_allclose(half, [[0.025] * 3], rtol=1e-6)

    # What rerun stored (float32) implies the same world endpoints as the float64 FK.
    for step in range(2):
        t = viz.read_component(rrd, "robot/capsules", "Capsules3D:translations", timeline="step")[step]
        q = viz.read_component(rrd, "robot/capsules", "Capsules3D:quaternions", timeline="step")[step]
        length = viz.read_component(rrd, "robot/capsules", "Capsules3D:lengths", timeline="step")[step]
        radii = viz.read_component(rrd, "robot/capsules", "Capsules3D:radii", timeline="step")[step]
        stored = viz.CapsulePoses((*LINKS, "tool"), t, q, length, radii)
        T = frames_two_steps[step].numpy()[FRAMES.index("link_3")]
        cap = drill.capsules["link_3"]
        k = LINKS.index("link_3")
        p0, p1 = _endpoints(stored)
        np.testing.assert_allclose(p0[k], (T @ [*cap.p0, 1.0])[:3], atol=FLOAT32_TOL, err_msg=f"step {step}")
        np.testing.assert_allclose(p1[k], (T @ [*cap.p1, 1.0])[:3], atol=FLOAT32_TOL, err_msg=f"step {step}")

    tcp = viz.read_component(rrd, "robot/frames/tcp", "Transform3D:translation", timeline="step")
    np.testing.assert_allclose(np.stack(tcp).reshape(2, 3), frames_two_steps[:, -1, :3, 3].numpy(), atol=1e-6)

    with pytest.raises(KeyError, match="Nope"):
        viz.read_component(rrd, "metrics/loss", "Scalars:Nope")


def test_set_time_validation(tmp_path):
    rec = viz.recording("cfw_test_viz", tmp_path / "t.rrd")
    with pytest.raises(ValueError, match="exactly one"):
        viz.set_time(rec, "step")
    with pytest.raises(ValueError, match="exactly one"):
        viz.set_time(rec, "step", seconds=1.0, sequence=1)
    with pytest.raises(ValueError, match="sequence must be an integer"):
        viz.set_time(rec, "step", sequence=1.5)
    with pytest.raises(ValueError, match="seconds must be finite"):
        viz.set_time(rec, "t", seconds=float("nan"))
    with pytest.raises(TypeError, match="RecordingStream"):
        viz.set_time(object(), "step", sequence=0)
    viz.close(rec)


def test_bad_input_raises(tmp_path, drill, frames_two_steps):
    rec = viz.recording("cfw_test_viz", tmp_path / "bad.rrd")
    T = frames_two_steps[0].clone()
    with pytest.raises(ValueError, match=r"T_base_frames must have shape \(11, 4, 4\)"):
        viz.log_robot(rec, "robot", drill, T[:7])
    with pytest.raises(ValueError, match=r"T_base_frames must have shape \(11, 4, 4\)"):
        viz.capsule_poses(drill, frames_two_steps)  # a batch, not one configuration
    T_nan = T.clone()
    T_nan[3, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="T_base_frames must be finite"):
        viz.log_robot(rec, "robot", drill, T_nan)
    with pytest.raises(ValueError, match=r"colors must have shape .*\(8, 3\)"):
        viz.log_robot(rec, "robot", drill, T, colors=np.zeros((7, 3), np.uint8))
    with pytest.raises(ValueError, match="frames"):
        viz.log_robot(rec, "robot", drill, T, frames=("elbow",))
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        viz.log_points(rec, "cloud", np.zeros((10, 2)))
    with pytest.raises(ValueError, match="points must be finite"):
        viz.log_points(rec, "cloud", np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"radii must be a scalar or have shape \(4,\)"):
        viz.log_points(rec, "cloud", np.zeros((4, 3)), radii=np.ones(3))
    with pytest.raises(ValueError, match=r"centers must have shape \(N, 3\)"):
        viz.log_voxels(rec, "vox", np.zeros(3), 0.05)
    with pytest.raises(ValueError, match="voxel_size must be finite and > 0"):
        viz.log_voxels(rec, "vox", np.zeros((1, 3)), 0.0)
    with pytest.raises(ValueError, match="values must be a scalar or have shape"):
        viz.log_scalars(rec, "m", np.zeros((2, 2)))
    with pytest.raises(ValueError, match="values must be finite"):
        viz.log_scalars(rec, "m", float("nan"))
    with pytest.raises(ValueError, match="image must be uint8"):
        viz.log_image(rec, "img", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match=r"image must have shape \(H, W\), \(H, W, 3\)"):
        viz.log_image(rec, "img", np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError, match=r"depth must have shape \(H, W\)"):
        viz.log_depth(rec, "depth", np.zeros((4, 4, 1), np.float32))
    with pytest.raises(ValueError, match="depth must be finite"):
        viz.log_depth(rec, "depth", np.full((4, 4), np.nan, np.float32), meter=1.0)
    with pytest.raises(ValueError, match="meter must be finite and > 0"):
        viz.log_depth(rec, "depth", np.zeros((4, 4), np.uint16), meter=-1.0)
    with pytest.raises(ValueError, match="entity must be a non-empty"):
        viz.log_text(rec, "", "hi")
    viz.close(rec)


def test_missing_rerun_gives_clear_import_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    with pytest.raises(ImportError, match="pip install rerun-sdk"):
        viz.recording("cfw_test_viz", tmp_path / "x.rrd")
    with pytest.raises(ImportError, match="pip install rerun-sdk"):
        viz.read_recording(tmp_path / "x.rrd")
