"""The safety cycle: sensor frames → world voxels; ``q, q̇`` → window → collision → STOP with a reason.

:class:`SafetyMonitor` never raises from :meth:`~SafetyMonitor.update_depth`,
:meth:`~SafetyMonitor.update_points` or :meth:`~SafetyMonitor.check`: every exception is caught and classified,
and the answer is a :class:`StopReason` ≠ ``CLEAR`` with a human-readable detail.

**One sensor state machine.** Each sensor is *missing* (no frame since the reset), *valid* (its last frame was
accepted) or *faulted* (its last frame failed validation or raised anything). A frame is accepted only if every
argument validates, its capture time is after the sensor's previous accepted frame, and voxelizing it raised
nothing. A check answers ``CLEAR`` only when every sensor is valid, its frame is fresh (not older than
``max_sensor_age_s``, not after the check time) and plausible (enough valid returns for its resolution, some of
them inside the grid), the check time has not gone backwards, the state is finite and within limits, the robot
is on its path, moving forward along it, inside the grid, and no sensed voxel lies in the reserved window.
A faulted, stale, implausible or missing sensor stops the robot until that sensor delivers a fresh valid frame.
"""

import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import warp as wp

from ._camera import Intrinsics, finite_scalar
from ._collision import H_COUNT, H_DYN, H_STATIC, CollisionBuffers, SSMZones, check_collision
from ._geometry import WorldCapsules
from ._grid import (
    C_OUT_OF_GRID,
    C_SELF,
    C_VOXELIZED,
    Occupancy,
    launch_depth,
    launch_points,
    prepare_depth,
    prepare_points,
)
from ._swept import (
    A_DT,
    A_VH,
    F_ACC,
    F_DEV,
    F_MARGIN,
    F_SCUR,
    F_SPEED,
    F_SV,
    F_VR,
    F_VREACH,
    I_HINT,
    I_KCUR,
    I_KEND,
    I_KEY,
    I_LATE,
    I_REV,
    KEY_CAPS,
    N_AUX,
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
    IMPLAUSIBLE_FRAME = "implausible_frame"
    REVERSE_MOTION = "reverse_motion"
    LATE_CHECK = "late_check"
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
    StopReason.IMPLAUSIBLE_FRAME,
    StopReason.REVERSE_MOTION,
    StopReason.LATE_CHECK,
)
(R_STOP, R_CODE, R_KHIT, R_DHIT, R_SCALE, R_SV, R_VR, R_KCUR, R_KEND, R_SCUR, R_DEV, R_MIND, R_NCOL, R_KSTAT, R_DSTAT,
 R_BAD, R_CAP, R_BADKIND, R_VREACH, R_ACC, R_MARGIN, R_REV, R_SPEED) = range(23)  # fmt: skip
N_RESULT = 24
C_EMPTY, C_IMPLAUSIBLE, C_OUTSIDE, C_OFF, C_REVERSE, C_LATE, C_COLLISION, C_SEPARATION = 3, 6, 5, 4, 7, 8, 1, 2


@dataclass(frozen=True)
class MonitorConfig:
    """Safety-cycle settings.

    Attributes:
        separation: ``S_v`` parameters (Eq 5.2 / ISO variant, window variant, speed source, metric).
        ssm: Speed & separation zones.
        ssm_enabled: Compute the separation distance and speed scale.
        max_sensor_age_s: A sensor frame older than this (capture time vs check time) → STOP.
        min_valid_points: A frame with fewer finite in-range returns (in the grid, outside it, or on the
            robot) → STOP ``empty_cloud``.
        min_valid_fraction: A frame whose valid returns are fewer than this fraction of its pixels / points →
            STOP ``implausible_frame`` (a covered lens, a wrong depth scale); so is a frame none of whose valid
            returns lies inside the grid (a wrong pose).
        self_filter: Remove the robot's own points (at the capture-time ``q``).
        self_margin_m: Self-removal margin beyond the capsule radius (m). Anything within it is invisible.
        max_path_deviation_m: Bound ``Σ R_j |q_j − q_path_j|`` above which the robot is off its path
            (default: the sweep's ``path_tolerance``, the pad the reserved volume was built with).
        backtrack_segments: The robot is searched on the path from ``k_prev − backtrack`` onward.
        reverse_speed_mps: Moving backwards along the path faster than this (lever-arm bound of any point's
            speed) → STOP ``reverse_motion``: the monitor reserves space only in the planned direction.
        reverse_distance_m: Falling back more than this (lever-arm bound) behind the farthest position reached
            → STOP ``reverse_motion``.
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
    min_valid_fraction: float = 0.01
    self_filter: bool = True
    self_margin_m: float = 0.01
    max_path_deviation_m: float | None = None
    backtrack_segments: int = 2
    reverse_speed_mps: float = 0.01
    reverse_distance_m: float = 0.01
    limit_tolerance_rad: float = 1e-3
    speed_tolerance: float = 0.05
    narrow_phase: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.separation, SeparationParams) or not isinstance(self.ssm, SSMZones):
            raise ValueError("MonitorConfig.separation / .ssm must be SeparationParams / SSMZones")
        for name in (
            "max_sensor_age_s",
            "self_margin_m",
            "limit_tolerance_rad",
            "speed_tolerance",
            "reverse_speed_mps",
            "reverse_distance_m",
            "min_valid_fraction",
        ):
            v = finite_scalar(getattr(self, name), f"monitor.{name}", "a finite number in [0, 10]")
            if not 0 <= v <= 10:
                raise ValueError(f"monitor.{name} = {v!r}: expected a finite number in [0, 10]")
        if self.min_valid_fraction > 1:
            raise ValueError(f"monitor.min_valid_fraction = {self.min_valid_fraction!r}: expected a fraction in [0, 1]")
        n = self.min_valid_points
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"monitor.min_valid_points = {n!r}: expected an integer >= 1")
        if not isinstance(self.backtrack_segments, int) or self.backtrack_segments < 0:
            raise ValueError(f"monitor.backtrack_segments = {self.backtrack_segments!r}: expected an integer >= 0")
        d = self.max_path_deviation_m
        if d is not None and not 0 <= finite_scalar(d, "monitor.max_path_deviation_m", "None or [0, 1] m") <= 1:
            raise ValueError(f"monitor.max_path_deviation_m = {d!r}: expected None or a distance in [0, 1] m")


@dataclass(frozen=True)
class SafetyResult:
    """One answer of the safety cycle.

    Attributes:
        stop: True unless ``reason`` is ``CLEAR``.
        reason: Why.
        detail: Human-readable context (which sensor, which value, which link).
        t: Check time (s).
        speed_scale: Allowed speed fraction (0 on every stop).
        first_hit_sample: First sample whose configuration (its swept segment, or with ``protect="robot"`` its
            ``S_d`` margin) meets a sensed voxel inside the window (``None``: none).
        hit_distance_m: Tcp path length from the current position to it (m).
        hit_capsule: The robot capsule that met it (``None`` where unknown: the cube test without narrow phase).
        static_hit_sample: First colliding segment of the static (whole remaining path) volume.
        S_v: Reserved length (m) (Eq 5.2 with ``v_reach``); ``v_R``: robot speed used (m/s).
        v_reach: ``v_R + max(a, 0)·T_R`` (m/s); ``accel_mps2``: the ``a`` used.
        margin_m: The spatial margin ``S_d`` (+ human term) around every capsule (``protect="robot"``).
        window: ``(k_cur, k_end)``: reserved segments ``k_cur … k_end − 1`` (the braking envelope for
            ``protect="robot"``).
        path_position_m: Tcp path length at the current position (m).
        path_speed_mps: Signed tcp speed along the path (m/s; negative: backwards).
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
    hit_capsule: str | None = None
    static_hit_sample: int | None = None
    S_v: float = float("nan")
    v_R: float = float("nan")
    v_reach: float = float("nan")
    accel_mps2: float = float("nan")
    margin_m: float = float("nan")
    window: tuple[int, int] | None = None
    path_position_m: float = float("nan")
    path_speed_mps: float = float("nan")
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
    istate_out[I_REV] = 0
    istate_out[I_LATE] = 0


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
    min_valid_in: wp.array(dtype=wp.int32),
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
    bad_kind = wp.int32(-1)
    for s in range(counters_in.shape[0]):
        valid = wp.int32(0)
        inside = wp.int32(0)
        for j in range(counters_in.shape[2]):
            vox = counters_in[s, C_VOXELIZED, j] + counters_in[s, C_SELF, j]
            inside += vox
            valid += vox + counters_in[s, C_OUT_OF_GRID, j]
        if code == 0:
            if valid < min_valid:
                code = C_EMPTY
                bad = s
            elif valid < min_valid_in[s]:
                code = C_IMPLAUSIBLE
                bad = s
                bad_kind = 0
            elif inside == 0:
                code = C_IMPLAUSIBLE
                bad = s
                bad_kind = 1
    lo = cap_lo_in[0]
    hi = cap_hi_in[0]
    out_now = lo[0] < grid_lo[0] or lo[1] < grid_lo[1] or lo[2] < grid_lo[2]
    out_now = out_now or hi[0] > grid_hi[0] or hi[1] > grid_hi[1] or hi[2] > grid_hi[2]
    out_win = outside_prefix[k1 + 1] - outside_prefix[k0] > 0
    if code == 0 and (out_now or out_win):
        code = C_OUTSIDE
    dev = fstate_in[F_DEV]
    if code == 0 and not (dev <= max_dev):
        code = C_OFF
    if code == 0 and istate_out[I_REV] != 0:
        code = C_REVERSE
    if code == 0 and istate_out[I_LATE] != 0:
        code = C_LATE
    key = hits_in[H_DYN]
    k_hit = NO_INDEX
    if key < NO_INDEX:
        k_hit = key // KEY_CAPS
    if code == 0 and k_hit < NO_INDEX:
        code = C_COLLISION
    scale = wp.float32(1.0)
    min_d = min_dist_in[0]
    if ssm_on != 0:
        for z in range(n_zones):
            if min_d < zones[z][0] and scale == 1.0:
                scale = zones[z][1]
        if code == 0 and scale <= 0.0:
            code = C_SEPARATION
    if code != 0:
        scale = 0.0
    if dev <= max_dev:
        istate_out[I_HINT] = wp.max(k0 - backtrack, 0)
    result_out[R_STOP] = float(code != 0)
    result_out[R_CODE] = float(code)
    result_out[R_KHIT] = -1.0
    result_out[R_DHIT] = -1.0
    result_out[R_CAP] = -1.0
    if k_hit < NO_INDEX:
        result_out[R_KHIT] = float(k_hit)
        result_out[R_DHIT] = wp.max(s_path[k_hit] - s_cur, 0.0)
        result_out[R_CAP] = float(key % KEY_CAPS)
    k_st = hits_in[H_STATIC]
    result_out[R_KSTAT] = -1.0
    result_out[R_DSTAT] = -1.0
    if k_st < NO_INDEX:
        result_out[R_KSTAT] = float(k_st)
        result_out[R_DSTAT] = wp.max(s_path[k_st] - s_cur, 0.0)
    result_out[R_SCALE] = scale
    result_out[R_SV] = fstate_in[F_SV]
    result_out[R_VR] = fstate_in[F_VR]
    result_out[R_VREACH] = fstate_in[F_VREACH]
    result_out[R_ACC] = fstate_in[F_ACC]
    result_out[R_MARGIN] = fstate_in[F_MARGIN]
    result_out[R_SPEED] = fstate_in[F_SPEED]
    result_out[R_REV] = float(istate_out[I_REV])
    result_out[R_KCUR] = float(k0)
    result_out[R_KEND] = float(k_end)
    result_out[R_SCUR] = s_cur
    result_out[R_DEV] = dev
    result_out[R_MIND] = min_d
    result_out[R_NCOL] = float(hits_in[H_COUNT])
    result_out[R_BAD] = float(bad)
    result_out[R_BADKIND] = float(bad_kind)


def _real_vector(x, name: str) -> np.ndarray:
    """Reject non-numeric, complex, boolean and object input before any float conversion (any failure → ValueError)."""
    try:
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        a = np.asarray(x)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, the value is not a joint vector
        raise ValueError(f"{name} must be a real numeric vector, got {type(x).__name__}") from None
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a real numeric vector (float/int), got dtype {a.dtype}")
    return a


def _stop(reason: StopReason, detail: str, t: float = float("nan")) -> SafetyResult:
    return SafetyResult(True, reason, detail, t if isinstance(t, float) else float("nan"))


def _describe(err: BaseException) -> str:
    try:
        text = str(err)
    except Exception:  # noqa: BLE001 - an exception whose message itself raises
        text = "<unprintable>"
    return f"{type(err).__name__}: {text[:300]}"


class SafetyMonitor:
    """Runs the safety cycle for one trajectory sweep and ``n_sensors`` sensors on the sweep's device.

    Args:
        sweep: The trajectory and its per-voxel runs (defines grid, robot and device).
        n_sensors: Number of sensors; every one must deliver fresh valid frames for a "clear".
        config: Cycle settings.
        record_hits: Keep a bitmap of colliding voxels (for visualization) — costs a memset per check.
    """

    def __init__(
        self, sweep: TrajectorySweep, n_sensors: int = 1, config: MonitorConfig | None = None, record_hits: bool = False
    ):
        if not isinstance(sweep, TrajectorySweep):
            raise ValueError(f"sweep must be a TrajectorySweep, got {type(sweep).__name__}")
        if config is not None and not isinstance(config, MonitorConfig):
            raise ValueError(f"config must be a MonitorConfig, got {type(config).__name__}")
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
        self.aux = wp.zeros(N_AUX, dtype=float, device=d)
        self.coll = CollisionBuffers(self.grid.n_words, d)
        self.result = wp.zeros(N_RESULT, dtype=float, device=d)
        self.q_dev = wp.zeros(6, dtype=float, device=d)
        self.qd_dev = wp.zeros(6, dtype=float, device=d)
        self.min_valid = wp.zeros(n_sensors, dtype=wp.int32, device=d)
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
        """Forget all sensor frames, the clocks and the path position (start of a new run)."""
        self._t_frame: list[float | None] = [None] * self.n_sensors
        self._t_accepted: list[float | None] = [None] * self.n_sensors
        self._fault: list[str | None] = [None] * self.n_sensors
        self._min_valid_host = np.ones(self.n_sensors, np.int32)
        self.min_valid.assign(self._min_valid_host)
        self._last_q: np.ndarray | None = None
        self._t_check: float | None = None
        self._t_device: float | None = None
        self._n_unknown = self._n_faults = 0
        self.occ.clear()
        self.istate.zero_()
        self.fstate.zero_()

    def sensor_state(self, sensor: int) -> str:
        """``"missing"``, ``"valid"`` or ``"faulted: <why>"`` for one sensor (host state, no device read)."""
        s = self.occ.check_sensor(sensor)
        if self._fault[s] is not None:
            return f"faulted: {self._fault[s]}"
        return "missing" if self._t_frame[s] is None else "valid"

    # -- sensors ------------------------------------------------------------------------------------
    def _self_capsules(self, s: int, q_capture) -> WorldCapsules | None:
        if not self.config.self_filter:
            return None
        q = self._last_q if q_capture is None else q_capture
        if q is None:
            raise ValueError("q_capture is needed for self-removal before the first check()")
        qc = self.model.check_q(_real_vector(q, "q_capture"), "q_capture")
        if qc.shape != (self.model.dof,):
            raise ValueError(f"q_capture must have shape ({self.model.dof},), got {qc.shape}")
        self._check_limits(qc, "q_capture")
        frames = self.volume.kin32.fk(qc[None])
        return self.volume.world_capsules(frames, out=self._caps_sensor[s])

    def _update(self, sensor, t_capture, q_capture, prepare, launch) -> bool:
        """The state machine: validate (host only), self-removal FK, voxelize; valid or faulted; never raises."""
        try:
            s = self.occ.check_sensor(sensor)
        except Exception as e:  # noqa: BLE001 - an unknown sensor index cannot be blamed on a sensor
            self._n_unknown += 1
            (log.warning if self._n_unknown == 1 else log.debug)("frame for unknown sensor rejected: %s", _describe(e))
            return False
        try:
            t = finite_scalar(t_capture, "t_capture", "a finite time (s)")
            prev = self._t_accepted[s]
            if prev is not None and not t > prev:
                raise ValueError(f"t_capture = {t!r} is not after the sensor's previous frame (t = {prev!r})")
            prepared = prepare()
            caps = self._self_capsules(s, q_capture)
            self.occ.clear(s)
            n_inputs = launch(prepared, s, caps)
        except Exception as e:  # noqa: BLE001 - a frame that fails in any way faults its sensor: STOP
            if self._fault[s] is None:
                self._n_faults += 1
                (log.warning if self._n_faults <= 3 else log.debug)("sensor %d frame rejected: %s", s, _describe(e))
            self._fault[s] = _describe(e)
            return False
        need = max(self.config.min_valid_points, math.ceil(self.config.min_valid_fraction * n_inputs))
        if need != self._min_valid_host[s]:
            self._min_valid_host[s] = need
            self.min_valid.assign(self._min_valid_host)
        self._t_frame[s] = self._t_accepted[s] = t
        self._fault[s] = None
        return True

    def update_depth(
        self,
        sensor: int,
        depth,
        intrinsics: Intrinsics,
        T_world_cam,
        t_capture: float,
        q_capture=None,
        depth_scale: float = 1.0,
        min_range: float = 0.05,
        max_range: float = 10.0,
    ) -> bool:
        """Replace one sensor's voxels with a depth image (see :func:`~safety_gpu.voxelize_depth`).

        Args:
            sensor: Sensor index.
            depth: ``(H, W)`` float metres or uint16 image.
            intrinsics: The camera's intrinsics.
            T_world_cam: The camera's pose ``(4, 4)``.
            t_capture: Capture time (s, same clock as :meth:`check`), after the sensor's previous frame.
            q_capture: Joint vector at capture time for self-removal (default: the last checked ``q``).
            depth_scale: Metres per depth unit.
            min_range: Nearest valid depth (m).
            max_range: Farthest valid depth (m).

        Returns:
            True when accepted; False when rejected (the sensor is then faulted: every check stops
            until it delivers a valid frame).
        """

        def prepare():
            return prepare_depth(self.occ, depth, intrinsics, T_world_cam, depth_scale, min_range, max_range)

        def launch(prepared, s: int, caps) -> int:
            return launch_depth(self.occ, prepared, s, caps, margin=self.config.self_margin_m)

        return self._update(sensor, t_capture, q_capture, prepare, launch)

    def update_points(self, sensor: int, points, T_world_sensor, t_capture: float, q_capture=None) -> bool:
        """Replace one sensor's voxels with a point cloud ``(N, 3)``; see :meth:`update_depth`."""

        def prepare():
            return prepare_points(self.occ, points, T_world_sensor)

        def launch(prepared, s: int, caps) -> int:
            return launch_points(self.occ, prepared, s, caps, margin=self.config.self_margin_m)

        return self._update(sensor, t_capture, q_capture, prepare, launch)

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

    def _host_checks(self, t: float) -> SafetyResult | None:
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

        ``q_dev``/``qd_dev``/``aux`` must hold the state; ``frames`` ``wp.array2d(mat44)`` ``(1, 11)`` and ``jac``
        ``wp.array2d(float)`` ``(6, 6)`` its FK. Capturable in a CUDA graph (fixed launch sizes).
        """
        sw, d, cfg = self.sweep, self.device.warp, self.config
        sep = cfg.separation
        self.volume.world_capsules(frames, out=self.caps_now)
        wp.launch(_reset_kernel, dim=1, outputs=[self.istate], device=d)
        c = self.caps_now
        launch_window(sw, sep, self.q_dev, self.qd_dev, jac, frames, c, self.aux, self.istate, self.fstate,
                      cfg.reverse_speed_mps, cfg.reverse_distance_m)  # fmt: skip
        reach = cfg.ssm.reach_m if cfg.ssm_enabled else 0.0
        check_collision(sw, self.occ, self.istate, c, self.coll, reach, self.record_hits, cfg.narrow_phase,
                        self.fstate, sep.protect == "robot", float(self.max_deviation))  # fmt: skip
        g = self.grid
        wp.launch(
            _finalize_kernel,
            dim=1,
            inputs=[sw.n_samples, sw.s_dev, self._outside_prefix, wp.vec3(*g.origin), wp.vec3(*g.upper), self._zones,
                    self._n_zones, self.fstate, self.coll.hits, self.coll.min_dist, self.occ.counters,
                    self.min_valid, c.lo, c.hi, float(self.max_deviation), int(cfg.min_valid_points),
                    int(cfg.backtrack_segments), int(cfg.ssm_enabled)],
            outputs=[self.istate, self.result],
            device=d,
        )  # fmt: skip

    def _detail(self, reason: StopReason, r: np.ndarray, k_hit, cap: str | None) -> str:
        sep = self.config.separation
        if reason is StopReason.COLLISION:
            where = f"{cap} " if cap else ""
            if sep.protect == "robot":
                return (f"{int(r[R_NCOL])} occupied voxels in the braking envelope or within {r[R_MARGIN]:.3f} m "
                        f"of it; first: {where}at sample {k_hit}, {r[R_DHIT]:.3f} m ahead")  # fmt: skip
            return (f"{int(r[R_NCOL])} occupied voxels in the window; first: {where}at sample {k_hit}, "
                    f"{r[R_DHIT]:.3f} m ahead")  # fmt: skip
        if reason is StopReason.EMPTY_CLOUD:
            return f"sensor {int(r[R_BAD])} has fewer than {self.config.min_valid_points} valid returns"
        if reason is StopReason.IMPLAUSIBLE_FRAME:
            s = int(r[R_BAD])
            if int(r[R_BADKIND]) == 1:
                return f"sensor {s}: no valid return lies inside the grid (wrong pose or calibration?)"
            return (f"sensor {s}: fewer than {int(self._min_valid_host[s])} valid returns "
                    f"({self.config.min_valid_fraction:.1%} of its resolution)")  # fmt: skip
        if reason is StopReason.OFF_TRAJECTORY:
            return f"robot is {r[R_DEV]:.4f} m (bound) off the planned path (limit {self.max_deviation:.4f} m)"
        if reason is StopReason.ROBOT_OUTSIDE_GRID:
            return "the robot or its reserved window reaches outside the voxel grid"
        if reason is StopReason.REVERSE_MOTION:
            if int(r[R_REV]) == 1:
                return (f"the robot moves backwards along its path ({r[R_SPEED]:.4f} m/s tcp); space is reserved "
                        "only in the planned direction")  # fmt: skip
            return f"the robot fell back more than {self.config.reverse_distance_m:.3f} m behind its farthest position"
        if reason is StopReason.LATE_CHECK:
            return (f"the previous check was longer than T_R = {sep.reaction_time_s:.3f} s ago while the robot "
                    "moves; Eq 5.2 assumes at least one check per T_R")  # fmt: skip
        if reason is StopReason.SEPARATION:
            return f"obstacle {r[R_MIND]:.3f} m from the robot, inside a zero-speed zone"
        return ""

    def decode(self, r: np.ndarray, t: float) -> SafetyResult:
        """Turn the device result vector into a :class:`SafetyResult`."""
        reason = _DEVICE_REASONS[int(r[R_CODE])]
        k_hit = int(r[R_KHIT]) if r[R_KHIT] >= 0 else None
        c = int(r[R_CAP])
        cap = self.volume.names[c] if k_hit is not None and 0 <= c < self.volume.n_caps else None
        return SafetyResult(
            stop=bool(r[R_STOP]),
            reason=reason,
            detail=self._detail(reason, r, k_hit, cap),
            t=float(t),
            speed_scale=float(r[R_SCALE]),
            first_hit_sample=k_hit,
            hit_distance_m=float(r[R_DHIT]) if k_hit is not None else None,
            hit_capsule=cap,
            static_hit_sample=int(r[R_KSTAT]) if r[R_KSTAT] >= 0 else None,
            S_v=float(r[R_SV]),
            v_R=float(r[R_VR]),
            v_reach=float(r[R_VREACH]),
            accel_mps2=float(r[R_ACC]),
            margin_m=float(r[R_MARGIN]),
            window=(int(r[R_KCUR]), int(r[R_KEND])),
            path_position_m=float(r[R_SCUR]),
            path_speed_mps=float(r[R_SPEED]),
            path_deviation_m=float(r[R_DEV]),
            min_separation_m=float(r[R_MIND]) if r[R_MIND] < 1e8 else float("inf"),
            n_colliding_voxels=int(r[R_NCOL]),
        )

    def aux_inputs(self, t: float, human_speed_mps: float | None) -> np.ndarray:
        """The host inputs of a device check at ``t``: seconds since the previous one (−1: none), ``v_H``."""
        aux = np.zeros(N_AUX, np.float32)
        aux[A_DT] = -1.0 if self._t_device is None else t - self._t_device
        # A measured speed raises v_H (a running person) but never lowers it below the configured walking speed:
        # a person standing still now may start walking within T_R.
        aux[A_VH] = max(self.config.separation.human_speed_mps, human_speed_mps or 0.0)
        return aux

    def check(self, q, qd, t: float, human_speed_mps: float | None = None) -> SafetyResult:
        """One safety check at time ``t`` for the robot state ``q`` ``(6,)``, ``q̇`` ``(6,)`` (never raises).

        Args:
            q: Joint positions (rad).
            qd: Joint velocities (rad/s).
            t: Check time (s); never before the previous check's.
            human_speed_mps: The approaching person's measured speed for the ISO human term: ``v_H`` is the
                larger of it and the configured ``human_speed_mps`` (ISO 13855's 1.6 m/s; a person standing
                still may start walking); ``None``: the configured speed.

        Returns:
            :class:`SafetyResult`; ``stop`` is True unless the reason is ``CLEAR``.
        """
        t_res = float("nan")
        try:
            try:
                t = finite_scalar(t, "t", "a finite time (s)")
            except ValueError as e:
                return _stop(StopReason.INVALID_TIME, str(e))
            t_res = t
            if self._t_check is not None and t < self._t_check:
                return _stop(StopReason.INVALID_TIME, f"check time t = {t!r} is before the previous check "
                             f"(t = {self._t_check!r}): the clock went backwards", t)  # fmt: skip
            self._t_check = t
            try:
                q, qd = self._check_state(q, qd)
                vh = None
                if human_speed_mps is not None:
                    vh = finite_scalar(human_speed_mps, "human_speed_mps", "a finite speed in [0, 20] m/s")
                    if not 0.0 <= vh <= 20.0:
                        raise ValueError(f"human_speed_mps = {vh!r}: expected a finite speed in [0, 20] m/s")
            except Exception as e:  # noqa: BLE001 - any failure to read the state is an invalid state
                return _stop(StopReason.INVALID_STATE, _describe(e).split(": ", 1)[-1], t)
            self._last_q = q
            host = self._host_checks(t)
            if host is not None:
                return host
            frames_t, jac_t = self.volume.kin32.fk_jacobian(q[None])
            self.q_dev.assign(q.astype(np.float32))
            self.qd_dev.assign(qd.astype(np.float32))
            self.aux.assign(self.aux_inputs(t, vh))
            frames = wp.from_torch(frames_t.contiguous(), dtype=wp.mat44)
            jac = wp.from_torch(jac_t[0].contiguous())
            self.launch_check(frames, jac)
            self._t_device = t
            return self.decode(self.result.numpy(), t)
        except Exception as e:  # noqa: BLE001 - the safety answer to anything unexpected is STOP
            log.exception("safety check failed")
            return _stop(StopReason.INTERNAL_ERROR, _describe(e), t_res)

    def counts(self, sensor: int) -> dict[str, int]:
        """The voxelization counters of one sensor's latest frame."""
        return self.occ.counts(sensor)

    def hit_voxels(self) -> np.ndarray:
        """Linear indices of the voxels that collided in the last check (needs ``record_hits``)."""
        from ._grid import decode_bits

        return decode_bits(self.coll.hit_bits.numpy(), self.grid.n_voxels)
