"""Dynamic swept volume (thesis Algorithm 1 + Eq 5.2) over a trajectory known in advance.

**Build (once per trajectory).** Every segment ``k`` (samples ``q_k → q_{k+1}``) is swept gap-free
(:mod:`._robot_volume`) and, segment after segment, each touched voxel records the *runs* of consecutive
segments that touch it (a linked list per voxel: ``head[v] → (start, end, next)``). A voxel passed twice
(e.g. on the way out and back) has two runs, so releasing and re-reserving space is exact. The capsules at
every sample, the lever-arm travel bound ``L_k`` of every segment and its running sum ``σ`` are kept too.

**Each cycle.** The current ``q`` is located on the path (nearest segment, joint space, never behind the
previous position), ``v_R = |J_v(q) q̇|`` (tcp) or the fastest capsule point, the speed it can reach before
the stop acts ``v_reach = v_R + max(a, 0)·T_R`` (``a`` measured from the previous check, or a bound), and
``S_v = v_reach (T_R + T_B) + S_d`` (Eq 5.2, + the human term for ``"iso"``). Then one of two windows:

* ``protect="robot"`` (default): the *braking envelope* — the segments the robot can still enter before it
  stands, ``[k_cur, k_b)`` with ``k_b`` the first sample more than ``v_reach (T_R + T_B)`` of path ahead —
  is reserved, and ``S_d`` (+ the human term) is a *spatial* margin around every capsule at every envelope
  sample: a sensed point that close to any link's place before it stops is a collision. Every link, the
  tool included, keeps ``S_d`` (see docs/SAFETY.md).
* ``protect="tcp"``: Algorithm 1 as the thesis states it — ``k_end`` is the first sample whose tcp path
  length from the current position reaches ``S_v`` (``metric="path"``; ``"euclidean"`` is the thesis'
  straight-line ``d(p, p_i)``). Only the tcp is guaranteed ``S_d``: a link that travels less than the tcp
  (the elbow on a base rotation) stops closer.

The static baseline reserves every segment from ``k_cur`` to the end (released as visited).
"""

import logging
from dataclasses import dataclass

import numpy as np
import warp as wp

from cfw_learn import FRAMES

from ._camera import finite_scalar
from ._grid import VoxelGrid, decode_bits
from ._robot_volume import InstanceLayout, RobotVolume, raster_launch, sweep_instances

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles
log = logging.getLogger(__name__)

FORMULAS = ("thesis", "iso")
SPEED_SOURCES = ("ee", "fastest")
METRICS = ("path", "euclidean")
PROTECT = ("robot", "tcp")
NO_INDEX = 2**31 - 1
_TCP = FRAMES.index("tcp")


@dataclass(frozen=True)
class SeparationParams:
    """Parameters of the reserved length ``S_v`` (thesis Eq 5.2, and the ISO/TS 15066 variant).

    ``thesis``: ``S_v = v_reach (T_R + T_B) + S_d``.
    ``iso``: ``S_v = v_reach (T_R + T_B) + v_H (T_R + T_S + T_sense) + S_d`` — adds the distance a human
    walking at ``v_H`` covers while the system senses, reacts and the robot stops (ISO/TS 15066 ``S_h``);
    ``v_H`` is the larger of the person's measured speed (when the caller passes one) and ``human_speed_mps``.

    ``v_reach = v_R + max(a, 0)·T_R`` is the speed the robot can reach before the stop acts: during ``T_R`` it
    still follows its trajectory. ``a`` is the tcp acceleration measured between this check and the previous
    one; without a previous check (after a reset) it is ``accel_bound_mps2``. The trajectory's top speed
    ``max_speed_mps`` (if known) caps ``v_reach`` (never below the current ``v_R``).

    Attributes:
        separation_m: ``S_d``, minimum separation (m).
        reaction_time_s: ``T_R``, from the robot state the check used to the start of braking (s): the worst
            detection quantization (one check interval), the computation and the robot's reaction.
        stopping_time_s: ``T_B``: the robot covers ``v·T_B`` while braking (``T_stop/2`` for a linear ramp).
        formula: ``"thesis"`` or ``"iso"``.
        human_speed_mps: ``v_H`` when no measured speed is given (ISO 13855 walking speed 1.6 m/s).
        stop_duration_s: ``T_S``, duration of the stop for the human term; ``None`` = ``2·T_B`` (ramp).
        sensing_time_s: ``T_sense``, worst age of the sensor data (latency + frame period) (s).
        speed_source: ``"ee"`` (tcp, thesis) or ``"fastest"`` (fastest capsule point).
        metric: ``"path"`` (path length along the tcp path) or ``"euclidean"`` (thesis ``d(p, p_i)``); only
            for ``protect="tcp"``.
        protect: ``"robot"`` (braking envelope + ``S_d`` around every capsule, default) or ``"tcp"``
            (Algorithm 1's window along the tcp path).
        accel_bound_mps2: Tcp acceleration assumed when none can be measured (first check after a reset).
        max_speed_mps: The planned trajectory's top tcp speed (m/s; ``None``: unknown, no cap).
        motion_aware: Use ``v_reach``; ``False`` is Eq 5.2 with the current speed only (for comparison: a robot
            still speeding up stops closer than ``S_d``).
    """

    separation_m: float = 0.25
    reaction_time_s: float = 0.008
    stopping_time_s: float = 0.15
    formula: str = "thesis"
    human_speed_mps: float = 1.6
    stop_duration_s: float | None = None
    sensing_time_s: float = 0.0
    speed_source: str = "ee"
    metric: str = "path"
    protect: str = "robot"
    accel_bound_mps2: float = 10.0
    max_speed_mps: float | None = None
    motion_aware: bool = True

    def __post_init__(self) -> None:
        for name in (
            "separation_m",
            "reaction_time_s",
            "stopping_time_s",
            "human_speed_mps",
            "sensing_time_s",
            "accel_bound_mps2",
        ):
            v = finite_scalar(getattr(self, name), f"separation.{name}", "a finite number in [0, 100]")
            if not 0 <= v <= 100:
                raise ValueError(f"separation.{name} = {v!r}: expected a finite number in [0, 100]")
        if self.reaction_time_s <= 0:
            raise ValueError(f"separation.reaction_time_s = {self.reaction_time_s!r}: expected a time > 0 s")
        if not isinstance(self.motion_aware, bool):
            raise ValueError(f"separation.motion_aware = {self.motion_aware!r}: expected True or False")
        c = self.max_speed_mps
        if c is not None and finite_scalar(c, "separation.max_speed_mps", "None or a finite speed > 0 m/s") <= 0:
            raise ValueError(f"separation.max_speed_mps = {c!r}: expected None or a finite speed > 0 m/s")
        t = self.stop_duration_s
        if t is not None and finite_scalar(t, "separation.stop_duration_s", "None or a finite time >= 0 s") < 0:
            raise ValueError(f"separation.stop_duration_s = {t!r}: expected None or a finite time >= 0 s")
        for name, allowed in (
            ("formula", FORMULAS),
            ("speed_source", SPEED_SOURCES),
            ("metric", METRICS),
            ("protect", PROTECT),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"separation.{name} = {getattr(self, name)!r}: expected one of {allowed}")

    @property
    def human_time_s(self) -> float:
        """``T_R + T_S + T_sense``: how long a person keeps approaching (0 for the thesis formula)."""
        if self.formula != "iso":
            return 0.0
        ts = 2.0 * self.stopping_time_s if self.stop_duration_s is None else self.stop_duration_s
        return self.reaction_time_s + ts + self.sensing_time_s

    @property
    def human_term_m(self) -> float:
        """The ISO human term ``v_H (T_R + T_S + T_sense)`` at the default ``v_H`` (0 for the thesis formula)."""
        return self.human_speed_mps * self.human_time_s


def _speed(v, name: str) -> float:
    v = finite_scalar(v, name, "a finite speed >= 0 m/s")
    if v < 0:
        raise ValueError(f"{name} = {v!r}: expected a finite speed >= 0 m/s")
    return v


def separation_distance(
    v_r: float, params: SeparationParams, accel_mps2: float = 0.0, human_speed_mps: float | None = None
) -> float:
    """``S_v`` (m) for a robot speed ``v_r`` (m/s): Eq 5.2 with ``v_reach = v_r + max(a, 0)·T_R``.

    Plus the human term for ``formula="iso"`` (``v_H`` = ``human_speed_mps`` or the params' default).

    Raises:
        ValueError: ``v_r`` or ``human_speed_mps`` is not a finite speed ``>= 0``, or ``accel_mps2`` is not finite.
    """
    v = _speed(v_r, "v_r")
    accel_mps2 = finite_scalar(accel_mps2, "accel_mps2", "a finite acceleration (m/s²)")
    p = params
    vh = p.human_speed_mps if human_speed_mps is None else _speed(human_speed_mps, "human_speed_mps")
    v_reach = v + (max(float(accel_mps2), 0.0) * p.reaction_time_s if p.motion_aware else 0.0)
    if p.max_speed_mps is not None:
        v_reach = min(v_reach, max(v, p.max_speed_mps))
    return v_reach * (p.reaction_time_s + p.stopping_time_s) + p.separation_m + vh * p.human_time_s


class TrajectorySweep:
    """A trajectory (joint path) with its per-voxel segment runs, on one device.

    Args:
        grid: World voxel grid.
        volume: Robot capsules (its device is used).
        q_path: Joint samples ``(N, 6)`` (``N ≥ 2``), linear between samples.
        tol: Sweep sub-step tolerance (m); default a quarter voxel.
        path_tolerance: Radius pad (m): the robot may deviate this far from the path and stay covered
            (checked at run time, see :class:`~safety_gpu.SafetyMonitor`).

    Attributes:
        n_samples: ``N``.
        ee: Tcp positions of the samples ``(N, 3)`` (m, host).
        s: Cumulative tcp path length ``(N,)`` (m, host).
        seg_travel: ``L_k = Σ_j R_j |Δq_j|`` ``(N − 1,)``: no robot point moves farther over segment ``k`` (m).
        sigma: Cumulative ``L`` ``(N,)`` (m, host).
        sample_capsules: The robot's capsules at every sample (:class:`~safety_gpu.WorldCapsules`, ``N`` rows).
        seg_outside: Per segment, whether its swept volume reaches outside the grid ``(N − 1,)``.
        n_runs: Number of voxel runs; ``n_swept``: voxels touched by the whole trajectory.
    """

    def __init__(
        self, grid: VoxelGrid, volume: RobotVolume, q_path, tol: float | None = None, path_tolerance: float = 0.002
    ):
        q = volume.model.check_q(q_path, "q_path")
        if q.ndim != 2 or q.shape[0] < 2:
            raise ValueError(f"q_path must have shape (N >= 2, {volume.model.dof}), got {q.shape}")
        if q.shape[0] >= NO_INDEX // 32:
            raise ValueError(f"q_path has {q.shape[0]} samples; at most {NO_INDEX // 32}")
        self.grid, self.volume, self.device = grid, volume, volume.device
        self.tol = 0.25 * grid.voxel_size if tol is None else float(tol)
        self.path_tolerance = float(path_tolerance)
        d = self.device.warp
        self.q_path = q
        frames = volume.kin.fk(q).cpu().numpy()
        self.ee = frames[:, _TCP, :3, 3].copy()
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.ee, axis=0), axis=1))])
        self.seg_travel = np.abs(np.diff(q, axis=0)) @ volume.lever_arms
        self.sigma = np.concatenate([[0.0], np.cumsum(self.seg_travel)])
        self.sample_capsules = volume.world_capsules(frames)
        self.n_samples = q.shape[0]
        self.q_dev = wp.array(q.astype(np.float32), dtype=float, device=d)
        self.ee_dev = wp.array(self.ee.astype(np.float32), dtype=wp.vec3, device=d)
        self.lever_dev = wp.array(volume.lever_arms.astype(np.float32), dtype=float, device=d)
        axes = np.array([j.axis for j in volume.model.joints], np.float32)
        self.axes_dev = wp.array(axes, dtype=wp.vec3, device=d)
        self.cap_frame_dev = wp.array(volume.frame_index, dtype=wp.int32, device=d)
        self.s_dev = wp.array(self.s.astype(np.float32), dtype=float, device=d)
        self.sigma_dev = wp.array(self.sigma.astype(np.float32), dtype=float, device=d)
        self.seg_travel_dev = wp.array(self.seg_travel.astype(np.float32), dtype=float, device=d)
        self._build()

    def _build(self) -> None:
        grid, d = self.grid, self.device.warp
        inst = sweep_instances(self.volume, self.q_path, self.tol, self.path_tolerance)
        lay = InstanceLayout(grid, inst, d)
        n_seg = self.n_samples - 1
        outside = np.zeros(n_seg, dtype=bool)
        np.logical_or.at(outside, inst.segment, lay.outside)
        self.seg_outside = outside
        self.substeps, self.inflation = inst.substeps, inst.inflation
        # The instances stay on the device for the collision narrow phase (exact capsule tests per segment).
        self.inst_a, self.inst_b, self.inst_r = inst.a, inst.b, inst.r
        self.seg_begin_dev = wp.array(inst.seg_begin.astype(np.int32), dtype=wp.int32, device=d)
        self.seg_outside_dev = wp.array(outside.astype(np.int32), dtype=wp.int32, device=d)
        self.last = wp.full(grid.n_voxels, -1, dtype=wp.int32, device=d)
        self.head = wp.full(grid.n_voxels, -1, dtype=wp.int32, device=d)
        self.swept = wp.zeros(grid.n_voxels, dtype=wp.int32, device=d)
        n_swept = wp.zeros(1, dtype=wp.int32, device=d)
        n_runs = wp.zeros(1, dtype=wp.int32, device=d)
        capacity = 1 << 18
        runs = wp.zeros(capacity, dtype=wp.vec3i, device=d)
        bits_dummy = wp.zeros((1, 1), dtype=wp.uint32, device=d)
        used = 0
        for k in range(n_seg):
            i0, i1 = int(inst.seg_begin[k]), int(inst.seg_begin[k + 1])
            bound = int(lay.cells[i0:i1].sum())
            if used + bound > capacity:
                used = int(n_runs.numpy()[0])
                if used + bound > capacity:
                    new_cap = max(2 * capacity, used + bound)
                    grown = wp.zeros(new_cap, dtype=wp.vec3i, device=d)
                    wp.copy(grown, runs, count=used)
                    runs, capacity = grown, new_cap
            outputs = [bits_dummy, self.last, self.head, runs, n_runs, self.swept, n_swept]
            raster_launch(grid, inst, lay, "runs", i0, i1, d, outputs, seg=k, runs_capacity=capacity)
            used += bound
        self.n_runs = int(n_runs.numpy()[0])
        self.n_swept = int(n_swept.numpy()[0])
        if self.n_runs > capacity:  # cannot happen: capacity always covers the per-segment cell bound
            raise RuntimeError(f"run list overflow ({self.n_runs} > {capacity})")
        self.runs = runs
        if self.n_swept:
            wp.launch(_close_runs_kernel, dim=self.n_swept, inputs=[self.swept, self.last, self.head],
                      outputs=[self.runs], device=d)  # fmt: skip
        log.info(
            "swept %d segments: %d voxels, %d runs, sub-steps max %d, inflation max %.2f mm, %d segments outside",
            n_seg, self.n_swept, self.n_runs, int(self.substeps.max()), 1e3 * float(self.inflation.max()),
            int(outside.sum()),
        )  # fmt: skip

    @property
    def n_segments(self) -> int:
        """``N − 1``."""
        return self.n_samples - 1

    def reserved_bits(self, k0: int, k1: int) -> wp.array:
        """Bitmap ``(n_words,)`` of the voxels reserved by segments ``[k0, k1]`` (inclusive)."""
        bits = wp.zeros(self.grid.n_words, dtype=wp.uint32, device=self.device.warp)
        count = wp.zeros(1, dtype=wp.int32, device=self.device.warp)
        if self.n_swept and k1 >= k0:
            args = [self.swept, self.head, self.runs, int(k0), int(k1), 1]
            wp.launch(_reserved_kernel, dim=self.n_swept, inputs=args, outputs=[bits, count], device=self.device.warp)
        return bits

    def reserved_voxels(self, k0: int, k1: int) -> np.ndarray:
        """Sorted linear indices of the voxels reserved by segments ``[k0, k1]``."""
        return decode_bits(self.reserved_bits(k0, k1).numpy(), self.grid.n_voxels)

    def reserved_count(self, k0: int, k1: int) -> int:
        """Number of voxels reserved by segments ``[k0, k1]`` (``k1 = n_segments − 1``: static volume)."""
        count = wp.zeros(1, dtype=wp.int32, device=self.device.warp)
        bits = wp.zeros(1, dtype=wp.uint32, device=self.device.warp)
        if self.n_swept and k1 >= k0:
            args = [self.swept, self.head, self.runs, int(k0), int(k1), 0]
            wp.launch(_reserved_kernel, dim=self.n_swept, inputs=args, outputs=[bits, count], device=self.device.warp)
        return int(count.numpy()[0])

    def window_host(self, s_cur: float, S_v: float, k_cur: int, p_cur=None, metric: str = "path") -> int:
        """Algorithm 1 on the host (reference): the first sample ``i > k_cur`` at distance ``≥ S_v``.

        Returns ``k_end`` (the window is segments ``[k_cur, k_end − 1]``), ``N − 1`` at the trajectory end.
        """
        for i in range(k_cur + 1, self.n_samples):
            dist = self.s[i] - s_cur if metric == "path" else float(np.linalg.norm(self.ee[i] - np.asarray(p_cur)))
            if dist >= S_v:
                return i
        return self.n_samples - 1


@wp.kernel
def _close_runs_kernel(
    # Data in:
    swept_in: wp.array(dtype=wp.int32),
    last_in: wp.array(dtype=wp.int32),
    head_in: wp.array(dtype=wp.int32),
    # Data out:
    runs_out: wp.array(dtype=wp.vec3i),
):
    v = swept_in[wp.tid()]
    r = head_in[v]
    p = runs_out[r]
    runs_out[r] = wp.vec3i(p[0], last_in[v], p[2])


@wp.kernel
def _reserved_kernel(
    # Model:
    swept: wp.array(dtype=wp.int32),
    head: wp.array(dtype=wp.int32),
    runs: wp.array(dtype=wp.vec3i),
    # Data in:
    k0: int,
    k1: int,
    write_bits: int,
    # Data out:
    bits_out: wp.array(dtype=wp.uint32),
    count_out: wp.array(dtype=wp.int32),
):
    v = swept[wp.tid()]
    r = head[v]
    while r >= 0:
        run = runs[r]
        if run[0] <= k1 and run[1] >= k0:
            if write_bits != 0:
                wp.atomic_or(bits_out, v >> 5, wp.uint32(1) << wp.uint32(v & 31))
            wp.atomic_add(count_out, 0, 1)
            return
        r = run[2]


# -- the per-cycle window (Algorithm 1 + Eq 5.2) -------------------------------------------------------
# Integer state: [0] min locate key, [1] k_cur, [2] k_end (window / envelope end sample), [3] k_hint (first
#   segment searched), [4] reverse motion (0 no, 1 speed, 2 distance), [5] late check (previous check > T_R ago)
# Float state: [0] v_R, [1] S_v, [2] s_cur, [3] deviation bound (m), [4] lambda, [5..7] p_cur, [8] previous v_R,
#   [9] σ high-water mark, [10] spatial margin (robot), [11] v_reach, [12] acceleration used, [13] σ_cur,
#   [14] signed tcp path speed, [15] 1 once a check has run since the reset
# Aux (written by the host before every check): [0] seconds since the previous check (< 0: none), [1] v_H
I_KEY, I_KCUR, I_KEND, I_HINT, I_REV, I_LATE = range(6)
F_VR, F_SV, F_SCUR, F_DEV, F_LAM, F_PX = range(6)
F_VPREV, F_SIGMAX, F_MARGIN, F_VREACH, F_ACC, F_SIGCUR, F_SPEED, F_HAVE = range(8, 16)
A_DT, A_VH = range(2)
N_ISTATE, N_FSTATE, N_AUX = 8, 24, 4
KEY_CAPS = 16
"""A hit key is ``sample·16 + capsule`` (capsule 15: the whole-cube test, unknown capsule)."""


@wp.func
def _project(q_in: wp.array(dtype=float), path: wp.array2d(dtype=float), k: int) -> float:
    num = wp.float32(0.0)
    den = wp.float32(0.0)
    for j in range(6):
        dq = path[k + 1, j] - path[k, j]
        num += (q_in[j] - path[k, j]) * dq
        den += dq * dq
    lam = wp.float32(0.0)
    if den > 0.0:
        lam = wp.clamp(num / den, 0.0, 1.0)
    return lam


@wp.func
def _deviation(
    q_in: wp.array(dtype=float), path: wp.array2d(dtype=float), lever: wp.array(dtype=float), k: int, lam: float
) -> float:
    # Σ_j R_j |q_j − q_path_j(λ)|: bounds how far any robot point is from its place on the path.
    dev = wp.float32(0.0)
    for j in range(6):
        dev += lever[j] * wp.abs(q_in[j] - (path[k, j] + lam * (path[k + 1, j] - path[k, j])))
    return dev


@wp.kernel
def _locate_kernel(
    # Model:
    path: wp.array2d(dtype=float),
    lever: wp.array(dtype=float),
    # Data in:
    q_in: wp.array(dtype=float),
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
):
    k = wp.tid()
    if k < istate_out[I_HINT]:
        return
    dev = _deviation(q_in, path, lever, k, _project(q_in, path, k))
    wp.atomic_min(istate_out, I_KEY, int(wp.min(dev, 2000.0) * 1.0e6))


@wp.kernel
def _pick_kernel(
    # Model:
    path: wp.array2d(dtype=float),
    lever: wp.array(dtype=float),
    # Data in:
    q_in: wp.array(dtype=float),
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
):
    k = wp.tid()
    if k < istate_out[I_HINT]:
        return
    dev = _deviation(q_in, path, lever, k, _project(q_in, path, k))
    if int(wp.min(dev, 2000.0) * 1.0e6) == istate_out[I_KEY]:
        wp.atomic_min(istate_out, I_KCUR, k)


@wp.kernel
def _state_kernel(
    # Model:
    path: wp.array2d(dtype=float),
    lever: wp.array(dtype=float),
    s_path: wp.array(dtype=float),
    sigma: wp.array(dtype=float),
    seg_travel: wp.array(dtype=float),
    axes: wp.array(dtype=wp.vec3),
    cap_frame: wp.array(dtype=wp.int32),
    t_r: float,
    t_b: float,
    s_d: float,
    human_time: float,
    fastest: int,
    accel_bound: float,
    speed_cap: float,
    aware: float,
    reverse_speed: float,
    reverse_dist: float,
    # Data in:
    q_in: wp.array(dtype=float),
    qd_in: wp.array(dtype=float),
    jac_in: wp.array2d(dtype=float),
    frames_in: wp.array2d(dtype=wp.mat44),
    cap_a_in: wp.array(dtype=wp.vec3),
    cap_b_in: wp.array(dtype=wp.vec3),
    cap_r_in: wp.array(dtype=float),
    aux_in: wp.array(dtype=float),
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
    fstate_out: wp.array(dtype=float),
):
    k = istate_out[I_KCUR]
    lam = _project(q_in, path, k)
    fstate_out[F_LAM] = lam
    fstate_out[F_DEV] = _deviation(q_in, path, lever, k, lam)
    fstate_out[F_SCUR] = s_path[k] + lam * (s_path[k + 1] - s_path[k])
    sig = sigma[k] + lam * (sigma[k + 1] - sigma[k])
    fstate_out[F_SIGCUR] = sig
    p = wp.transform_point(frames_in[0, 10], wp.vec3(0.0))
    fstate_out[F_PX + 0] = p[0]
    fstate_out[F_PX + 1] = p[1]
    fstate_out[F_PX + 2] = p[2]
    v = wp.vec3(0.0)
    for j in range(6):
        v += wp.vec3(jac_in[0, j], jac_in[1, j], jac_in[2, j]) * qd_in[j]
    speed = wp.length(v)
    if fastest != 0:
        # Velocity of every capsule end point from the joint axes (frames), plus radius·|ω| of its link.
        for c in range(cap_frame.shape[0]):
            f = cap_frame[c]
            for e in range(2):
                x = cap_a_in[c]
                if e == 1:
                    x = cap_b_in[c]
                vx = wp.vec3(0.0)
                w = wp.vec3(0.0)
                for j in range(6):
                    if j + 1 <= f:
                        T = frames_in[0, j + 1]
                        a = wp.transform_vector(T, axes[j])
                        o = wp.transform_point(T, wp.vec3(0.0))
                        vx += qd_in[j] * wp.cross(a, x - o)
                        w += qd_in[j] * a
                speed = wp.max(speed, wp.length(vx) + cap_r_in[c] * wp.length(w))
    # Motion-aware: the speed the robot can reach before the stop acts (it follows its trajectory for T_R).
    dt = aux_in[A_DT]
    acc = accel_bound
    if dt > 0.0 and fstate_out[F_HAVE] > 0.0:
        acc = (speed - fstate_out[F_VPREV]) / dt
        if dt > t_r * 1.000001 and speed > 1.0e-3:
            istate_out[I_LATE] = 1
    acc = wp.max(acc, 0.0) * aware
    v_reach = wp.min(speed + acc * t_r, wp.max(speed, speed_cap))
    margin = s_d + aux_in[A_VH] * human_time
    fstate_out[F_VR] = speed
    fstate_out[F_ACC] = acc
    fstate_out[F_VREACH] = v_reach
    fstate_out[F_MARGIN] = margin
    fstate_out[F_SV] = v_reach * (t_r + t_b) + margin
    fstate_out[F_VPREV] = speed
    fstate_out[F_HAVE] = 1.0
    # Direction along the path: q̇ projected on the segment (joint space); backwards → stop.
    num = wp.float32(0.0)
    den = wp.float32(0.0)
    for j in range(6):
        dq = path[k + 1, j] - path[k, j]
        num += qd_in[j] * dq
        den += dq * dq
    udot = wp.float32(0.0)
    if den > 0.0:
        udot = num / den
    fstate_out[F_SPEED] = udot * (s_path[k + 1] - s_path[k])
    if -udot * seg_travel[k] > reverse_speed:
        istate_out[I_REV] = 1
    high = wp.max(fstate_out[F_SIGMAX], sig)
    fstate_out[F_SIGMAX] = high
    if high - sig > reverse_dist:
        istate_out[I_REV] = 2


@wp.kernel
def _end_kernel(
    # Model:
    s_path: wp.array(dtype=float),
    ee_path: wp.array(dtype=wp.vec3),
    t_sum: float,
    metric_path: int,
    robot: int,
    # Data in:
    fstate_in: wp.array(dtype=float),
    # Data out:
    istate_out: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    if i <= istate_out[I_KCUR]:
        return
    if robot != 0:
        # The braking envelope: every sample the path can reach within v_reach·(T_R + T_B), and the next one.
        if s_path[i] - fstate_in[F_SCUR] > fstate_in[F_VREACH] * t_sum:
            wp.atomic_min(istate_out, I_KEND, i)
        return
    sv = fstate_in[F_SV]
    dist = wp.float32(0.0)
    if metric_path != 0:
        dist = s_path[i] - fstate_in[F_SCUR]
    else:
        p = wp.vec3(fstate_in[F_PX], fstate_in[F_PX + 1], fstate_in[F_PX + 2])
        dist = wp.length(ee_path[i] - p)
    if dist >= sv:
        wp.atomic_min(istate_out, I_KEND, i)


def launch_window(
    sweep: TrajectorySweep,
    params: SeparationParams,
    q,
    qd,
    jac,
    frames,
    capsules,
    aux,
    istate,
    fstate,
    reverse_speed: float = 0.01,
    reverse_distance: float = 0.01,
) -> None:
    """Launch the window kernels (locate, pick, ``v_R``/``v_reach`` and ``S_v``, window end); no host sync.

    Args:
        sweep: The trajectory.
        params: Eq 5.2 / ISO parameters and the window variant (``protect``).
        q: Current joints ``wp.array(float32, 6)``.
        qd: Their velocities ``wp.array(float32, 6)``.
        jac: ``J_base_tcp`` ``wp.array2d(float32)`` ``(6, 6)`` at ``q``.
        frames: ``T_base_frames`` ``wp.array2d(mat44)`` ``(1, 11)`` at ``q``.
        capsules: :class:`~safety_gpu.WorldCapsules` at ``q`` (row 0, for ``speed_source="fastest"``).
        aux: Host inputs ``(4,)``: seconds since the previous check (< 0: none), ``v_H``.
        istate: Integer state ``(8,)`` (``KEY``/``KCUR``/``KEND``/``REV``/``LATE`` reset, ``HINT`` kept).
        fstate: Float state ``(24,)`` (carries the previous speed and the path high-water mark).
        reverse_speed: A backward speed along the path (of any point, bound) above this is reverse motion (m/s).
        reverse_distance: Falling back this far (lever-arm bound) behind the farthest position reached (m).

    Raises:
        ValueError: ``params`` is not a :class:`SeparationParams`.
    """
    if not isinstance(params, SeparationParams):
        raise ValueError(f"params must be SeparationParams, got {type(params).__name__}")
    d, sw, p = sweep.device.warp, sweep, params
    args = [sw.q_dev, sw.lever_dev, q]
    wp.launch(_locate_kernel, dim=sw.n_segments, inputs=args, outputs=[istate], device=d)
    wp.launch(_pick_kernel, dim=sw.n_segments, inputs=args, outputs=[istate], device=d)
    t_sum = p.reaction_time_s + p.stopping_time_s
    wp.launch(
        _state_kernel,
        dim=1,
        inputs=[sw.q_dev, sw.lever_dev, sw.s_dev, sw.sigma_dev, sw.seg_travel_dev, sw.axes_dev, sw.cap_frame_dev,
                float(p.reaction_time_s), float(p.stopping_time_s), float(p.separation_m), float(p.human_time_s),
                int(p.speed_source == "fastest"), float(p.accel_bound_mps2),
                float(1e9 if p.max_speed_mps is None else p.max_speed_mps), float(p.motion_aware), float(reverse_speed),
                float(reverse_distance), q, qd, jac, frames, capsules.a, capsules.b, capsules.r, aux],
        outputs=[istate, fstate],
        device=d,
    )  # fmt: skip
    wp.launch(_end_kernel, dim=sw.n_samples,
              inputs=[sw.s_dev, sw.ee_dev, float(t_sum), int(p.metric == "path"), int(p.protect == "robot"), fstate],
              outputs=[istate], device=d)  # fmt: skip
