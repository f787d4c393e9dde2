"""The approach experiment of thesis §5.1.3: the KR10 repeats one linear motion toward a static box at rising speeds.

The library part: configuration, the built experiment (path, sweep, cameras, obstacle, monitor) and the runner
over speeds × repetitions with the cell's noise sources (:class:`~safety_gpu.CellTiming`). The thesis' measured
stop distances and the comparison with them live beside the registered experiment (``cfw reproduce table5.2``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cfw_learn import TOOLS, Config, check, load_kr10, resolve_device

from ._collision import SSMZones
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


@dataclasses.dataclass
class Table52Config(Config):
    """The approach experiment (thesis §5.1.3) and its physical assumptions.

    Attributes:
        separation_m: ``S_d`` (m).
        voxel_size: Voxel edge (m).
        speed_scales: Multipliers of ``base_joint_speeds`` (one run each per repetition).
        base_joint_speeds: ``q̇0`` (rad/s) (thesis Eq 5.1).
        repetitions: Seeded runs per speed scale.
        tool: Tool preset on the F/T sensor.
        trajectory: ``"lin"`` (tcp straight line) or ``"joint"`` (joint-space line ``q_start → q_end``).
        q_seed: IK seed / start configuration of the ``lin`` path (rad).
        start_xyz: Tcp start of the ``lin`` path (m).
        end_xyz: Tcp end of the ``lin`` path (m).
        q_end: End configuration of the ``joint`` path (rad).
        path_step_m: Tcp spacing of the path samples (m).
        obstacle_lo: Obstacle box min corner (m).
        obstacle_hi: Obstacle box max corner (m).
        n_cameras: Depth cameras (1–4).
        camera_rate_hz: Frame rate (Hz).
        camera_latency_s: Capture-to-delivery latency (s).
        camera_noise_m: Depth noise σ (m).
        camera_width: Image width (px).
        camera_height: Image height (px).
        camera_hfov_deg: Horizontal field of view (deg).
        timing: The safety loop's timing and noise sources (detection cycle, reaction, stop duration).
        margin: How the monitor's ``T_R``/``T_B`` follow from ``timing``: ``"worst"`` (every stop ≥ ``S_d`` by
            construction) or ``"mean"`` (the expected values: stops scatter around ``S_d``).
        stopping_time: ``"ramp"``: ``T_B`` is the ramp's equivalent ``T_stop/2`` (exact for this braking model);
            ``"literal"``: ``T_B = T_stop`` (over-reserves ``v·T_stop/2``).
        accel_time_s: Ramp-up duration (s).
        motion_aware: Eq 5.2 with the speed the robot can reach before the stop acts (``False``: the current
            speed, the thesis' formula read literally).
        formula: ``"thesis"`` (Eq 5.2) or ``"iso"`` (adds the human term).
        protect: ``"robot"`` (every capsule keeps ``S_d``) or ``"tcp"`` (thesis Algorithm 1 along the tcp path).
        speed_source: ``"ee"`` or ``"fastest"``.
        metric: ``"path"`` or ``"euclidean"`` (``protect="tcp"``).
        self_margin_m: Self-removal margin (m); ``None`` = ``max(1 cm, 5·camera_noise_m)`` so that noisy
            returns from the robot's own surface are removed (a 5σ outlier on ~10⁴ robot points per frame
            is rare; at 2σ the robot's own leading surface stops it).
        sweep_tol_m: Sweep sub-step tolerance (m).
        path_tolerance_m: Allowed path deviation, padded into the reserved volume (m).
        max_sensor_age_s: Staleness limit (s).
        max_time_s: Simulated time limit per run (s).
        utilization_every: Count reserved voxels every this many checks.
        narrow_phase: Exact capsule test of the voxels' sub-voxel point boxes (off: whole-cube collisions).
        seed: Noise seed (each run draws from ``(seed, repetition, scale)``).
        quick: Smoke-test size (two speeds, one repetition, small images).
    """

    separation_m: float = 0.25
    voxel_size: float = 0.02
    speed_scales: tuple[float, ...] = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.5, 3.0)
    base_joint_speeds: tuple[float, ...] = (0.38, 0.37, 0.47, 0.67, 0.54, 0.86)
    repetitions: int = 1
    tool: str = "drill"
    trajectory: str = "lin"
    q_seed: tuple[float, ...] = (-0.55, -1.2, 1.6, 0.0, 1.2, 0.0)
    start_xyz: tuple[float, float, float] = (0.80, 0.45, 0.40)
    end_xyz: tuple[float, float, float] = (0.80, -0.45, 0.40)
    q_end: tuple[float, ...] = (0.55, -1.2, 1.6, 0.0, 1.2, 0.0)
    path_step_m: float = 0.002
    obstacle_lo: tuple[float, float, float] = (0.70, -0.70, 0.0)
    obstacle_hi: tuple[float, float, float] = (0.90, -0.20, 0.45)
    n_cameras: int = 1
    camera_rate_hz: float = 30.0
    camera_latency_s: float = 0.05
    camera_noise_m: float = 0.002
    camera_width: int = 320
    camera_height: int = 240
    camera_hfov_deg: float = 70.0
    timing: CellTiming = dataclasses.field(default_factory=CellTiming)
    margin: str = "worst"
    stopping_time: str = "ramp"
    accel_time_s: float = 0.2
    motion_aware: bool = True
    formula: str = "thesis"
    protect: str = "robot"
    speed_source: str = "ee"
    metric: str = "path"
    self_margin_m: float | None = None
    sweep_tol_m: float = 0.001
    path_tolerance_m: float = 0.002
    max_sensor_age_s: float = 0.2
    max_time_s: float = 6.0
    utilization_every: int = 10
    narrow_phase: bool = True
    seed: int = 0
    quick: bool = False

    def validate(self) -> None:
        """Check ranges (names the field and value)."""
        super().validate()
        check(0.0 < self.separation_m <= 2.0, "separation_m", self.separation_m, "S_d in (0, 2] m")
        check(0.002 <= self.voxel_size <= 0.2, "voxel_size", self.voxel_size, "a voxel edge in [0.002, 0.2] m")
        check(len(self.speed_scales) >= 1 and all(0 < k <= 10 for k in self.speed_scales), "speed_scales",
              self.speed_scales, "one or more scales in (0, 10]")  # fmt: skip
        check(len(self.base_joint_speeds) == 6 and all(v > 0 for v in self.base_joint_speeds), "base_joint_speeds",
              self.base_joint_speeds, "6 joint speeds > 0 rad/s")  # fmt: skip
        check(1 <= self.repetitions <= 10_000, "repetitions", self.repetitions, "an integer in [1, 10000]")
        check(self.tool in TOOLS, "tool", self.tool, f"one of {sorted(TOOLS)}")
        check(self.trajectory in ("lin", "joint"), "trajectory", self.trajectory, "'lin' or 'joint'")
        check(len(self.q_seed) == 6 and len(self.q_end) == 6, "q_seed/q_end", (self.q_seed, self.q_end), "6 joints")
        check(0.0002 <= self.path_step_m <= 0.05, "path_step_m", self.path_step_m, "[0.0002, 0.05] m")
        check(all(h > lo for lo, h in zip(self.obstacle_lo, self.obstacle_hi, strict=True)), "obstacle_hi",
              self.obstacle_hi, "each coordinate > obstacle_lo")  # fmt: skip
        check(1 <= self.n_cameras <= 4, "n_cameras", self.n_cameras, "1..4")
        check(0 < self.camera_rate_hz <= 1000, "camera_rate_hz", self.camera_rate_hz, "(0, 1000] Hz")
        check(0 <= self.camera_latency_s <= 1, "camera_latency_s", self.camera_latency_s, "[0, 1] s")
        check(0 <= self.camera_noise_m <= 0.1, "camera_noise_m", self.camera_noise_m, "[0, 0.1] m")
        check(8 <= self.camera_width <= 4096 and 8 <= self.camera_height <= 4096, "camera_width/height",
              (self.camera_width, self.camera_height), "8..4096 px")  # fmt: skip
        check(self.margin in ("worst", "mean"), "margin", self.margin, "'worst' or 'mean'")
        check(self.stopping_time in ("ramp", "literal"), "stopping_time", self.stopping_time, "'ramp' or 'literal'")
        check(0.0 < self.accel_time_s <= 5, "accel_time_s", self.accel_time_s, "(0, 5] s")
        check(0 < self.max_time_s <= 120, "max_time_s", self.max_time_s, "(0, 120] s")
        check(self.self_margin_m is None or 0 <= self.self_margin_m <= 0.2, "self_margin_m", self.self_margin_m,
              "None or a margin in [0, 0.2] m")  # fmt: skip
        check(self.utilization_every >= 1, "utilization_every", self.utilization_every, "an integer >= 1")
        self.separation()  # formula / protect / speed_source / metric

    def effective(self) -> Table52Config:
        """The config actually run: ``quick`` shrinks it to two speeds, one repetition and small images."""
        if not self.quick:
            return self
        return dataclasses.replace(self, speed_scales=(self.speed_scales[0], self.speed_scales[-1]), repetitions=1,
                                   camera_width=160, camera_height=120, quick=False)  # fmt: skip

    def separation(self, accel_bound_mps2: float = 10.0, max_speed_mps: float | None = None) -> SeparationParams:
        """The monitor's Eq 5.2 parameters derived from the physical model (nothing fitted).

        ``T_R`` and ``T_B`` are ``timing``'s worst case or mean (``margin``); the human term's ``T_S`` is the
        longest stop and ``T_sense`` the worst frame age (latency + period). ``accel_bound_mps2`` is the
        trajectory's largest tcp acceleration (used only for the first check after a reset), ``max_speed_mps``
        its top speed.
        """
        tr = self.timing.reaction_time(self.margin)
        tb = self.timing.stopping_time(self.margin) * (2.0 if self.stopping_time == "literal" else 1.0)
        age = self.camera_latency_s + 1.0 / self.camera_rate_hz
        return SeparationParams(self.separation_m, tr, tb, self.formula,
                                stop_duration_s=2.0 * self.timing.stopping_time("worst"), sensing_time_s=age,
                                speed_source=self.speed_source, metric=self.metric, protect=self.protect,
                                accel_bound_mps2=accel_bound_mps2, max_speed_mps=max_speed_mps,
                                motion_aware=self.motion_aware)  # fmt: skip

    def margin_self(self) -> float:
        """The self-removal margin actually used (m)."""
        return max(0.01, 5.0 * self.camera_noise_m) if self.self_margin_m is None else float(self.self_margin_m)

    def grid(self) -> VoxelGrid:
        """The cell grid at ``voxel_size``."""
        return default_grid(self.voxel_size)


@functools.lru_cache(maxsize=8)
def _lin_path(tool: str, start: tuple, end: tuple, q_seed: tuple, step: float) -> np.ndarray:
    """The IK of a ``lin`` path (host arithmetic, the same on every device), solved once per process."""
    path = lin_path(RobotVolume(load_kr10(tool), "cpu"), start, end, q_seed, step)
    path.setflags(write=False)
    return path


_SWEEPS: dict[tuple, TrajectorySweep] = {}


def _sweep(cfg: Table52Config, volume: RobotVolume, q_path: np.ndarray) -> TrajectorySweep:
    """The trajectory sweep, built once per (tool, device, grid, path, tolerances) in a process (last two kept)."""
    grid = cfg.grid()
    key = (cfg.tool, str(volume.device), grid, q_path.tobytes(), cfg.sweep_tol_m, cfg.path_tolerance_m)
    if key not in _SWEEPS:
        while len(_SWEEPS) >= 2:
            _SWEEPS.pop(next(iter(_SWEEPS)))
        _SWEEPS[key] = TrajectorySweep(grid, volume, q_path, cfg.sweep_tol_m, cfg.path_tolerance_m)
    return _SWEEPS[key]


class Experiment:
    """The built experiment: robot, path (IK once), sweep (once), cameras, obstacle, monitor."""

    def __init__(self, cfg: Table52Config, device="cpu"):
        self.cfg = cfg
        self.device = resolve_device(device)
        self.model = load_kr10(cfg.tool)
        self.volume = RobotVolume(self.model, self.device)
        if cfg.trajectory == "lin":
            self.q_path = _lin_path(cfg.tool, tuple(cfg.start_xyz), tuple(cfg.end_xyz), tuple(cfg.q_seed),
                                    float(cfg.path_step_m)).copy()  # fmt: skip
        else:
            self.q_path = np.linspace(cfg.q_seed, cfg.q_end, 200)
        self.grid = cfg.grid()
        self.sweep = _sweep(cfg, self.volume, self.q_path)
        self.volume = self.sweep.volume
        self.path = PathSampler(self.q_path, self.sweep.s)
        self.obstacle = [Box.from_bounds(cfg.obstacle_lo, cfg.obstacle_hi)]
        self.scene = ObstacleScene(self.obstacle, device=self.device)
        self.cameras = default_cameras(cfg.n_cameras, cfg.camera_width, cfg.camera_height, cfg.camera_hfov_deg,
                                       cfg.camera_rate_hz, cfg.camera_latency_s, cfg.camera_noise_m)  # fmt: skip
        # The trajectory's largest acceleration: the fastest speed's start ramp.
        qd_top = max(cfg.speed_scales) * np.asarray(cfg.base_joint_speeds)
        self.v_top = tcp_speed_limit(self.q_path, self.sweep.s, qd_top)
        sep = cfg.separation(self.v_top / cfg.accel_time_s, self.v_top)
        mc = MonitorConfig(separation=sep, ssm=SSMZones((), ()), ssm_enabled=False,
                           max_sensor_age_s=cfg.max_sensor_age_s, self_margin_m=cfg.margin_self(),
                           narrow_phase=cfg.narrow_phase)  # fmt: skip
        self.monitor = SafetyMonitor(self.sweep, cfg.n_cameras, mc, record_hits=True)

    def run(self, scale: float, repetition: int = 0, recorder=None):
        """One approach at ``scale × q̇0`` (noise drawn from ``(seed, repetition, scale)``)."""
        cfg = self.cfg
        v = tcp_speed_limit(self.q_path, self.sweep.s, scale * np.asarray(cfg.base_joint_speeds))
        motion = PathMotion(v, cfg.accel_time_s, cfg.timing.brake_ramp_s, float(self.sweep.s[-1]))
        rng = np.random.default_rng([cfg.seed, repetition, int(round(scale * 1000))])
        rec = simulate_run(self.monitor, self.path, motion, self.cameras, self.scene, cfg.timing, rng,
                           cfg.max_time_s, utilization_every=cfg.utilization_every, recorder=recorder)  # fmt: skip
        rec.speed_scale = scale
        return rec


def _stats(d: np.ndarray) -> dict:
    return {"n": int(d.size), "min_cm": float(d.min()), "mean_cm": float(d.mean()), "max_cm": float(d.max()),
            "std_cm": float(d.std(ddof=1)) if d.size > 1 else 0.0, "std_pop_cm": float(d.std())}  # fmt: skip


def reproduce_table52(
    cfg: Table52Config, device="cpu", rerun_path: str | Path | None = None, progress: Callable | None = None
) -> dict:
    """Run the approach experiment over speeds × repetitions; returns metrics (no thesis numbers).

    ``stop_distance_cm`` lists the runs in order (speed-major, repetitions inner); ``std_cm`` is the sample
    standard deviation (n − 1) over all runs, ``std_pop_cm`` the population one; ``per_speed`` the statistics
    of each speed; ``per_repetition_std_cm`` the σ of each repetition's one-run-per-speed table (what a
    single table like the thesis' shows).

    Args:
        cfg: The experiment (``cfg.effective()`` is run).
        device: Where the kernels run.
        rerun_path: Write a rerun recording (voxels, swept window, robot, obstacle) there.
        progress: Optional wrapper for the run loop (e.g. ``tqdm``).
    """
    cfg.validate()
    eff = cfg.effective()
    exp = Experiment(eff, device)
    recorder = None
    if rerun_path is not None:
        from ._record import Recorder

        recorder = Recorder(exp, rerun_path)
    scales = list(eff.speed_scales)
    jobs = [(k, r) for k in scales for r in range(eff.repetitions)]
    rows = []
    for scale, rep in progress(jobs) if progress else jobs:
        if recorder is not None and rep == 0:
            recorder.begin_run(scale)
        r = exp.run(scale, rep, recorder if rep == 0 else None)
        log.debug("q0 x %.1f #%d: v = %.3f m/s, stop distance %.2f cm (%s)", scale, rep, r.tcp_speed_mps,
                  100 * r.stop_distance_m, r.reason)  # fmt: skip
        rows.append(
            {
                "speed_scale": scale,
                "repetition": rep,
                "tcp_speed_mps": r.tcp_speed_mps,
                "stop_distance_cm": 100.0 * r.stop_distance_m,
                "S_v_cm": 100.0 * r.S_v_at_detect_m,
                "gap_at_detection_cm": 100.0 * r.gap_at_detect_m,
                "t_detect_s": r.t_detect_s,
                "stop_duration_s": r.stop_duration_s,
                "closest_capsule": r.closest_capsule,
                "hit_capsule": r.hit_capsule,
                "reason": r.reason,
                "detected": r.detected,
                "static_volume_stops_at_start": r.static_stop_at_start,
                "utilization_dynamic_over_static": r.utilization,
                "checks": r.n_checks,
                "frames": r.n_frames,
            }
        )
    if recorder is not None:
        recorder.close()
    d = np.array([r["stop_distance_cm"] for r in rows])
    util = [r["utilization_dynamic_over_static"] for r in rows if math.isfinite(r["utilization_dynamic_over_static"])]
    per_speed = {f"{k:g}": _stats(np.array([r["stop_distance_cm"] for r in rows if r["speed_scale"] == k]))
                 for k in scales}  # fmt: skip
    per_rep = [np.array([r["stop_distance_cm"] for r in rows if r["repetition"] == i]) for i in range(eff.repetitions)]
    rep_std = [float(x.std(ddof=1)) if x.size > 1 else 0.0 for x in per_rep]
    sep = exp.monitor.config.separation
    return {
        "stop_distance_cm": d.tolist(),
        **_stats(d),
        "separation_cm": 100.0 * eff.separation_m,
        "never_below_separation": bool(d.min() >= 100.0 * eff.separation_m),
        "voxel_size_cm": 100.0 * eff.voxel_size,
        "speed_scales": scales,
        "repetitions": eff.repetitions,
        "per_speed": per_speed,
        "per_repetition_std_cm": rep_std,
        "rows": rows,
        "model": {
            "T_R_s": sep.reaction_time_s,
            "T_B_s": sep.stopping_time_s,
            "margin": eff.margin,
            "timing": eff.timing.to_dict(),
            "formula": sep.formula,
            "protect": sep.protect,
            "speed_source": sep.speed_source,
            "metric": sep.metric,
            "sweep_inflation_max_mm": 1e3 * float(exp.sweep.inflation.max()),
            "self_margin_m": eff.margin_self(),
            "camera_noise_m": eff.camera_noise_m,
        },
        "workspace_utilization_dynamic_over_static": float(np.mean(util)) if util else None,
        "swept_voxels_static_total": exp.sweep.n_swept,
    }
