"""safety_gpu — voxel collision detection with dynamic swept volumes (thesis §5), Warp kernels on CPU and GPU.

The safety cycle: sensor frames (depth images back-projected in the kernel, or point clouds) → per-sensor
occupancy bits of a :class:`VoxelGrid` (self-removal of the robot at its capture-time pose); the current
``q, q̇`` → the robot's place on its known trajectory → ``S_v`` (Eq 5.2, or the ISO/TS 15066 variant) →
the window of trajectory segments ahead (Algorithm 1) → world voxels ∩ reserved voxels (broad phase on
the precomputed gap-free :class:`TrajectorySweep`, exact narrow phase on sub-voxel point extents) →
:class:`SafetyResult` with a :class:`StopReason`. :class:`SafetyMonitor` never answers "clear" on bad,
missing or stale input. See docs/SAFETY.md.

Public API only; internals live in ``_``-prefixed modules.
"""

from ._bench import BenchConfig, format_bench, run_bench
from ._calibration import SensorCalibration, calibrate_sensor, depth_to_points, robot_cloud
from ._camera import Intrinsics, check_pose, look_at
from ._collision import CollisionBuffers, SSMZones, check_collision
from ._demo import demo_step
from ._geometry import RASTER_EPS, WorldCapsules, capsule_box_distance
from ._grid import (
    COUNTERS,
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
from ._scenario import PathMotion, PathSampler, RunRecord, lin_path, simulate_run, solve_ik, tcp_speed_limit
from ._sensors import Box, BoxSet, DepthCamera, render_depth
from ._swept import SeparationParams, TrajectorySweep, separation_distance
from ._table52 import THESIS_QD0, THESIS_SCALES, THESIS_STOP_CM, Experiment, Table52Config, reproduce_table52

__all__ = [
    "COUNTERS",
    "RASTER_EPS",
    "THESIS_QD0",
    "THESIS_SCALES",
    "THESIS_STOP_CM",
    "BenchConfig",
    "Box",
    "BoxSet",
    "CollisionBuffers",
    "DepthCamera",
    "Experiment",
    "Intrinsics",
    "MonitorConfig",
    "Occupancy",
    "PathMotion",
    "PathSampler",
    "RobotVolume",
    "RunRecord",
    "SSMZones",
    "SafetyMonitor",
    "SafetyResult",
    "SensorCalibration",
    "SeparationParams",
    "StopReason",
    "SweepInstances",
    "Table52Config",
    "TrajectorySweep",
    "VoxelGrid",
    "WorldCapsules",
    "calibrate_sensor",
    "capsule_box_distance",
    "check_collision",
    "check_pose",
    "decode_bits",
    "default_grid",
    "demo_step",
    "depth_to_points",
    "format_bench",
    "lin_path",
    "look_at",
    "render_depth",
    "reproduce_table52",
    "robot_cloud",
    "run_bench",
    "separation_distance",
    "simulate_run",
    "solve_ik",
    "subvoxel_box",
    "sweep_bits",
    "sweep_instances",
    "tcp_speed_limit",
    "voxelize_depth",
    "voxelize_points",
]
