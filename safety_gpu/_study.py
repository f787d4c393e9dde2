"""The scenario study: many seeded runs of the safety loop against obstacles in front of every part of the robot.

Kinds of run (each seeded, each on one of a few paths, at a random speed factor ``k ∈ [1, 3]`` of ``q̇0`` and a
random start ramp ``∈ [0.05, 0.3]`` s):

* ``tool``, ``elbow``, ``forearm`` — a static box head-on in front of that part's motion: placed where the
  part reaches it at a random sample of the path (its front face perpendicular to the part's direction of
  motion there, sized and shifted at random), re-drawn while another part would touch it first or the robot
  could not start;
* ``person`` — a person-like obstacle (torso and a reaching arm) walking at 1.6 m/s (ISO 13855) straight at
  the elbow, the tool or the base, starting at least 1.6 m from the robot; a tracker reports its speed (never
  below the truth) and the monitor's ISO human term uses it (never below 1.6 m/s: a standing person may start
  walking). With ``ssm=True`` the speed & separation zones slow the robot.

The measurement is the exact surface distance between the robot and the obstacle when the robot has come to
rest: a static obstacle must be at least ``S_d`` away, the person at least ``S_d`` (ISO/TS 15066's ``C``: the
person kept walking through the whole reaction and stop). The same runs with ``protect="tcp"`` (the thesis'
window along the tcp path) show what that variant leaves unprotected.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cfw_learn import Config, check, load_kr10, resolve_device

from ._collision import SSMZones
from ._geometry import capsule_box_distance
from ._grid import VoxelGrid, default_grid
from ._monitor import MonitorConfig, SafetyMonitor
from ._robot_volume import RobotVolume
from ._scenario import (
    CellTiming,
    ObstacleScene,
    PathMotion,
    PathSampler,
    default_cameras,
    lin_path,
    simulate_run,
    tcp_speed_limit,
)
from ._sensors import Box
from ._swept import SeparationParams, TrajectorySweep

log = logging.getLogger(__name__)

KINDS = ("tool", "elbow", "forearm", "person")
PATHS = ("lin", "a1", "a1a2")
_TARGET_CAPSULE = {"tool": "tool", "elbow": "link_3", "forearm": "link_4", "base": "link_1"}
_TARGET_GROUP = {"tool": ("tool", "ft_sensor"), "elbow": ("link_2", "link_3", "link_4"), "forearm": ("link_4",)}
_Q_LIN = (-0.55, -1.2, 1.6, 0.0, 1.2, 0.0)
_Q_A1 = (-1.1, -1.0, 1.2, 0.0, 1.3, 0.0)


def _yaw(u: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    """World-from-box rotation whose x axis is the horizontal direction ``u``."""
    x = np.array([u[0], u[1], 0.0]) / max(math.hypot(u[0], u[1]), 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    return tuple(map(tuple, np.stack([x, np.cross(z, x), z], axis=1)))


def _frame_along(u: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    """World-from-box rotation whose x axis is the unit direction ``u`` (any direction)."""
    x = u / np.linalg.norm(u)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    return tuple(map(tuple, np.stack([x, y, np.cross(x, y)], axis=1)))


@dataclass(frozen=True)
class Person:
    """A person walking in a straight line at ``speed_mps``: a torso box and an arm box reaching forward.

    Attributes:
        start_xy: Torso centre at ``t0`` (m, floor plane).
        heading: Unit walking direction (floor plane).
        reach_height_m: Height of the arm (m).
        speed_mps: Walking speed (ISO 13855: 1.6 m/s).
        t0: When the person starts walking (s).
        torso_half: Torso half sizes (depth, width, height) (m).
        arm_length_m: How far the arm reaches in front of the torso (m).
    """

    start_xy: tuple[float, float]
    heading: tuple[float, float]
    reach_height_m: float
    speed_mps: float = 1.6
    t0: float = 0.0
    torso_half: tuple[float, float, float] = (0.12, 0.22, 0.85)
    arm_length_m: float = 0.6

    def position(self, t: float) -> np.ndarray:
        """Torso centre on the floor plane at ``t``."""
        return np.asarray(self.start_xy) + np.asarray(self.heading) * self.speed_mps * max(t - self.t0, 0.0)

    def speed(self, t: float) -> float:
        """True speed at ``t`` (m/s)."""
        return self.speed_mps if t >= self.t0 else 0.0

    def boxes(self, t: float) -> list[Box]:
        """Torso and arm at ``t``."""
        p, u = self.position(t), np.asarray(self.heading)
        R = _yaw(u)
        th = self.torso_half
        torso = Box((p[0], p[1], th[2]), th, R)
        a = self.arm_length_m / 2.0
        c = p + u * (th[0] + a)
        arm = Box((c[0], c[1], self.reach_height_m), (a, 0.05, 0.05), R)
        return [torso, arm]


@dataclasses.dataclass
class StudyConfig(Config):
    """``cfw safety scenarios``: the scenario study.

    Attributes:
        runs: Seeded runs of the default variant (kinds in turn).
        first_run: Index of the first run (a study split into chunks: ``first_run=0, 300, 600, …``).
        tcp_runs: Of the static runs, how many are repeated with ``protect="tcp"`` (the thesis' window).
        no_zone_runs: Of the person runs, how many are repeated with the robot ignoring the SSM zones.
        kinds: Which kinds of run (``tool``, ``elbow``, ``forearm``, ``person``).
        paths: Which paths (``lin``: Table 5.2's tcp line; ``a1``: a base rotation; ``a1a2``: base + shoulder).
        speed_scale: ``(lo, hi)`` range of the speed factor of ``q̇0``.
        base_joint_speeds: ``q̇0`` (rad/s).
        accel_ramp_s: ``(lo, hi)`` range of the start ramp (s).
        separation_m: ``S_d`` (m).
        voxel_size: Voxel edge for the static runs (m); the person runs use ``person_voxel_size`` on a ±3.2 m grid.
        person_voxel_size: Voxel edge of the person runs (m).
        n_cameras: Depth cameras around the cell (1–4).
        camera_width: Image width (px).
        camera_height: Image height (px).
        camera_rate_hz: Frame rate (Hz).
        camera_latency_s: Capture-to-delivery latency (s).
        camera_noise_m: Depth noise σ (m).
        sensor_uncertainty_sigmas: The spatial margin grows by this many depth-noise σ (ISO/TS 15066 ``Z_d``).
        timing: The safety loop's timing and noise sources (default: the thesis' 30–50 ms detection cycle).
        ssm: Slow the robot with speed & separation zones in the person runs.
        tracker_bias: The person tracker reports the true speed × ``1 + U(0, bias)`` (never below it).
        max_time_s: Simulated time limit per run (s).
        seed: Base seed (run ``i`` draws from ``(seed, i)``).
        quick: CI size (24 runs, 8 tcp runs, small images).
    """

    runs: int = 1000
    first_run: int = 0
    tcp_runs: int = 120
    no_zone_runs: int = 60
    kinds: tuple[str, ...] = KINDS
    paths: tuple[str, ...] = PATHS
    speed_scale: tuple[float, float] = (1.0, 3.0)
    base_joint_speeds: tuple[float, ...] = (0.38, 0.37, 0.47, 0.67, 0.54, 0.86)
    accel_ramp_s: tuple[float, float] = (0.05, 0.3)
    separation_m: float = 0.25
    voxel_size: float = 0.02
    person_voxel_size: float = 0.04
    n_cameras: int = 4
    camera_width: int = 160
    camera_height: int = 120
    camera_rate_hz: float = 30.0
    camera_latency_s: float = 0.05
    camera_noise_m: float = 0.002
    sensor_uncertainty_sigmas: float = 3.0
    timing: CellTiming = dataclasses.field(
        default_factory=lambda: CellTiming(
            detect_cycle_s=(0.03, 0.05), detect_latency="cycle", robot_reaction_s=(0.004, 0.008), brake_spread=0.1
        )
    )
    ssm: bool = True
    tracker_bias: float = 0.1
    max_time_s: float = 8.0
    seed: int = 0
    quick: bool = False

    def validate(self) -> None:
        """Check ranges (names the field and value)."""
        super().validate()
        check(1 <= self.runs <= 100_000, "runs", self.runs, "an integer in [1, 100000]")
        check(0 <= self.first_run <= 10**9, "first_run", self.first_run, "an integer >= 0")
        check(0 <= self.tcp_runs <= self.runs, "tcp_runs", self.tcp_runs, "an integer in [0, runs]")
        check(0 <= self.no_zone_runs <= self.runs, "no_zone_runs", self.no_zone_runs, "an integer in [0, runs]")
        check(len(self.kinds) >= 1 and set(self.kinds) <= set(KINDS), "kinds", self.kinds, f"a subset of {KINDS}")
        check(len(self.paths) >= 1 and set(self.paths) <= set(PATHS), "paths", self.paths, f"a subset of {PATHS}")
        check(0 < self.speed_scale[0] <= self.speed_scale[1] <= 5, "speed_scale", self.speed_scale, "0 < lo <= hi <= 5")
        check(0 < self.accel_ramp_s[0] <= self.accel_ramp_s[1] <= 2, "accel_ramp_s", self.accel_ramp_s,
              "0 < lo <= hi <= 2 s")  # fmt: skip
        check(0.05 <= self.separation_m <= 1.0, "separation_m", self.separation_m, "[0.05, 1] m")
        check(0.005 <= self.voxel_size <= 0.1, "voxel_size", self.voxel_size, "[0.005, 0.1] m")
        check(0.01 <= self.person_voxel_size <= 0.1, "person_voxel_size", self.person_voxel_size, "[0.01, 0.1] m")
        check(1 <= self.n_cameras <= 4, "n_cameras", self.n_cameras, "1..4")
        check(0 <= self.camera_noise_m <= 0.02, "camera_noise_m", self.camera_noise_m, "[0, 0.02] m")
        check(0 <= self.tracker_bias <= 1, "tracker_bias", self.tracker_bias, "[0, 1]")

    def effective(self) -> StudyConfig:
        """``quick``: 16 runs, 6 static ones again with ``protect="tcp"``, 2 person ones without zones, 96×72."""
        if not self.quick:
            return self
        return dataclasses.replace(self, runs=16, tcp_runs=6, no_zone_runs=2, camera_width=96, camera_height=72,
                                   quick=False)  # fmt: skip

    def separation(self, protect: str, person: bool, accel_bound: float, v_top: float) -> SeparationParams:
        """Eq 5.2 with the worst-case ``T_R``/``T_B`` of ``timing``; ISO human term for the person runs."""
        t = self.timing
        return SeparationParams(self.separation_m + self.sensor_uncertainty_sigmas * self.camera_noise_m,
                                t.reaction_time("worst"), t.stopping_time("worst"), "iso" if person else "thesis",
                                stop_duration_s=2.0 * t.stopping_time("worst"),
                                sensing_time_s=self.camera_latency_s + 1.0 / self.camera_rate_hz, protect=protect,
                                accel_bound_mps2=accel_bound, max_speed_mps=v_top)  # fmt: skip


def person_grid(voxel_size: float) -> VoxelGrid:
    """x, y ∈ [−3.2, 3.2] m, z ∈ [−0.2, 2.2] m: people are seen before they reach the robot's margin."""
    dims = tuple(int(n) for n in np.ceil(np.array([6.4, 6.4, 2.4]) / voxel_size - 1e-9))
    return VoxelGrid((-3.2, -3.2, -0.2), float(voxel_size), dims)


def study_path(volume: RobotVolume, name: str) -> np.ndarray:
    """The joint samples of one of :data:`PATHS` (tcp spacing ≈ 2 mm)."""
    if name == "lin":
        return lin_path(volume, (0.80, 0.45, 0.40), (0.80, -0.45, 0.40), _Q_LIN, 0.002)
    q0 = np.asarray(_Q_A1)
    q1 = q0 + (np.array([2.2, 0, 0, 0, 0, 0]) if name == "a1" else np.array([2.0, 0.35, -0.3, 0, 0, 0]))
    n = 900
    return np.linspace(q0, q1, n)


class _Rig:
    """One path on one grid: sweep, sampler, and a monitor per (variant, person)."""

    def __init__(self, cfg: StudyConfig, volume: RobotVolume, path: str, person: bool):
        self.cfg, self.volume, self.name = cfg, volume, path
        self.q_path = study_path(volume, path)
        grid = person_grid(cfg.person_voxel_size) if person else default_grid(cfg.voxel_size)
        self.sweep = TrajectorySweep(grid, volume, self.q_path, 0.25 * grid.voxel_size, 0.002)
        self.path = PathSampler(self.q_path, self.sweep.s)
        qd_top = cfg.speed_scale[1] * np.asarray(cfg.base_joint_speeds)
        v_top = tcp_speed_limit(self.q_path, self.sweep.s, qd_top)
        self.v_top, self.person = v_top, person
        self.monitors: dict[str, SafetyMonitor] = {}
        for protect in ("robot", "tcp"):
            sep = cfg.separation(protect, person, v_top / cfg.accel_ramp_s[0], v_top)
            zones = SSMZones((), ())
            if person and cfg.ssm:
                zones = approach_zones(sep, v_top, cfg.timing)
            mc = MonitorConfig(separation=sep, ssm=zones, ssm_enabled=bool(zones.distance_m),
                               self_margin_m=max(0.01, 5 * cfg.camera_noise_m), max_sensor_age_s=0.25)  # fmt: skip
            self.monitors[protect] = SafetyMonitor(self.sweep, cfg.n_cameras, mc)
        sa, sb, sr = self.sweep.sample_capsules.numpy()
        self.sample_caps = (sa, sb, sr)


def approach_zones(sep: SeparationParams, v_max: float, timing: CellTiming, scales=(0.25, 0.5)) -> SSMZones:
    """Speed & separation zones for an approaching person (thesis Fig 5.3), derived from the ISO terms.

    The robot must be able to stop from the next-outer zone's speed where a zone begins: zone ``i`` (speed
    ``scales[i]``) ends at ``C + v_H·T_H + v_{i+1}·(T_R + T_B) + v_H·(1 − s_i/s_{i+1})·T_stop``, i.e. the
    protective separation distance at the outer speed plus the person's approach while the robot slows down.
    Innermost, the monitor's own margin stop (the braking envelope) still applies.
    """
    t_sum = sep.reaction_time_s + sep.stopping_time_s
    c = sep.separation_m + sep.human_term_m
    full = (*scales, 1.0)
    radii = []
    for i, s_i in enumerate(scales):
        s_out = full[i + 1]
        radii.append(c + s_out * v_max * t_sum + sep.human_speed_mps * (1 - s_i / s_out) * 2 * timing.stopping_time())
    radii = np.maximum.accumulate(np.asarray(radii) + 1e-3 * np.arange(len(radii)))
    return SSMZones(tuple(float(r) for r in radii), tuple(float(s) for s in scales))


def _place_static(rig: _Rig, kind: str, rng: np.random.Generator, volume: RobotVolume) -> list[Box] | None:
    """A box head-on in front of ``kind``'s part where it reaches it on the path (``None``: no valid draw).

    The box's front face is perpendicular to the part's direction of motion at a random sample ``k`` and is
    shifted until the robot at ``k`` is 2 mm from it; a draw is kept when the first contact along the path is
    made by that part (the elbow: the upper arm, elbow or forearm capsule at the joint) and the robot starts at
    least 30 cm away.
    """
    sa, sb, sr = rig.sample_caps
    N = sa.shape[0]
    c = volume.names.index(_TARGET_CAPSULE[kind])
    group = [volume.names.index(n) for n in _TARGET_GROUP[kind]]
    lam = 1.0 if kind == "tool" else 0.5
    pts = sa[:, c] + lam * (sb[:, c] - sa[:, c])

    def dist(box: Box) -> np.ndarray:
        return capsule_box_distance(sa.reshape(-1, 3), sb.reshape(-1, 3), sr.reshape(-1), [box.center],
                                    [box.half_size], [box.rotation], volume.device).reshape(N, -1)  # fmt: skip

    for _ in range(40):
        k = int(rng.integers(int(0.55 * N), int(0.85 * N)))
        u = pts[min(k + 3, N - 1)] - pts[max(k - 3, 0)]
        if np.linalg.norm(u) < 1e-6:
            continue
        u = u / np.linalg.norm(u)
        half = np.array([rng.uniform(0.05, 0.12), rng.uniform(0.05, 0.12), rng.uniform(0.05, 0.12)])
        R = np.asarray(_frame_along(u))
        shift = R[:, 1] * rng.uniform(-0.03, 0.03) + R[:, 2] * rng.uniform(-0.03, 0.03)
        center = pts[k] + u * (sr[k, c] + half[0]) + shift
        box = Box(tuple(center), tuple(half), tuple(map(tuple, R)))
        gap_k = float(dist(box)[k].min())
        box = Box(tuple(center + u * (0.002 - gap_k)), tuple(half), tuple(map(tuple, R)))
        d = dist(box)
        first = np.flatnonzero((d <= 0.0).any(axis=1))
        if first.size == 0 or first[0] < 0.4 * N or d[0].min() < 0.3:
            continue
        if not set(np.flatnonzero(d[first[0]] <= 0.0)) & set(group):
            continue
        return [box]
    return None


def _place_person(rig: _Rig, rng: np.random.Generator, volume: RobotVolume) -> tuple[Person, str]:
    """A person walking at 1.6 m/s straight at the elbow, the tool or the base, starting ≥ 1.6 m from the robot."""
    sa, sb, sr = rig.sample_caps
    target = ("elbow", "tool", "base")[int(rng.integers(0, 3))]
    c = volume.names.index(_TARGET_CAPSULE[target])
    k = int(rng.integers(0, sa.shape[0] // 2))
    p = 0.5 * (sa[k, c] + sb[k, c])
    phi = rng.uniform(0, 2 * math.pi)
    direction = np.array([math.cos(phi), math.sin(phi)])
    height = float(np.clip(p[2], 0.25, 1.6))
    t0 = float(rng.uniform(0.0, 0.5))
    for dist in np.arange(1.9, 3.0, 0.05):
        start = np.clip(p[:2] + dist * direction, -2.7, 2.7)
        heading = (p[:2] - start) / np.linalg.norm(p[:2] - start)
        person = Person(tuple(start), tuple(heading), height, t0=t0)
        boxes = person.boxes(0.0)
        gap = capsule_box_distance(sa[0], sb[0], sr[0], [b.center for b in boxes], [b.half_size for b in boxes],
                                   [b.rotation for b in boxes], volume.device).min()  # fmt: skip
        if gap >= 1.6:
            break
    return person, target


def _cameras(cfg: StudyConfig, target: np.ndarray, person: bool):
    r = 2.9 if person else 2.0
    eyes = [(r * math.cos(a), r * math.sin(a), 2.0 if person else 1.6) for a in np.radians([20, 110, 200, 290])]
    return default_cameras(cfg.n_cameras, cfg.camera_width, cfg.camera_height, 80.0 if person else 70.0,
                           cfg.camera_rate_hz, cfg.camera_latency_s, cfg.camera_noise_m, tuple(target),
                           tuple(eyes))  # fmt: skip


def run_study(cfg: StudyConfig, device="cpu", progress: Callable | None = None) -> dict:
    """Run the study; returns per-run records and a summary per (variant, kind).

    Args:
        cfg: The study (``cfg.effective()`` is run).
        device: Where the kernels run.
        progress: Optional wrapper for the run loop (e.g. ``tqdm``).
    """
    cfg.validate()
    eff = cfg.effective()
    dev = resolve_device(device)
    volume = RobotVolume(load_kr10("drill"), dev)
    rigs: dict[tuple[str, bool], _Rig] = {}
    ids = range(eff.first_run, eff.first_run + eff.runs)
    jobs = [(i, "robot") for i in ids]
    static_ids = [i for i in ids if eff.kinds[i % len(eff.kinds)] != "person"]
    person_ids = [i for i in ids if eff.kinds[i % len(eff.kinds)] == "person"]
    jobs += [(i, "tcp") for i in static_ids[: eff.tcp_runs]] + [(i, "no_zones") for i in person_ids[: eff.no_zone_runs]]
    records = []
    for i, variant in progress(jobs) if progress else jobs:
        protect = "tcp" if variant == "tcp" else "robot"
        kind = eff.kinds[i % len(eff.kinds)]
        rng = np.random.default_rng([eff.seed, i])
        person = kind == "person"
        scale = float(rng.uniform(*eff.speed_scale))
        ramp = float(rng.uniform(*eff.accel_ramp_s))
        target, mover, boxes, rig = kind, None, None, None
        for j in rng.permutation(len(eff.paths)):  # the first path (in a seeded order) the obstacle fits on
            path = eff.paths[int(j)]
            rig = rigs.get((path, person)) or rigs.setdefault((path, person), _Rig(eff, volume, path, person))
            if person:
                (mover, target), boxes = _place_person(rig, rng, volume), []
                focus = np.array([0.3, 0.0, 0.8])
                break
            boxes = _place_static(rig, kind, rng, volume)
            if boxes is not None:
                focus = np.asarray(boxes[0].center)
                break
        if boxes is None:
            records.append({"run": i, "variant": variant, "kind": kind, "path": path, "skipped": True})
            continue
        v = tcp_speed_limit(rig.q_path, rig.sweep.s, scale * np.asarray(eff.base_joint_speeds))
        motion = PathMotion(v, ramp, eff.timing.brake_ramp_s, float(rig.sweep.s[-1]))
        scene = ObstacleScene(boxes, mover, dev)
        tracker = None
        if mover is not None:
            bias = 1.0 + rng.uniform(0.0, eff.tracker_bias)
            tracker = lambda t, m=mover, b=bias: m.speed(t) * b  # noqa: E731
        rec = simulate_run(rig.monitors[protect], rig.path, motion, _cameras(eff, focus, person), scene, eff.timing,
                           rng, eff.max_time_s, speed_scaling=person and eff.ssm and variant != "no_zones",
                           tracker=tracker,
                           utilization_every=10**9)  # fmt: skip
        margin = rig.monitors[protect].config.separation.separation_m
        records.append({
            "run": i, "variant": variant, "kind": kind, "target": target, "path": path, "speed_scale": scale,
            "accel_ramp_s": ramp, "tcp_speed_mps": v, "stop_distance_cm": 100 * rec.stop_distance_m,
            "closest_capsule": rec.closest_capsule, "detected": rec.detected, "reason": rec.reason,
            "hit_capsule": rec.hit_capsule, "gap_at_detect_cm": 100 * rec.gap_at_detect_m,
            "S_v_cm": 100 * rec.S_v_at_detect_m, "v_at_detect_mps": rec.v_at_detect_mps,
            "v_reach_at_detect_mps": rec.v_reach_at_detect_mps, "margin_at_detect_cm": 100 * rec.margin_at_detect_m,
            "human_speed_mps": rec.human_speed_mps, "t_detect_s": rec.t_detect_s,
            "t_first_slowdown_s": rec.t_first_slowdown_s, "stop_duration_s": rec.stop_duration_s,
            "checks": rec.n_checks, "frames": rec.n_frames, "separation_cm": 100 * margin, "skipped": False,
        })  # fmt: skip
    return {"records": records, "summary": summarize_study(records, 100 * eff.separation_m), "config": eff.to_dict()}


def summarize_study(records: list[dict], sd_cm: float) -> dict:
    """Per (variant, kind): runs, stops, min / mean distance at rest, runs below ``S_d``.

    Also the mean tcp speed when the stop was decided and in how many runs the zones slowed the robot first.
    """
    out: dict[str, dict] = {}
    for r in records:
        if r.get("skipped"):
            continue
        key = f"{r['variant']}/{r['kind']}"
        e = out.setdefault(key, {"runs": 0, "detected": 0, "below_sd": 0, "slowed_first": 0, "d": [], "v": []})
        e["runs"] += 1
        e["detected"] += int(r["detected"])
        e["below_sd"] += int(r["stop_distance_cm"] < sd_cm)
        e["d"].append(r["stop_distance_cm"])
        if r["detected"]:
            e["v"].append(r["v_at_detect_mps"])
            slow = r["t_first_slowdown_s"]
            e["slowed_first"] += int(slow is not None and math.isfinite(slow) and slow < r["t_detect_s"])
    for e in out.values():
        d, v = np.asarray(e.pop("d")), np.asarray(e.pop("v"))
        e.update(min_cm=float(d.min()), mean_cm=float(d.mean()), max_cm=float(d.max()),
                 mean_v_at_stop_decision_mps=float(v.mean()) if v.size else None)  # fmt: skip
    return out
