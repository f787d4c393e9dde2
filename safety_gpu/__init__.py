"""safety_gpu — voxel collision detection with dynamic swept volumes (thesis §5), Warp kernels on CPU and GPU.

The safety cycle: sensor frames (depth images back-projected in the kernel, or point clouds) → per-sensor
occupancy bits of a :class:`VoxelGrid` (self-removal of the robot at its capture-time pose); the current
``q, q̇`` → the robot's place on its known trajectory → ``S_v`` (Eq 5.2, or the ISO/TS 15066 variant) →
the window ahead (the braking envelope with an ``S_d`` margin around every capsule, or the thesis' Algorithm 1
along the tcp path) → world voxels ∩ reserved voxels (broad phase on the precomputed gap-free
:class:`TrajectorySweep`, exact narrow phase on sub-voxel point extents) → :class:`SafetyResult` with a
:class:`StopReason`. :class:`SafetyMonitor` never raises and never answers "clear" on bad, missing, stale or
implausible input. The scenario simulator (:func:`simulate_run`, :class:`CellTiming`, :class:`Person`) and the
scenario study (:func:`run_study`) exercise it with the real cell's noise. See docs/SAFETY.md.

Public API only; internals live in ``_``-prefixed modules.
"""

from ._bench import BenchConfig, format_bench, run_bench
from ._calibration import SensorCalibration, calibrate_sensor, depth_to_points, robot_cloud
from ._camera import Intrinsics, check_pose, look_at
from ._collision import CollisionBuffers, SSMZones, check_collision
from ._demo import safety_demo_step
from ._geometry import RASTER_EPS, WorldCapsules, capsule_box_distance, float32_error_bound
from ._grid import (
    COUNTERS,
    MAX_GRID_EXTENT_M,
    Occupancy,
    VoxelGrid,
    decode_bits,
    default_grid,
    subvoxel_box,
    voxelize_depth,
    voxelize_points,
)
from ._monitor import MonitorConfig, SafetyMonitor, SafetyResult, StopReason
from ._robot_volume import RobotVolume, SweepInstances, sweep_bits, sweep_instances
from ._scenario import (
    CellTiming,
    ObstacleScene,
    PathMotion,
    PathSampler,
    RunRecord,
    lin_path,
    simulate_run,
    solve_ik,
    tcp_speed_limit,
)
from ._sensors import Box, BoxSet, DepthCamera, render_depth
from ._study import (
    KINDS,
    PATHS,
    Person,
    StudyConfig,
    approach_zones,
    person_grid,
    run_study,
    study_path,
    summarize_study,
)
from ._swept import SeparationParams, TrajectorySweep, separation_distance
from ._table52 import Experiment, Table52Config, reproduce_table52

__all__ = [
    "COUNTERS",
    "KINDS",
    "MAX_GRID_EXTENT_M",
    "PATHS",
    "RASTER_EPS",
    "BenchConfig",
    "Box",
    "BoxSet",
    "CellTiming",
    "CollisionBuffers",
    "DepthCamera",
    "Experiment",
    "Intrinsics",
    "MonitorConfig",
    "Occupancy",
    "PathMotion",
    "PathSampler",
    "Person",
    "RobotVolume",
    "RunRecord",
    "SSMZones",
    "SafetyMonitor",
    "SafetyResult",
    "SensorCalibration",
    "ObstacleScene",
    "SeparationParams",
    "StopReason",
    "StudyConfig",
    "SweepInstances",
    "Table52Config",
    "TrajectorySweep",
    "VoxelGrid",
    "WorldCapsules",
    "calibrate_sensor",
    "approach_zones",
    "capsule_box_distance",
    "check_collision",
    "check_pose",
    "decode_bits",
    "default_grid",
    "safety_demo_step",
    "depth_to_points",
    "float32_error_bound",
    "format_bench",
    "lin_path",
    "person_grid",
    "look_at",
    "render_depth",
    "reproduce_table52",
    "robot_cloud",
    "run_bench",
    "run_study",
    "separation_distance",
    "simulate_run",
    "solve_ik",
    "study_path",
    "subvoxel_box",
    "summarize_study",
    "sweep_bits",
    "sweep_instances",
    "tcp_speed_limit",
    "voxelize_depth",
    "voxelize_points",
]
