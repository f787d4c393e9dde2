"""The safety cycle: sensor frames → world voxels; ``q, q̇`` → window → collision → STOP with a reason.

:class:`SafetyMonitor` never raises from :meth:`~SafetyMonitor.update_depth`,
:meth:`~SafetyMonitor.update_points` or :meth:`~SafetyMonitor.check`: malformed input answers
:attr:`StopReason` ≠ ``CLEAR`` with a human-readable detail, and the robot stops. "Clear" is only returned
when every sensor delivered a valid frame recently, the state is finite and within limits, the robot is
on its planned path and inside the grid, and no sensed voxel lies in the reserved window.
"""

import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import warp as wp

from ._camera import Intrinsics
from ._collision import H_COUNT, H_DYN, H_STATIC, CollisionBuffers, SSMZones, check_collision
from ._geometry import WorldCapsules
from ._grid import C_OUT_OF_GRID, C_SELF, C_VOXELIZED, Occupancy, voxelize_depth, voxelize_points
from ._swept import (
    F_DEV,
    F_SCUR,
    F_SV,
    F_VR,
    I_HINT,
    I_KCUR,
    I_KEND,
    I_KEY,
    N_FSTATE,
    N_ISTATE,
    NO_INDEX,
    SeparationParams,
    TrajectorySweep,
    launch_window,
)

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles
log = logging.getLogger(__name__)


class StopReason(StrEnum):
    """Why the safety cycle answered (``CLEAR`` is the only non-stop)."""

    CLEAR = "clear"
    COLLISION = "collision_predicted"
    SEPARATION = "separation_zone"
    EMPTY_CLOUD = "empty_cloud"
    OFF_TRAJECTORY = "off_trajectory"
    ROBOT_OUTSIDE_GRID = "robot_outside_grid"
    INVALID_STATE = "invalid_state"
    INVALID_TIME = "invalid_time"
    NO_SENSOR_DATA = "no_sensor_data"
    STALE_SENSOR = "stale_sensor"
    SENSOR_FAULT = "sensor_fault"
    INTERNAL_ERROR = "internal_error"


_DEVICE_REASONS = (
    StopReason.CLEAR,
    StopReason.COLLISION,
    StopReason.SEPARATION,
    StopReason.EMPTY_CLOUD,
    StopReason.OFF_TRAJECTORY,
    StopReason.ROBOT_OUTSIDE_GRID,
)
(
    R_STOP,
    R_CODE,
    R_KHIT,
    R_DHIT,
    R_SCALE,
    R_SV,
    R_VR,
    R_KCUR,
    R_KEND,
    R_SCUR,
    R_DEV,
    R_MIND,
    R_NCOL,
    R_KSTAT,
    R_DSTAT,
    R_BAD,
) = range(16)  # noqa: E501
N_RESULT = 16


@dataclass(frozen=True)
class MonitorConfig:
    """Safety-cycle settings.

    Attributes:
        separation: ``S_v`` parameters (Eq 5.2 / ISO variant, speed source, metric).
        ssm: Speed & separation zones.
        ssm_enabled: Compute the separation distance and speed scale.
        max_sensor_age_s: A sensor frame older than this (capture time vs check time) → STOP.
        min_valid_points: A frame with fewer finite in-range returns (in the grid, outside it, or on the
            robot) → STOP ``empty_cloud``.
        self_filter: Remove the robot's own points (at the capture-time ``q``).
        self_margin_m: Self-removal margin beyond the capsule radius (m). Anything within it is invisible.
        max_path_deviation_m: Bound ``Σ R_j |q_j − q_path_j|`` above which the robot is off its path
            (default: the sweep's ``path_tolerance``, the pad the reserved volume was built with).
        backtrack_segments: The robot is searched on the path from ``k_prev − backtrack`` onward.
        limit_tolerance_rad: Slack on the joint limits (rad).
        speed_tolerance: Allowed excess of ``|q̇|`` over the model's speed limits (fraction).
        narrow_phase: Refine colliding voxels with the exact capsule test of their sub-voxel point boxes
            (off: a voxel collides as soon as its cube meets a swept capsule — up to a voxel earlier).
    """

    separation: SeparationParams = field(default_factory=SeparationParams)
    ssm: SSMZones = field(default_factory=SSMZones)
    ssm_enabled: bool = True
    max_sensor_age_s: float = 0.2
    min_valid_points: int = 1
    self_filter: bool = True
    self_margin_m: float = 0.01
    max_path_deviation_m: float | None = None
    backtrack_segments: int = 2
    limit_tolerance_rad: float = 1e-3
    speed_tolerance: float = 0.05
    narrow_phase: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.separation, SeparationParams) or not isinstance(self.ssm, SSMZones):
            raise ValueError("MonitorConfig.separation / .ssm must be SeparationParams / SSMZones")
        for name in ("max_sensor_age_s", "self_margin_m", "limit_tolerance_rad", "speed_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and 0 <= v <= 10):
                raise ValueError(f"monitor.{name} = {v!r}: expected a finite number in [0, 10]")
        if not isinstance(self.min_valid_points, int) or self.min_valid_points < 1:
            raise ValueError(f"monitor.min_valid_points = {self.min_valid_points!r}: expected an integer >= 1")
        if not isinstance(self.backtrack_segments, int) or self.backtrack_segments < 0:
            raise ValueError(f"monitor.backtrack_segments = {self.backtrack_segments!r}: expected an integer >= 0")
        d = self.max_path_deviation_m
        if d is not None and not (isinstance(d, int | float) and math.isfinite(d) and 0 <= d <= 1):
            raise ValueError(f"monitor.max_path_deviation_m = {d!r}: expected None or a distance in [0, 1] m")


@dataclass(frozen=True)
class SafetyResult:
    """One answer of the safety cycle.

    Attributes:
        stop: True unless ``reason`` is ``CLEAR``.
        reason: Why.
        detail: Human-readable context (which sensor, which value).
        t: Check time (s).
        speed_scale: Allowed speed fraction (0 on every stop).
        first_hit_sample: Start sample of the first colliding segment in the window (``None``: none).
        hit_distance_m: Path length from the current position to it (m).
        static_hit_sample: First colliding segment of the static (whole remaining path) volume.
        S_v: Reserved length (m); ``v_R``: robot speed used (m/s).
        window: ``(k_cur, k_end)``: reserved segments ``k_cur … k_end − 1``.
        path_position_m: Tcp path length at the current position (m).
        path_deviation_m: Bound on the distance of any robot point from its place on the path (m).
        min_separation_m: Lower bound of the obstacle–robot gap (m; ``inf`` without obstacles/SSM).
        n_colliding_voxels: Occupied voxels inside the window.
    """

    stop: bool
    reason: StopReason
    detail: str = ""
    t: float = float("nan")
    speed_scale: float = 0.0
    first_hit_sample: int | None = None
    hit_distance_m: float | None = None
    static_hit_sample: int | None = None
    S_v: float = float("nan")
    v_R: float = float("nan")
    window: tuple[int, int] | None = None
    path_position_m: float = float("nan")
    path_deviation_m: float = float("nan")
    min_separation_m: float = float("inf")
    n_colliding_voxels: int = 0

    @property
    def clear(self) -> bool:
        """True when the robot may continue."""
        return not self.stop


@wp.kernel
def _reset_kernel(
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
):
    istate_out[I_KEY] = NO_INDEX
    istate_out[I_KCUR] = NO_INDEX
    istate_out[I_KEND] = NO_INDEX


@wp.kernel
def _finalize_kernel(
    # Model:
    n_samples: int,
    s_path: wp.array(dtype=float),
    outside_prefix: wp.array(dtype=wp.int32),
    grid_lo: wp.vec3,
    grid_hi: wp.vec3,
    zones: wp.array(dtype=wp.vec2),
    n_zones: int,
    # Data in:
    fstate_in: wp.array(dtype=float),
    hits_in: wp.array(dtype=wp.int32),
    min_dist_in: wp.array(dtype=float),
    counters_in: wp.array3d(dtype=wp.int32),
    cap_lo_in: wp.array(dtype=wp.vec3),
    cap_hi_in: wp.array(dtype=wp.vec3),
    max_dev: float,
    min_valid: int,
    backtrack: int,
    ssm_on: int,
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
    result_out: wp.array(dtype=float),
):
    k0 = istate_out[I_KCUR]
    k_end = wp.min(istate_out[I_KEND], n_samples - 1)
    k1 = k_end - 1
    s_cur = fstate_in[F_SCUR]
    code = wp.int32(0)
    bad = wp.int32(-1)
    for s in range(counters_in.shape[0]):
        valid = wp.int32(0)
        for j in range(counters_in.shape[2]):
            valid += counters_in[s, C_VOXELIZED, j] + counters_in[s, C_OUT_OF_GRID, j] + counters_in[s, C_SELF, j]
        if valid < min_valid and code == 0:
            code = 3
            bad = s
    lo = cap_lo_in[0]
    hi = cap_hi_in[0]
    out_now = lo[0] < grid_lo[0] or lo[1] < grid_lo[1] or lo[2] < grid_lo[2]
    out_now = out_now or hi[0] > grid_hi[0] or hi[1] > grid_hi[1] or hi[2] > grid_hi[2]
    out_win = outside_prefix[k1 + 1] - outside_prefix[k0] > 0
    if code == 0 and (out_now or out_win):
        code = 5
    dev = fstate_in[F_DEV]
    if code == 0 and not (dev <= max_dev):
        code = 4
    k_hit = hits_in[H_DYN]
    if code == 0 and k_hit < NO_INDEX:
        code = 1
    scale = wp.float32(1.0)
    min_d = min_dist_in[0]
    if ssm_on != 0:
        for z in range(n_zones):
            if min_d < zones[z][0] and scale == 1.0:
                scale = zones[z][1]
        if code == 0 and scale <= 0.0:
            code = 2
    if code != 0:
        scale = 0.0
    if dev <= max_dev:
        istate_out[I_HINT] = wp.max(k0 - backtrack, 0)
    result_out[R_STOP] = float(code != 0)
    result_out[R_CODE] = float(code)
    result_out[R_KHIT] = -1.0
    result_out[R_DHIT] = -1.0
    if k_hit < NO_INDEX:
        result_out[R_KHIT] = float(k_hit)
        result_out[R_DHIT] = wp.max(s_path[k_hit] - s_cur, 0.0)
    k_st = hits_in[H_STATIC]
    result_out[R_KSTAT] = -1.0
    result_out[R_DSTAT] = -1.0
    if k_st < NO_INDEX:
        result_out[R_KSTAT] = float(k_st)
        result_out[R_DSTAT] = wp.max(s_path[k_st] - s_cur, 0.0)
    result_out[R_SCALE] = scale
    result_out[R_SV] = fstate_in[F_SV]
    result_out[R_VR] = fstate_in[F_VR]
    result_out[R_KCUR] = float(k0)
    result_out[R_KEND] = float(k_end)
    result_out[R_SCUR] = s_cur
    result_out[R_DEV] = dev
    result_out[R_MIND] = min_d
    result_out[R_NCOL] = float(hits_in[H_COUNT])
    result_out[R_BAD] = float(bad)


def _real_vector(x, name: str):
    """Reject non-numeric, complex, boolean and object input before any float conversion."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real numeric vector, got {x!r:.60}") from None
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a real numeric vector (float/int), got dtype {a.dtype}")
    return a


def _stop(reason: StopReason, detail: str, t: float = float("nan")) -> SafetyResult:
    return SafetyResult(True, reason, detail, t if isinstance(t, float) else float("nan"))


class SafetyMonitor:
    """Runs the safety cycle for one trajectory sweep and ``n_sensors`` sensors on the sweep's device.

    Args:
        sweep: The trajectory and its per-voxel runs (defines grid, robot and device).
        n_sensors: Number of sensors; every one must deliver fresh valid frames for a "clear".
        config: Cycle settings.
        record_hits: Keep a bitmap of colliding voxels (for visualization) — costs a memset per check.
    """

    def __init__(self, sweep: TrajectorySweep, n_sensors: int = 1, config: MonitorConfig | None = None,
                 record_hits: bool = False):  # fmt: skip
        if not isinstance(sweep, TrajectorySweep):
            raise ValueError(f"sweep must be a TrajectorySweep, got {type(sweep).__name__}")
        self.sweep, self.volume, self.grid = sweep, sweep.volume, sweep.grid
        self.config = config or MonitorConfig()
        self.model = self.volume.model
        self.device = sweep.device
        self.record_hits = bool(record_hits)
        d = self.device.warp
        self.occ = Occupancy(self.grid, n_sensors, self.device)
        self.n_sensors = n_sensors
        self.caps_now = self.volume.empty_world_capsules(1)
        self._caps_sensor = [self.volume.empty_world_capsules(1) for _ in range(n_sensors)]
        self.istate = wp.zeros(N_ISTATE, dtype=wp.int32, device=d)
        self.fstate = wp.zeros(N_FSTATE, dtype=float, device=d)
        self.coll = CollisionBuffers(self.grid.n_words, d)
        self.result = wp.zeros(N_RESULT, dtype=float, device=d)
        self.q_dev = wp.zeros(6, dtype=float, device=d)
        self.qd_dev = wp.zeros(6, dtype=float, device=d)
        prefix = np.concatenate([[0], np.cumsum(sweep.seg_outside.astype(np.int64))]).astype(np.int32)
        self._outside_prefix = wp.array(prefix, dtype=wp.int32, device=d)
        z = self.config.ssm
        zones = np.array(list(zip(z.distance_m, z.scale, strict=True)) or [(0.0, 1.0)], np.float32)
        self._zones = wp.array(zones, dtype=wp.vec2, device=d)
        self._n_zones = len(z.distance_m)
        dev = self.config.max_path_deviation_m
        self.max_deviation = sweep.path_tolerance if dev is None else dev
        self.reset()

    def reset(self) -> None:
        """Forget all sensor frames and the path position (start of a new run)."""
        self._t_frame: list[float | None] = [None] * self.n_sensors
        self._fault: list[str | None] = [None] * self.n_sensors
        self._last_q: np.ndarray | None = None
        self.occ.clear()
        self.istate.zero_()

    # -- sensors ------------------------------------------------------------------------------------
    def _begin_update(self, sensor, t_capture, q_capture) -> tuple[int, float, WorldCapsules | None]:
        s = self.occ.check_sensor(sensor)
        if isinstance(t_capture, bool) or not isinstance(t_capture, int | float | np.number):
            raise ValueError(f"t_capture = {t_capture!r}: expected a finite time (s)")
        if not math.isfinite(float(t_capture)):
            raise ValueError(f"t_capture = {t_capture!r}: expected a finite time (s)")
        caps = None
        if self.config.self_filter:
            q = self._last_q if q_capture is None else q_capture
            if q is None:
                raise ValueError("q_capture is needed for self-removal before the first check()")
            qc = self.model.check_q(_real_vector(q, "q_capture"), "q_capture")
            if qc.shape != (self.model.dof,):
                raise ValueError(f"q_capture must have shape ({self.model.dof},), got {qc.shape}")
            self._check_limits(qc, "q_capture")
            frames = self.volume.kin32.fk(qc[None])
            caps = self.volume.world_capsules(frames, out=self._caps_sensor[s])
        self.occ.clear(s)
        return s, float(t_capture), caps

    def _fail_update(self, sensor, err: Exception) -> bool:
        if isinstance(sensor, int | np.integer) and not isinstance(sensor, bool) and 0 <= sensor < self.n_sensors:
            self._fault[int(sensor)] = f"{type(err).__name__}: {err}"
        log.warning("sensor %r frame rejected: %s", sensor, err)
        return False

    def update_depth(self, sensor: int, depth, intrinsics: Intrinsics, T_world_cam, t_capture: float,
                     q_capture=None, depth_scale: float = 1.0, min_range: float = 0.05,
                     max_range: float = 10.0) -> bool:  # fmt: skip
        """Replace one sensor's voxels with a depth image (see :func:`~safety_gpu.voxelize_depth`).

        Args:
            sensor: Sensor index.
            depth: ``(H, W)`` float metres or uint16 image.
            intrinsics: The camera's intrinsics.
            T_world_cam: The camera's pose ``(4, 4)``.
            t_capture: Capture time (s, same clock as :meth:`check`).
            q_capture: Joint vector at capture time for self-removal (default: the last checked ``q``).
            depth_scale: Metres per depth unit.
            min_range: Nearest valid depth (m).
            max_range: Farthest valid depth (m).

        Returns:
            True when accepted; False when rejected (the sensor is then faulted: every check stops
            until it delivers a valid frame).
        """
        try:
            s, t, caps = self._begin_update(sensor, t_capture, q_capture)
            voxelize_depth(self.occ, depth, intrinsics, T_world_cam, sensor=s, depth_scale=depth_scale,
                           min_range=min_range, max_range=max_range, self_capsules=caps,
                           margin=self.config.self_margin_m)  # fmt: skip
        except (ValueError, TypeError) as e:
            return self._fail_update(sensor, e)
        self._t_frame[s], self._fault[s] = t, None
        return True

    def update_points(self, sensor: int, points, T_world_sensor, t_capture: float, q_capture=None) -> bool:
        """Replace one sensor's voxels with a point cloud ``(N, 3)``; see :meth:`update_depth`."""
        try:
            s, t, caps = self._begin_update(sensor, t_capture, q_capture)
            voxelize_points(self.occ, points, T_world_sensor, sensor=s, self_capsules=caps,
                            margin=self.config.self_margin_m)  # fmt: skip
        except (ValueError, TypeError) as e:
            return self._fail_update(sensor, e)
        self._t_frame[s], self._fault[s] = t, None
        return True

    # -- the check ----------------------------------------------------------------------------------
    def _check_limits(self, q: np.ndarray, name: str) -> None:
        tol = self.config.limit_tolerance_rad
        bad = np.flatnonzero((q < self.model.q_lower - tol) | (q > self.model.q_upper + tol))
        if bad.size:
            j = int(bad[0])
            lo, hi = self.model.q_lower[j], self.model.q_upper[j]
            raise ValueError(f"{name}[{j}] = {q[j]:.4g} rad is outside [{lo:.4f}, {hi:.4f}]")

    def _check_state(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        q = self.model.check_q(_real_vector(q, "q"), "q")
        qd = self.model.check_q(_real_vector(qd, "qd"), "qd")
        if q.shape != (self.model.dof,) or qd.shape != (self.model.dof,):
            raise ValueError(f"q and qd must have shape ({self.model.dof},), got {q.shape}, {qd.shape}")
        self._check_limits(q, "q")
        vmax = self.model.qd_max * (1.0 + self.config.speed_tolerance)
        bad = np.flatnonzero(np.abs(qd) > vmax)
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"|qd[{j}]| = {abs(qd[j]):.4f} rad/s exceeds the joint speed limit {vmax[j]:.4f}")
        return q, qd

    def _host_checks(self, t) -> SafetyResult | None:
        for s in range(self.n_sensors):
            if self._fault[s] is not None:
                return _stop(StopReason.SENSOR_FAULT, f"sensor {s}: {self._fault[s]}", t)
            ts = self._t_frame[s]
            if ts is None:
                return _stop(StopReason.NO_SENSOR_DATA, f"sensor {s} has delivered no frame", t)
            if ts > t + 1e-6:
                return _stop(
                    StopReason.INVALID_TIME, f"sensor {s} frame at t={ts:.4f} s is after the check t={t:.4f}", t
                )
            if t - ts > self.config.max_sensor_age_s:
                age = t - ts
                return _stop(StopReason.STALE_SENSOR, f"sensor {s} frame is {age:.3f} s old "
                             f"(limit {self.config.max_sensor_age_s:.3f} s)", t)  # fmt: skip
        return None

    def launch_check(self, frames, jac) -> None:
        """Launch the device part of a check (no host sync): window, collision, finalize.

        ``q_dev``/``qd_dev`` must hold the state; ``frames`` ``wp.array2d(mat44)`` ``(1, 11)`` and ``jac``
        ``wp.array2d(float)`` ``(6, 6)`` its FK. Capturable in a CUDA graph (fixed launch sizes).
        """
        sw, d, cfg = self.sweep, self.device.warp, self.config
        sep = cfg.separation
        self.volume.world_capsules(frames, out=self.caps_now)
        wp.launch(_reset_kernel, dim=1, outputs=[self.istate], device=d)
        c = self.caps_now
        launch_window(sw, sep, self.q_dev, self.qd_dev, jac, frames, c, self.istate, self.fstate)
        reach = cfg.ssm.reach_m if cfg.ssm_enabled else 0.0
        check_collision(sw, self.occ, self.istate, c, self.coll, reach, self.record_hits, cfg.narrow_phase)
        g = self.grid
        wp.launch(
            _finalize_kernel,
            dim=1,
            inputs=[sw.n_samples, sw.s_dev, self._outside_prefix, wp.vec3(*g.origin), wp.vec3(*g.upper), self._zones,
                    self._n_zones, self.fstate, self.coll.hits, self.coll.min_dist, self.occ.counters, c.lo, c.hi,
                    float(self.max_deviation), int(cfg.min_valid_points), int(cfg.backtrack_segments),
                    int(cfg.ssm_enabled)],
            outputs=[self.istate, self.result],
            device=d,
        )  # fmt: skip

    def decode(self, r: np.ndarray, t: float) -> SafetyResult:
        """Turn the device result vector into a :class:`SafetyResult`."""
        reason = _DEVICE_REASONS[int(r[R_CODE])]
        k_hit = int(r[R_KHIT]) if r[R_KHIT] >= 0 else None
        detail = ""
        if reason is StopReason.COLLISION:
            detail = f"{int(r[R_NCOL])} occupied voxels in the window; first at sample {k_hit}, {r[R_DHIT]:.3f} m ahead"
        elif reason is StopReason.EMPTY_CLOUD:
            detail = f"sensor {int(r[R_BAD])} has fewer than {self.config.min_valid_points} valid returns"
        elif reason is StopReason.OFF_TRAJECTORY:
            detail = f"robot is {r[R_DEV]:.4f} m (bound) off the planned path (limit {self.max_deviation:.4f} m)"
        elif reason is StopReason.ROBOT_OUTSIDE_GRID:
            detail = "the robot or its reserved window reaches outside the voxel grid"
        elif reason is StopReason.SEPARATION:
            detail = f"obstacle {r[R_MIND]:.3f} m from the robot, inside a zero-speed zone"
        return SafetyResult(
            stop=bool(r[R_STOP]),
            reason=reason,
            detail=detail,
            t=float(t),
            speed_scale=float(r[R_SCALE]),
            first_hit_sample=k_hit,
            hit_distance_m=float(r[R_DHIT]) if k_hit is not None else None,
            static_hit_sample=int(r[R_KSTAT]) if r[R_KSTAT] >= 0 else None,
            S_v=float(r[R_SV]),
            v_R=float(r[R_VR]),
            window=(int(r[R_KCUR]), int(r[R_KEND])),
            path_position_m=float(r[R_SCUR]),
            path_deviation_m=float(r[R_DEV]),
            min_separation_m=float(r[R_MIND]) if r[R_MIND] < 1e8 else float("inf"),
            n_colliding_voxels=int(r[R_NCOL]),
        )

    def check(self, q, qd, t: float) -> SafetyResult:
        """One safety check at time ``t`` for the robot state ``q`` ``(6,)``, ``q̇`` ``(6,)`` (never raises).

        Returns:
            :class:`SafetyResult`; ``stop`` is True unless the reason is ``CLEAR``.
        """
        try:
            if isinstance(t, bool) or not isinstance(t, int | float | np.number) or not math.isfinite(float(t)):
                return _stop(StopReason.INVALID_TIME, f"t = {t!r}: expected a finite time (s)")
            t = float(t)
            try:
                q, qd = self._check_state(q, qd)
            except (ValueError, TypeError) as e:
                return _stop(StopReason.INVALID_STATE, str(e), t)
            self._last_q = q
            host = self._host_checks(t)
            if host is not None:
                return host
            frames_t, jac_t = self.volume.kin32.fk_jacobian(q[None])
            self.q_dev.assign(q.astype(np.float32))
            self.qd_dev.assign(qd.astype(np.float32))
            frames = wp.from_torch(frames_t.contiguous(), dtype=wp.mat44)
            jac = wp.from_torch(jac_t[0].contiguous())
            self.launch_check(frames, jac)
            return self.decode(self.result.numpy(), t)
        except Exception as e:  # noqa: BLE001 - the safety answer to anything unexpected is STOP
            log.exception("safety check failed")
            return _stop(
                StopReason.INTERNAL_ERROR, f"{type(e).__name__}: {e}", t if isinstance(t, float) else float("nan")
            )

    def counts(self, sensor: int) -> dict[str, int]:
        """The voxelization counters of one sensor's latest frame."""
        return self.occ.counts(sensor)

    def hit_voxels(self) -> np.ndarray:
        """Linear indices of the voxels that collided in the last check (needs ``record_hits``)."""
        from ._grid import decode_bits

        return decode_bits(self.coll.hit_bits.numpy(), self.grid.n_voxels)
