"""Thesis Table 5.2 reproduced: the stop distance never falls below S_d and stays within a centimetre of it."""

from __future__ import annotations

import numpy as np
import pytest

from safety_gpu import THESIS_SCALES, Experiment, Table52Config, capsule_box_distance, reproduce_table52


def test_table52_bars():
    m = reproduce_table52(Table52Config())
    d = np.array(m["stop_distance_cm"])
    assert m["speed_scales"] == list(THESIS_SCALES) and d.size == 9
    assert all(r["detected"] and r["reason"] == "collision_predicted" for r in m["rows"]), m["table"]
    assert d.min() >= 25.0, m["table"]
    assert d.mean() <= 26.0, m["table"]
    assert d.std(ddof=1) <= 1.0, m["table"]
    assert m["min_cm"] == pytest.approx(d.min()) and m["std_cm"] == pytest.approx(d.std(ddof=1))
    speeds = [r["tcp_speed_mps"] for r in m["rows"]]
    svs = [r["S_v_cm"] for r in m["rows"]]
    assert all(b > a for a, b in zip(speeds, speeds[1:], strict=False)) and all(
        b > a for a, b in zip(svs, svs[1:], strict=False)
    )
    # The scenario is head-on: the tool is the part that approaches, every other capsule stays farther.
    assert all(r["closest_capsule"] == "tool" for r in m["rows"])
    assert 0.0 < m["workspace_utilization_dynamic_over_static"] < 1.0
    assert all(r["static_volume_stops_at_start"] for r in m["rows"]), "the static volume blocks the path from t=0"


def test_sd40_voxel3cm_never_below_sd():
    m = reproduce_table52(Table52Config(separation_m=0.40, voxel_size=0.03))
    d = np.array(m["stop_distance_cm"])
    assert d.size == 9 and d.min() >= 40.0, m["table"]
    assert all(r["closest_capsule"] == "tool" for r in m["rows"]), m["table"]


def test_literal_stopping_time_over_reserves():
    """With T_B = the full ramp time (Eq 5.2 read literally) the robot stops v·T_stop/2 further out."""
    cfg = Table52Config(speed_scales=(1.0, 3.0), stopping_time="literal", camera_width=160, camera_height=120)
    m = reproduce_table52(cfg)
    for r in m["rows"]:
        extra = 100 * r["tcp_speed_mps"] * cfg.brake_ramp_s / 2
        assert r["stop_distance_cm"] >= 25.0 + extra - 0.5, (r, extra)


def test_stop_distance_is_the_exact_surface_gap():
    exp = Experiment(Table52Config(speed_scales=(1.0,), camera_width=160, camera_height=120))
    b = exp.obstacle[0]
    a_, b_, r_ = exp.volume.world_capsules_q(exp.q_path[0]).numpy()
    d = capsule_box_distance(a_[0], b_[0], r_[0], [b.center], [b.half_size])[:, 0]
    tool = exp.volume.names.index("tool")
    tcp_y, face_y, radius = exp.sweep.ee[0][1], b.center[1] + b.half_size[1], exp.volume.radius[tool]
    np.testing.assert_allclose(d[tool], tcp_y - radius - face_y, atol=1e-5, err_msg="tool side to the box face")


def test_table52_on_device(device):
    """The whole experiment (IK, sweep, rendering, monitor) on CUDA lands where the CPU run does (CPU skipped:
    test_table52_bars is that run)."""
    if not device.is_cuda:
        pytest.skip("the CPU run is test_table52_bars")
    cfg = Table52Config(speed_scales=(1.0, 3.0), camera_width=160, camera_height=120)
    cpu, gpu = reproduce_table52(cfg, "cpu"), reproduce_table52(cfg, device)
    assert [r["detected"] for r in gpu["rows"]] == [True, True], gpu["table"]
    np.testing.assert_allclose(gpu["stop_distance_cm"], cpu["stop_distance_cm"], atol=0.5,
                               err_msg="a stop more than 5 mm from the CPU run's")  # fmt: skip
