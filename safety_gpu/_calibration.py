"""Sensor calibration (thesis §5.1.1, Table 5.1): the extrinsics ``T_S,k`` of a depth sensor from its view of the robot.

The robot stands at a known ``q0``. Its cloud is synthesized from the model's capsules (:func:`robot_cloud`: the
links, the F/T sensor and the tool of :class:`~safety_gpu.RobotVolume`; the union surface only, nothing below the
floor). The sensor's cloud (e.g. :func:`depth_to_points` of a depth image) is cut to a range (the thesis'
"cutoff"), large flat patches (floor, walls, box faces) are removed, and the rest is registered to the synthetic
cloud with :func:`cfw_learn.pbd.register`: ``T_S,k = T_base_sensor``. Stage timings follow Table 5.1.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from cfw_learn import RobotModel
from cfw_learn.pbd import RegistrationResult, check_cloud, register, remove_planar_patches, voxel_downsample

from ._robot_volume import RobotVolume

log = logging.getLogger(__name__)

__all__ = ["SensorCalibration", "calibrate_sensor", "depth_to_points", "robot_cloud"]


def depth_to_points(depth, intrinsics, max_range: float | None = None) -> np.ndarray:
    """Back-project a z-depth image ``(H, W)`` (m; 0/NaN = no return) to sensor-frame points ``(n, 3)``.

    ``intrinsics``: ``(fx, fy, cx, cy)`` or an object with those attributes (OpenCV pinhole, pixel centres at
    integer coordinates). Pixels beyond ``max_range`` (z) are cut off.
    """
    d = np.asarray(depth.numpy() if hasattr(depth, "numpy") else depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be a (H, W) image, got shape {d.shape}")
    fx, fy, cx, cy = (
        (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy) if hasattr(intrinsics, "fx") else intrinsics
    )
    v, u = np.nonzero(np.isfinite(d) & (d > 0) & (d <= (max_range if max_range is not None else np.inf)))
    z = d[v, u]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)


def _capsule_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    u = np.clip(((p - a) @ ab) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(p))
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1) - r


def robot_cloud(model: RobotModel, q0, spacing: float = 0.005, floor_z: float | None = 0.0, seed=0):
    """Synthetic cloud of the robot at ``q0``: the union surface of its capsules, in the base frame.

    Args:
        model: The robot (link capsules, F/T sensor, tool).
        q0: Joint vector ``(6,)`` (rad).
        spacing: About one point per ``spacing²`` of surface (m).
        floor_z: Drop points below this height (not visible through the floor); ``None`` keeps all.
        seed: Sampling seed.

    Returns:
        ``(points (n, 3), outward normals (n, 3))``.
    """
    q = model.check_q(np.asarray(q0, dtype=np.float64).reshape(1, -1), "q0")
    vol = RobotVolume(model, "cpu")  # its capsule list: links, F/T sensor, tool
    frames = vol.kin.fk(q)[0].cpu().numpy()
    rng = np.random.default_rng(seed)
    world = []
    for f, p0, p1, r in zip(vol.frame_index, vol.p0, vol.p1, vol.radius, strict=True):
        T = frames[f]
        world.append((T[:3, :3] @ p0 + T[:3, 3], T[:3, :3] @ p1 + T[:3, 3], float(r)))
    pts, nrm = [], []
    for k, (a, b, r) in enumerate(world):
        L = float(np.linalg.norm(b - a))
        axis = (b - a) / L if L > 0 else np.array([0.0, 0.0, 1.0])
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        n_side = int(2 * np.pi * r * L / spacing**2)
        n_sph = max(int(4 * np.pi * r * r / spacing**2), 8)
        phi = rng.uniform(0, 2 * np.pi, n_side)
        u_side = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        p_side = a + rng.uniform(0, L, n_side)[:, None] * axis + r * u_side
        u_sph = rng.normal(size=(n_sph, 3))
        u_sph /= np.linalg.norm(u_sph, axis=1, keepdims=True)
        p_sph = np.where((u_sph @ axis >= 0)[:, None], b, a) + r * u_sph
        p, u = np.concatenate([p_side, p_sph]), np.concatenate([u_side, u_sph])
        n = len(p)
        keep = np.ones(n, bool)
        for j, (a2, b2, r2) in enumerate(world):
            if j != k:
                keep &= _capsule_dist(p, a2, b2, r2) > 1e-9
        if floor_z is not None:
            keep &= p[:, 2] >= floor_z
        pts.append(p[keep])
        nrm.append(u[keep])
    return np.concatenate(pts), np.concatenate(nrm)


@dataclass(frozen=True)
class SensorCalibration:
    """Sensor extrinsics from :func:`calibrate_sensor`: ``T_base_sensor`` (= ``T_S,k``), the registration, timings."""

    T_base_sensor: np.ndarray = field(repr=False)
    registration: RegistrationResult
    timings: dict[str, float]


def calibrate_sensor(
    cloud,
    model: RobotModel,
    q0,
    voxel: float = 0.01,
    max_range: float | None = 4.0,
    remove_planes: bool = True,
    plane_min_width: float = 0.25,
    anchors: int = 8,
    model_spacing: float = 0.005,
    min_fitness: float = 0.5,
    **kwargs,
) -> SensorCalibration:
    """Sensor calibration of §5.1.1: register the sensor's cloud of the robot at ``q0`` to the synthetic robot cloud.

    Stages (Table 5.1): *cutoff* — drop points beyond ``max_range`` and large flat patches (floor, walls, tables,
    box faces: :func:`remove_planar_patches`, ``voxel`` threshold, ``plane_min_width`` wide); *robot detection* —
    the global stage of :func:`register` on what remains (clutter is handled by the trimmed scores and the extra
    ``anchors``); *fine tuning* — point-to-plane ICP.

    Args:
        cloud: The sensor's points ``(N, 3)`` in its own frame (e.g. :func:`depth_to_points` of a depth image).
        model: The robot model.
        q0: The known joint vector at capture time ``(6,)``.
        voxel: Global-stage voxel (m).
        max_range: Cutoff distance from the sensor (m; ``None`` = none).
        remove_planes: Remove flat patches at least ``plane_min_width`` (m) wide in both directions.
        plane_min_width: See ``remove_planes`` (the widest flat strip a capsule link yields is ~0.1 m).
        anchors: Extra translation starts of the multistart search (clutter), see :func:`global_multistart`.
        model_spacing: Synthetic-cloud spacing (m).
        min_fitness: The fitness gate of :func:`~cfw_learn.pbd.register`. What remains after the cutoff still holds
            clutter (the box obstacle of Table 5.1's scene leaves a fitness of ~0.7 at the true pose), so the gate is
            lower than for a scan of the object alone; the penetration check (the robot's capsules are solid)
            rejects poses that put the cloud inside the robot. A result that fails either warns and has
            ``registration.accepted == False``.
        **kwargs: Passed to :func:`register` (``global_method``, ``refine``, ``device``, ``seed``, ...).

    Returns:
        :class:`SensorCalibration` with ``T_base_sensor`` (= ``T_S,k``).

    Raises:
        ValueError: An empty cloud (before or after the cutoff), no robot-sized cluster, a bad ``q0``.
    """
    t0 = time.perf_counter()
    p = check_cloud(cloud, "cloud")
    p = p[np.linalg.norm(p, axis=1) > 1e-9]
    if max_range is not None:
        p = p[np.linalg.norm(p, axis=1) <= max_range]
    p = voxel_downsample(check_cloud(p, "cloud after the range cutoff", 6), voxel)
    if remove_planes:
        p = remove_planar_patches(p, voxel, plane_min_width, seed=kwargs.get("seed", 0))[0]
    check_cloud(p, "cloud after the cutoff", 6)
    t_cut = time.perf_counter() - t0
    tgt, tgt_n = robot_cloud(model, q0, model_spacing)
    kwargs.setdefault("viewpoint", np.zeros(3))
    kwargs.setdefault("anchors", anchors)
    best = register(p, tgt, tgt_n, voxel=voxel, min_fitness=min_fitness, **kwargs)
    timings = {"cutoff": t_cut, **best.timings, "total": time.perf_counter() - t0}
    log.info("calibrate_sensor: %s, fitness %.3f, %.2f s", best.path, best.fitness, timings["total"])
    return SensorCalibration(best.T_target_source, best, timings)
