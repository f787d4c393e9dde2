"""Thesis Table 5.2 reproduced, deterministic and with the cell's noise; the timing model; acceleration.

The thesis' numbers and the three-way comparison live in train/experiments/table52.py (``cfw reproduce
table5.2``); here the library runs are checked against bounds that follow from the design: with the
worst-case ``T_R``/``T_B`` of the timing model no stop may fall below ``S_d``.
"""

from __future__ import annotations

import numpy as np
import pytest

from safety_gpu import CellTiming, Experiment, Table52Config, capsule_box_distance, reproduce_table52
from train.experiments.table52 import THESIS_SCALES, reproduce, thesis_config

NOISE = CellTiming(detect_cycle_s=(0.03, 0.05), detect_latency="cycle", robot_reaction_s=(0.004, 0.008),
                   brake_spread=0.1)  # fmt: skip


def test_table52_deterministic_bars():
    m = reproduce(thesis_config())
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
    assert all(r["closest_capsule"] == "tool" and r["hit_capsule"] == "tool" for r in m["rows"]), m["table"]
    assert 0.0 < m["workspace_utilization_dynamic_over_static"] < 1.0
    assert all(r["static_volume_stops_at_start"] for r in m["rows"]), "the static volume blocks the path from t=0"
    assert "thesis cm" in m["table"] and "24.5328" in m["table"]


def test_sd40_voxel3cm_never_below_sd():
    m = reproduce_table52(Table52Config(separation_m=0.40, voxel_size=0.03, speed_scales=(1.0, 2.0, 3.0)))
    d = np.array(m["stop_distance_cm"])
    assert d.size == 3 and d.min() >= 40.0, m["rows"]


def test_thesis_algorithm_stops_within_a_centimetre():
    """protect="tcp" (Algorithm 1 as published) on the head-on line: the stop lands S_d + < 1 cm."""
    m = reproduce_table52(Table52Config(speed_scales=(1.0, 3.0), protect="tcp", camera_width=160, camera_height=120))
    d = np.array(m["stop_distance_cm"])
    assert d.min() >= 25.0 and d.max() <= 26.0, m["rows"]


def test_literal_stopping_time_over_reserves():
    """With T_B = the full ramp time (Eq 5.2 read literally) the robot stops v·T_stop/2 further out."""
    cfg = Table52Config(speed_scales=(1.0, 3.0), stopping_time="literal", camera_width=160, camera_height=120)
    m = reproduce_table52(cfg)
    for r in m["rows"]:
        extra = 100 * r["tcp_speed_mps"] * cfg.timing.brake_ramp_s / 2
        assert r["stop_distance_cm"] >= 25.0 + extra - 0.5, (r, extra)


def test_noise_worst_case_margin_never_below_sd_and_mean_margin_scatters():
    """The cell's noise: with the worst-case T_R/T_B every stop ≥ S_d; with the expected ones they scatter
    around S_d (both directions), with a spread far above the deterministic run's."""
    base = {"speed_scales": (1.0, 3.0), "repetitions": 3, "timing": NOISE, "camera_width": 96, "camera_height": 72}
    worst = reproduce_table52(Table52Config(margin="worst", **base))
    mean = reproduce_table52(Table52Config(margin="mean", **base))
    assert worst["min_cm"] >= 25.0, worst["rows"]
    assert worst["model"]["T_R_s"] == pytest.approx(0.052 + 0.052 + 0.008)
    assert worst["model"]["T_B_s"] == pytest.approx(0.15 * 1.2)
    assert mean["std_cm"] > 0.3 and mean["mean_cm"] < worst["mean_cm"], (mean["stop_distance_cm"], worst)
    fast = mean["per_speed"]["3"]
    assert fast["max_cm"] - fast["min_cm"] > 0.5, "the 3x runs spread with the detection cycle and the stop"


def test_timing_model_against_its_own_draws():
    """CellTiming.reaction_time: the worst case bounds, and the mean matches, the delay from the instant an
    obstacle enters the window to the robot acting, drawn the way simulate_run draws it."""
    rng = np.random.default_rng(0)
    dt = NOISE.control_dt_s
    delays = []
    for _ in range(4000):
        t, enter = float(rng.uniform(0, NOISE.detect_cycle_s[0])), float(rng.uniform(0.5, 0.6))
        while True:
            cycle = np.ceil(NOISE.draw_cycle(rng) / dt - 1e-9) * dt
            if t >= enter:  # the first check at or after the entry sees it; its decision comes a cycle later
                delays.append(t + cycle + NOISE.draw_reaction(rng) - enter)
                break
            t += cycle
    delays = np.asarray(delays)
    assert delays.max() <= NOISE.reaction_time("worst") + 1e-12
    assert delays.max() > NOISE.reaction_time("worst") - 0.01, "the worst case is reached, not just bounded"
    assert delays.mean() == pytest.approx(NOISE.reaction_time("mean"), abs=0.002)
    stops = np.array([NOISE.draw_stop(rng) for _ in range(4000)])
    assert stops.max() <= 2 * NOISE.stopping_time("worst") + 1e-12 and stops.mean() == pytest.approx(0.3, rel=0.01)


def test_acceleration_ramp_needs_the_motion_aware_speed():
    """8x speed, 0.05 s ramp, the obstacle close enough to be detected while the robot still speeds up: Eq 5.2
    with the current speed stops short of S_d; with v + a·T_R it does not."""
    cfg = {"speed_scales": (8.0,), "accel_time_s": 0.05, "start_xyz": (0.8, 0.30, 0.4), "camera_width": 160,
           "camera_height": 120}  # fmt: skip
    naive = reproduce_table52(Table52Config(motion_aware=False, **cfg))["rows"][0]
    aware = reproduce_table52(Table52Config(**cfg))["rows"][0]
    assert naive["t_detect_s"] < 0.1 and aware["t_detect_s"] < 0.1, "detected during the 0.05 s ramp"
    assert naive["stop_distance_cm"] < 25.0 <= aware["stop_distance_cm"], (naive, aware)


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
    test_table52_deterministic_bars is that run)."""
    if not device.is_cuda:
        pytest.skip("the CPU run is test_table52_deterministic_bars")
    cfg = Table52Config(speed_scales=(1.0, 3.0), camera_width=160, camera_height=120)
    cpu, gpu = reproduce_table52(cfg, "cpu"), reproduce_table52(cfg, device)
    assert [r["detected"] for r in gpu["rows"]] == [True, True], gpu["rows"]
    np.testing.assert_allclose(gpu["stop_distance_cm"], cpu["stop_distance_cm"], atol=0.5,
                               err_msg="a stop more than 5 mm from the CPU run's")  # fmt: skip
