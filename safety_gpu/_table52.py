"""Table 5.2 reproduction: configuration, the nine-speed experiment, its table, JSON metrics and recording."""

from __future__ import annotations

import dataclasses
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
from ._scenario import PathMotion, PathSampler, default_cameras, lin_path, simulate_run, tcp_speed_limit
from ._sensors import Box, BoxSet
from ._swept import SeparationParams, TrajectorySweep

log = logging.getLogger(__name__)

THESIS_SCALES = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.5, 3.0)
THESIS_STOP_CM = (24.5328, 22.9231, 28.1432, 25.0431, 23.8214, 27.2822, 25.8112, 25.1354, 26.2139)
THESIS_QD0 = (0.38, 0.37, 0.47, 0.67, 0.54, 0.86)


@dataclasses.dataclass
class Table52Config(Config):
    """The Table 5.2 experiment (thesis §5.1.3) and its physical assumptions.

    Attributes:
        separation_m: ``S_d`` (m).
        voxel_size: Voxel edge (m).
        speed_scales: Multipliers of ``base_joint_speeds`` (one run each).
        base_joint_speeds: ``q̇0`` (rad/s), thesis Eq 5.1.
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
        control_dt_s: Robot control and safety-check cycle (s) (KUKA RSI: 4 ms).
        brake_ramp_s: Duration of the path-maintaining stop (linear speed ramp) (s).
        stopping_time: ``"ramp"``: Eq 5.2's ``T_B`` is the ramp's equivalent ``brake_ramp_s/2`` (exact for
            this braking model); ``"literal"``: ``T_B = brake_ramp_s`` (over-reserves ``v·T_B/2``).
        accel_time_s: Ramp-up duration (s).
        formula: ``"thesis"`` (Eq 5.2) or ``"iso"`` (adds the human term).
        speed_source: ``"ee"`` or ``"fastest"``.
        metric: ``"path"`` or ``"euclidean"``.
        self_margin_m: Self-removal margin (m); ``None`` = ``max(1 cm, 5·camera_noise_m)`` so that noisy
            returns from the robot's own surface are removed (a 5σ outlier on ~10⁴ robot points per frame
            is rare; at 2σ the robot's own leading surface stops it).
        sweep_tol_m: Sweep sub-step tolerance (m).
        path_tolerance_m: Allowed path deviation, padded into the reserved volume (m).
        max_sensor_age_s: Staleness limit (s).
        max_time_s: Simulated time limit per run (s).
        utilization_every: Count reserved voxels every this many checks.
        narrow_phase: Exact capsule test of the voxels' sub-voxel point boxes (off: whole-cube collisions).
        seed: Noise seed.
        quick: Smoke-test size (two speeds, small images).
    """

    separation_m: float = 0.25
    voxel_size: float = 0.02
    speed_scales: tuple[float, ...] = THESIS_SCALES
    base_joint_speeds: tuple[float, ...] = THESIS_QD0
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
    control_dt_s: float = 0.004
    brake_ramp_s: float = 0.3
    stopping_time: str = "ramp"
    accel_time_s: float = 0.2
    formula: str = "thesis"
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
        check(0.0005 <= self.control_dt_s <= 0.1, "control_dt_s", self.control_dt_s, "[0.0005, 0.1] s")
        check(0.0 < self.brake_ramp_s <= 5, "brake_ramp_s", self.brake_ramp_s, "(0, 5] s")
        check(self.stopping_time in ("ramp", "literal"), "stopping_time", self.stopping_time, "'ramp' or 'literal'")
        check(0.0 < self.accel_time_s <= 5, "accel_time_s", self.accel_time_s, "(0, 5] s")
        check(0 < self.max_time_s <= 120, "max_time_s", self.max_time_s, "(0, 120] s")
        check(self.self_margin_m is None or 0 <= self.self_margin_m <= 0.2, "self_margin_m", self.self_margin_m,
              "None or a margin in [0, 0.2] m")  # fmt: skip
        check(self.utilization_every >= 1, "utilization_every", self.utilization_every, "an integer >= 1")
        self.separation()  # formula / speed_source / metric

    def effective(self) -> Table52Config:
        """The config actually run: ``quick`` shrinks it to two speeds and small images."""
        if not self.quick:
            return self
        return dataclasses.replace(self, speed_scales=(self.speed_scales[0], self.speed_scales[-1]),
                                   camera_width=160, camera_height=120, quick=False)  # fmt: skip

    @property
    def reaction_time_s(self) -> float:
        """``T_R``: one cycle of detection quantization + one cycle until the robot acts (2 control cycles)."""
        return 2.0 * self.control_dt_s

    def separation(self) -> SeparationParams:
        """The monitor's Eq 5.2 parameters derived from the physical model (nothing fitted)."""
        tb = self.brake_ramp_s / 2.0 if self.stopping_time == "ramp" else self.brake_ramp_s
        age = self.camera_latency_s + 1.0 / self.camera_rate_hz
        return SeparationParams(self.separation_m, self.reaction_time_s, tb, self.formula,
                                stop_duration_s=self.brake_ramp_s, sensing_time_s=age,
                                speed_source=self.speed_source, metric=self.metric)  # fmt: skip

    def margin(self) -> float:
        """The self-removal margin actually used (m)."""
        return max(0.01, 5.0 * self.camera_noise_m) if self.self_margin_m is None else float(self.self_margin_m)

    def grid(self) -> VoxelGrid:
        """The cell grid at ``voxel_size``."""
        return default_grid(self.voxel_size)


class Experiment:
    """The built experiment: robot, path (IK once), sweep (once), cameras, obstacle, monitor."""

    def __init__(self, cfg: Table52Config, device="cpu"):
        self.cfg = cfg
        self.device = resolve_device(device)
        self.model = load_kr10(cfg.tool)
        self.volume = RobotVolume(self.model, self.device)
        if cfg.trajectory == "lin":
            self.q_path = lin_path(self.volume, cfg.start_xyz, cfg.end_xyz, cfg.q_seed, cfg.path_step_m)
        else:
            n = 200
            self.q_path = np.linspace(cfg.q_seed, cfg.q_end, n)
        self.grid = cfg.grid()
        self.sweep = TrajectorySweep(self.grid, self.volume, self.q_path, cfg.sweep_tol_m, cfg.path_tolerance_m)
        self.path = PathSampler(self.q_path, self.sweep.s)
        self.obstacle = [Box.from_bounds(cfg.obstacle_lo, cfg.obstacle_hi)]
        self.boxes = BoxSet(self.obstacle, self.device)
        self.cameras = default_cameras(cfg.n_cameras, cfg.camera_width, cfg.camera_height, cfg.camera_hfov_deg,
                                       cfg.camera_rate_hz, cfg.camera_latency_s, cfg.camera_noise_m)  # fmt: skip
        age = cfg.max_sensor_age_s
        mc = MonitorConfig(separation=cfg.separation(), ssm=SSMZones((), ()), ssm_enabled=False, max_sensor_age_s=age,
                           self_margin_m=cfg.margin(), narrow_phase=cfg.narrow_phase)  # fmt: skip
        self.monitor = SafetyMonitor(self.sweep, cfg.n_cameras, mc, record_hits=True)

    def run(self, scale: float, recorder=None):
        """One approach at ``scale × q̇0``."""
        cfg = self.cfg
        v = tcp_speed_limit(self.q_path, self.sweep.s, scale * np.asarray(cfg.base_joint_speeds))
        motion = PathMotion(v, cfg.accel_time_s, cfg.brake_ramp_s, float(self.sweep.s[-1]))
        rec = simulate_run(self.monitor, self.model, self.path, motion, self.cameras, self.boxes, self.obstacle,
                           cfg.control_dt_s, cfg.max_time_s, seed=cfg.seed + int(round(scale * 1000)),
                           utilization_every=cfg.utilization_every, recorder=recorder)  # fmt: skip
        rec.speed_scale = scale
        return rec


def format_table(rows: list[dict], mean: float, std: float, minimum: float, std_pop: float) -> str:
    """Table 5.2 beside the thesis' numbers (cm); the thesis' published σ 1.5443 is the population std (n)."""
    thesis = dict(zip(THESIS_SCALES, THESIS_STOP_CM, strict=True))
    lines = [
        f"{'max joint vel.':>15} {'tcp m/s':>8} {'S_v cm':>7} {'stop cm':>8} {'thesis cm':>9}  closest / reason",
    ]
    for r in rows:
        th = thesis.get(r["speed_scale"])
        lines.append(
            f"{'q0 x ' + format(r['speed_scale'], '.1f'):>15} {r['tcp_speed_mps']:8.3f} {r['S_v_cm']:7.2f} "
            f"{r['stop_distance_cm']:8.2f} {f'{th:.4f}' if th else '-':>9}  {r['closest_capsule']} / {r['reason']}"
        )
    lines.append(f"{'mean':>15} {'':8} {'':7} {mean:8.3f} {np.mean(THESIS_STOP_CM):9.4f}")
    lines.append(f"{'std (n-1)':>15} {'':8} {'':7} {std:8.3f} {np.std(THESIS_STOP_CM, ddof=1):9.4f}")
    lines.append(f"{'std (n)':>15} {'':8} {'':7} {std_pop:8.3f} {np.std(THESIS_STOP_CM):9.4f}")
    lines.append(f"{'min':>15} {'':8} {'':7} {minimum:8.3f} {min(THESIS_STOP_CM):9.4f}")
    return "\n".join(lines)


def reproduce_table52(cfg: Table52Config, device="cpu", rerun_path: str | Path | None = None,
                      progress: Callable | None = None) -> dict:  # fmt: skip
    """Run the Table 5.2 experiment; returns metrics (``stop_distance_cm``, ``mean_cm``, ``std_cm``, ``min_cm``, …).

    ``std_cm`` is the sample standard deviation (n − 1); ``std_pop_cm`` the population one (the thesis' σ).

    Args:
        cfg: The experiment (``cfg.effective()`` is run).
        device: Where the kernels run.
        rerun_path: Write a rerun recording (voxels, swept window, robot, obstacle) there.
        progress: Optional wrapper for the speed loop (e.g. ``tqdm``).
    """
    cfg.validate()
    eff = cfg.effective()
    exp = Experiment(eff, device)
    recorder = None
    if rerun_path is not None:
        from ._record import Recorder

        recorder = Recorder(exp, rerun_path)
    scales = list(eff.speed_scales)
    rows = []
    for scale in progress(scales) if progress else scales:
        if recorder is not None:
            recorder.begin_run(scale)
        r = exp.run(scale, recorder)
        log.info("q0 x %.1f: v = %.3f m/s, stop distance %.2f cm (%s)", scale, r.tcp_speed_mps,
                 100 * r.stop_distance_m, r.reason)  # fmt: skip
        rows.append(
            {
                "speed_scale": scale,
                "tcp_speed_mps": r.tcp_speed_mps,
                "stop_distance_cm": 100.0 * r.stop_distance_m,
                "S_v_cm": 100.0 * r.S_v_at_detect_m,
                "gap_at_detection_cm": 100.0 * r.gap_at_detect_m,
                "t_detect_s": r.t_detect_s,
                "closest_capsule": r.closest_capsule,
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
    std = float(d.std(ddof=1)) if len(d) > 1 else 0.0
    util = [r["utilization_dynamic_over_static"] for r in rows if math.isfinite(r["utilization_dynamic_over_static"])]
    sep = eff.separation()
    return {
        "stop_distance_cm": d.tolist(),
        "mean_cm": float(d.mean()),
        "std_cm": std,
        "min_cm": float(d.min()),
        "max_cm": float(d.max()),
        "separation_cm": 100.0 * eff.separation_m,
        "never_below_separation": bool(d.min() >= 100.0 * eff.separation_m),
        "voxel_size_cm": 100.0 * eff.voxel_size,
        "speed_scales": scales,
        "rows": rows,
        "std_pop_cm": float(d.std()),
        "table": format_table(rows, float(d.mean()), std, float(d.min()), float(d.std())),
        "thesis": {
            "stop_distance_cm": list(THESIS_STOP_CM),
            "mean_cm": float(np.mean(THESIS_STOP_CM)),
            "std_cm": float(np.std(THESIS_STOP_CM, ddof=1)),
        },  # fmt: skip
        "model": {
            "T_R_s": sep.reaction_time_s,
            "T_B_s": sep.stopping_time_s,
            "brake_ramp_s": eff.brake_ramp_s,
            "formula": sep.formula,
            "speed_source": sep.speed_source,
            "metric": sep.metric,
            "sweep_inflation_max_mm": 1e3 * float(exp.sweep.inflation.max()),
            "self_margin_m": eff.margin(),
        },  # fmt: skip
        "workspace_utilization_dynamic_over_static": float(np.mean(util)) if util else None,
        "swept_voxels_static_total": exp.sweep.n_swept,
    }
