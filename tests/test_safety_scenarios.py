"""The scenario simulator and a seeded subset of the scenario study (the full ≥ 1000 runs: ``cfw safety scenarios``).

* :class:`PathMotion` against closed-form kinematics of its ramps;
* :func:`approach_zones` against its defining inequality;
* the study: obstacles head-on in front of the tool, the elbow and the forearm, a person walking at 1.6 m/s;
  every run of the default variant keeps ``S_d``, and the tcp-only variant (thesis Algorithm 1) stops the elbow
  closer than ``S_d`` — the failure the default exists to prevent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safety_gpu import CellTiming, PathMotion, Person, SeparationParams, StudyConfig, approach_zones, run_study


def _s_ramp(v0: float, v1: float, d: float, t: float) -> float:
    """Distance covered ``t`` into a linear speed ramp ``v0 → v1`` over ``d``."""
    t = min(max(t, 0.0), d)
    return v0 * t + 0.5 * (v1 - v0) / d * t * t


def test_path_motion_matches_closed_form():
    m = PathMotion(0.8, accel_time=0.2, brake_time=0.3, s_end=10.0)
    assert m.at(0.5) == (0.0, 0.0), "at rest until started"
    m.start(1.0)
    for t in (1.05, 1.2, 1.7):
        s, v = m.at(t)
        expect = _s_ramp(0.0, 0.8, 0.2, t - 1.0) + 0.8 * max(t - 1.2, 0.0)
        assert s == pytest.approx(expect, abs=1e-12) and v == pytest.approx(min(t - 1.0, 0.2) / 0.2 * 0.8)
    m.scale(1.7, 0.5)  # down to 0.4 m/s at the stop ramp's rate (0.8 m/s per 0.3 s): 0.15 s
    s0 = m.at(1.7)[0]
    assert m.at(1.85) == pytest.approx((s0 + _s_ramp(0.8, 0.4, 0.15, 0.15), 0.4), abs=1e-12)
    m.brake(2.0, 0.36)  # from 0.4 m/s, 0.36 s: covers 0.4·0.36/2
    s1 = m.at(2.0)[0]
    assert m.at(2.2)[0] == pytest.approx(s1 + _s_ramp(0.4, 0.0, 0.36, 0.2), abs=1e-12)
    assert m.at(3.0) == pytest.approx((s1 + 0.4 * 0.36 / 2, 0.0), abs=1e-12) and m.stopped(2.36)
    m.scale(2.1, 1.0)
    assert m.at(3.0)[1] == 0.0, "a scale change never undoes a stop"
    short = PathMotion(1.0, 0.1, 0.3, s_end=0.05)
    short.start(0.0)
    assert short.at(1.0) == (0.05, 0.0), "clamped at the path end"


def test_brake_during_the_start_ramp():
    m = PathMotion(2.0, accel_time=0.05, brake_time=0.3, s_end=10.0)
    m.start(0.0)
    m.brake(0.03)  # at 1.2 m/s
    assert m.at(0.03)[1] == pytest.approx(1.2)
    assert m.at(1.0)[0] == pytest.approx(_s_ramp(0, 2.0, 0.05, 0.03) + 1.2 * 0.3 / 2, abs=1e-12)


def test_approach_zones_let_the_robot_stop_from_the_outer_speed():
    """Zone i begins where the robot, still at the next-outer zone's speed, can stop before the person is C away
    (C = S_d + the human term), with the person's approach while it slows counted too."""
    timing = CellTiming()
    sep = SeparationParams(0.25, 0.05, 0.18, "iso", stop_duration_s=0.36, sensing_time_s=0.08)
    z = approach_zones(sep, 0.8, timing, scales=(0.25, 0.5))
    T = sep.reaction_time_s + sep.stopping_time_s
    c = sep.separation_m + sep.human_term_m
    outer = (0.5, 1.0)
    for r, s_in, s_out in zip(z.distance_m, z.scale, outer, strict=True):
        assert r >= c + s_out * 0.8 * T + 1.6 * (1 - s_in / s_out) * 0.3 - 1e-9, (r, s_in, s_out)
    assert z.scale == (0.25, 0.5) and z.distance_m[0] < z.distance_m[1]


def test_person_walks_at_its_speed():
    p = Person((2.0, 0.0), (-1.0, 0.0), 0.9, t0=0.5)
    assert p.speed(0.2) == 0.0 and p.speed(1.0) == 1.6
    np.testing.assert_allclose(p.position(1.5), (2.0 - 1.6, 0.0))
    torso, arm = p.boxes(1.5)
    assert arm.center[0] == pytest.approx(2.0 - 1.6 - 0.12 - 0.3) and arm.center[2] == pytest.approx(0.9)


@pytest.fixture(scope="module")
def study():
    cfg = StudyConfig(runs=8, tcp_runs=3, no_zone_runs=1, paths=("a1",), camera_width=96, camera_height=72, seed=3)
    return cfg, run_study(cfg)


def test_study_subset_default_keeps_sd_tcp_variant_fails_at_the_elbow(study):
    cfg, res = study
    sd = 100 * cfg.separation_m
    recs = [r for r in res["records"] if not r["skipped"]]
    robot = [r for r in recs if r["variant"] == "robot"]
    assert {r["kind"] for r in robot} == {"tool", "elbow", "forearm", "person"}, recs
    for r in robot:
        assert r["detected"] and r["reason"] == "collision_predicted", r
        assert r["stop_distance_cm"] >= sd, r
    static = [r for r in robot if r["kind"] != "person"]
    assert all(r["hit_capsule"] is not None for r in static), static
    elbow_tcp = [r for r in recs if r["variant"] == "tcp" and r["kind"] == "elbow"]
    assert elbow_tcp and all(r["stop_distance_cm"] < sd for r in elbow_tcp), elbow_tcp
    tool_tcp = [r for r in recs if r["variant"] == "tcp" and r["kind"] == "tool"]
    assert tool_tcp and all(r["stop_distance_cm"] >= sd for r in tool_tcp), "the tcp variant does protect the tool"


def test_study_subset_zones_slow_the_robot_before_the_stop(study):
    """Against the walking person the zones slow the robot first: the stop is decided at a lower speed."""
    cfg, res = study
    people = [r for r in res["records"] if r["kind"] == "person" and not r["skipped"]]
    zoned = [r for r in people if r["variant"] == "robot"]
    assert zoned and all(math.isfinite(r["t_first_slowdown_s"]) and r["t_first_slowdown_s"] < r["t_detect_s"]
                         for r in zoned), zoned  # fmt: skip
    for r in zoned:
        assert r["v_at_detect_mps"] < 0.75 * r["tcp_speed_mps"], r
    plain = [r for r in people if r["variant"] == "no_zones"]
    same = [z for z in zoned if z["run"] in {p["run"] for p in plain}]
    assert plain and same and plain[0]["v_at_detect_mps"] > same[0]["v_at_detect_mps"], (plain, same)
    assert all(r["stop_distance_cm"] >= 100 * cfg.separation_m for r in people), people
