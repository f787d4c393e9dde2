"""The scenario simulator: the KR10 on its path, depth cameras, obstacles, and the cell's noisy safety loop.

Obstacles are static boxes or a walking person; the safety loop has the real cell's noise sources.

* **Path.** A Cartesian straight line of the tcp at constant tool orientation (KUKA ``LIN``), sampled every
  ``path_step_m`` and solved by damped least-squares IK, or a joint-space line (``PTP``).
* **Timing.** "Max joint velocities ``q̇0·k``" (Table 5.2): the tcp moves at the largest constant speed for
  which no joint exceeds ``k·q̇0`` anywhere on the path, after a linear acceleration ramp.
* **Motion.** :class:`PathMotion`: a piecewise-linear path-speed profile — start ramp, speed-scale changes
  (SSM zones) and the path-maintaining stop (STOP 1/2, a linear ramp to zero over the stop duration).
* **Cameras.** :class:`~safety_gpu.DepthCamera` frames are rendered at capture time (robot and movers at their
  capture-time poses) and delivered ``latency_s`` later; the monitor self-removes the robot at that pose.
* **Safety loop** (:class:`CellTiming`, thesis §5.1.2–5.1.3): a check starts every detection cycle (drawn per
  cycle from ``detect_cycle_s``, random phase) with the robot state of that instant and the latest frames;
  its decision is available at the end of the cycle (``detect_latency="cycle"``, the thesis' 30–50 ms GPU
  pipeline) or at once (``"none"``), and acts on the robot ``robot_reaction_s`` later. Each stop lasts the
  nominal stop duration times ``1 + ε``, ``ε ~ N(0, brake_spread)`` clipped at ``±brake_clip·σ``.
* **Measurement.** The surface distance between every capsule and every obstacle box, exactly
  (:func:`~safety_gpu.capsule_box_distance`), when the robot has come to rest.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from cfw_learn import FRAMES, Config, check, pose_error

from ._camera import Intrinsics, finite_scalar, look_at
from ._geometry import capsule_box_distance
from ._monitor import SafetyMonitor, SafetyResult
from ._robot_volume import RobotVolume
from ._sensors import Box, BoxSet, DepthCamera, render_depth

log = logging.getLogger(__name__)
_TCP = FRAMES.index("tcp")


def solve_ik(
    volume: RobotVolume,
    T_target: np.ndarray,
    q_seed: np.ndarray,
    iters: int = 100,
    tol: float = 1e-10,
    damping: float = 1e-4,
) -> np.ndarray:
    """Damped least-squares IK of the tcp pose ``T_target`` ``(4, 4)`` from ``q_seed`` (float64).

    Raises:
        ValueError: No convergence to ``tol`` (position m / rotation rad) within ``iters``, or a solution
            outside the joint limits.
    """
    model = volume.model
    q = np.array(q_seed, dtype=np.float64)
    Tt = torch.as_tensor(T_target, dtype=torch.float64)
    for _ in range(iters):
        F, J = (t.cpu() for t in volume.kin.fk_jacobian(q))  # setup: host arithmetic on any device
        e = pose_error(F[_TCP], Tt, frame="base").numpy()
        if np.abs(e).max() < tol:
            break
        Jn = J.numpy()
        q = q + Jn.T @ np.linalg.solve(Jn @ Jn.T + damping**2 * np.eye(6), e)
    else:
        raise ValueError(f"IK did not converge for target position {T_target[:3, 3]} (error {np.abs(e).max():.2e})")
    if (q < model.q_lower).any() or (q > model.q_upper).any():
        raise ValueError(f"IK solution {q} is outside the joint limits")
    return q


def lin_path(volume: RobotVolume, start_xyz, end_xyz, q_seed, step: float) -> np.ndarray:
    """Joint samples ``(N, 6)`` of a tcp straight line with the seed's tool axis made exactly vertical.

    The orientation is the seed's tcp orientation with its z axis snapped to the nearest of ±world z
    (tool pointing straight down or up) and held constant along the line.
    """
    start, end = np.asarray(start_xyz, float), np.asarray(end_xyz, float)
    length = float(np.linalg.norm(end - start))
    if not (np.isfinite(length) and length > step > 0):
        raise ValueError(f"lin path from {start} to {end} must be longer than path_step_m = {step}")
    F = volume.kin.fk(np.asarray(q_seed, float)).cpu().numpy()[_TCP]
    z = np.array([0.0, 0.0, np.sign(F[2, 2]) or 1.0])
    x = F[:3, 0] - z * (F[:3, 0] @ z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    n = int(math.ceil(length / step)) + 1
    q = np.asarray(q_seed, float)
    out = []
    for u in np.linspace(0.0, 1.0, n):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, start + u * (end - start)
        q = solve_ik(volume, T, q)
        out.append(q)
    return np.array(out)


def tcp_speed_limit(q_path: np.ndarray, s: np.ndarray, qd_max: np.ndarray) -> float:
    """Largest constant tcp speed (m/s) along the path with ``|dq/ds · ṡ| ≤ qd_max`` on every segment."""
    dqds = np.diff(q_path, axis=0) / np.maximum(np.diff(s), 1e-12)[:, None]
    ratio = np.abs(dqds) / np.asarray(qd_max)[None]
    return float(1.0 / ratio.max())


@dataclasses.dataclass
class CellTiming(Config):
    """The timing of the cell's safety loop and its noise sources (thesis §5.1.2–5.1.3).

    Attributes:
        control_dt_s: Robot control cycle (s) (KUKA RSI: 4 ms); the state is sampled on this grid.
        detect_cycle_s: ``(lo, hi)``: each detection cycle lasts ``U(lo, hi)`` (s); the first starts at a
            random phase in ``[0, lo)`` (0 when ``lo == hi``: deterministic).
        detect_latency: ``"cycle"``: a check's decision is ready at the end of its cycle (the thesis' GPU
            pipeline, "kept between 30 and 50 msec"); ``"none"``: at once.
        robot_reaction_s: ``(lo, hi)``: from the decision to the robot acting on it (s), ``U(lo, hi)``.
        brake_ramp_s: Nominal duration of the path-maintaining stop (s) (linear speed ramp to zero).
        brake_spread: Relative σ of the stop duration (normal), ``0`` = none.
        brake_clip: The stop-duration spread is clipped at this many σ (so a worst case exists).
    """

    control_dt_s: float = 0.004
    detect_cycle_s: tuple[float, float] = (0.004, 0.004)
    detect_latency: str = "none"
    robot_reaction_s: tuple[float, float] = (0.004, 0.004)
    brake_ramp_s: float = 0.3
    brake_spread: float = 0.0
    brake_clip: float = 2.0

    def validate(self) -> None:
        """Check ranges (names the field and value)."""
        super().validate()
        for name in ("control_dt_s", "brake_ramp_s", "brake_spread", "brake_clip"):
            finite_scalar(getattr(self, name), f"timing.{name}")
        for name in ("detect_cycle_s", "robot_reaction_s"):
            pair = getattr(self, name)
            check(isinstance(pair, tuple | list) and len(pair) == 2, f"timing.{name}", pair, "a pair (lo, hi) in s")
            lo, hi = (finite_scalar(v, f"timing.{name}", "a time in s") for v in pair)
            check(0.0 <= lo <= hi <= 1.0, f"timing.{name}", (lo, hi), "(lo, hi) with 0 <= lo <= hi <= 1 s")
        check(0.0005 <= self.control_dt_s <= 0.1, "timing.control_dt_s", self.control_dt_s, "[0.0005, 0.1] s")
        check(self.detect_cycle_s[0] >= self.control_dt_s, "timing.detect_cycle_s", self.detect_cycle_s,
              "cycles no shorter than control_dt_s")  # fmt: skip
        check(self.detect_latency in ("cycle", "none"), "timing.detect_latency", self.detect_latency,
              "'cycle' or 'none'")  # fmt: skip
        check(0.0 < self.brake_ramp_s <= 5.0, "timing.brake_ramp_s", self.brake_ramp_s, "(0, 5] s")
        check(0.0 <= self.brake_spread <= 0.5, "timing.brake_spread", self.brake_spread, "[0, 0.5]")
        check(0.0 <= self.brake_clip <= 5.0, "timing.brake_clip", self.brake_clip, "[0, 5] sigma")
        check(self.brake_spread * self.brake_clip < 1.0, "timing.brake_spread", self.brake_spread,
              "brake_spread * brake_clip < 1 (a stop never lasts <= 0 s)")  # fmt: skip

    def reaction_time(self, which: str = "worst") -> float:
        """``T_R`` of Eq 5.2: detection quantization + the check's latency + the robot's reaction (s).

        Cycles run on the control grid (a drawn duration is rounded up to a multiple of ``control_dt_s``).
        ``"worst"``: the longest cycle twice (the obstacle enters just after a check; that cycle and the next
        run to their end) + the longest reaction. ``"mean"``: the expected quantization (the length-biased
        cycle, ``E[d²]/2E[d]``) + the mean latency + the mean reaction.
        """
        (a, b), (r0, r1) = self.detect_cycle_s, self.robot_reaction_s
        late = self.detect_latency == "cycle"
        dt = self.control_dt_s
        d = np.ceil(np.linspace(a, b, 1001) / dt - 1e-9) * dt  # quantized cycle durations, uniform in d
        if which == "worst":
            return float(d.max() * (2.0 if late else 1.0) + r1)
        if which != "mean":
            raise ValueError(f"which = {which!r}: expected 'worst' or 'mean'")
        return float((d * d).mean() / (2.0 * d.mean()) + (d.mean() if late else 0.0) + 0.5 * (r0 + r1))

    def stopping_time(self, which: str = "worst") -> float:
        """``T_B`` of Eq 5.2: the robot covers ``v·T_B`` while braking: ``T_stop/2`` for the ramp (s).

        ``"worst"``: the longest stop (``1 + brake_clip·brake_spread``); ``"mean"``: the nominal one.
        """
        if which not in ("worst", "mean"):
            raise ValueError(f"which = {which!r}: expected 'worst' or 'mean'")
        k = 1.0 + (self.brake_clip * self.brake_spread if which == "worst" else 0.0)
        return 0.5 * self.brake_ramp_s * k

    def draw_cycle(self, rng: np.random.Generator) -> float:
        """One detection-cycle duration (s)."""
        lo, hi = self.detect_cycle_s
        return float(lo if hi <= lo else rng.uniform(lo, hi))

    def draw_reaction(self, rng: np.random.Generator) -> float:
        """One decision-to-robot delay (s)."""
        lo, hi = self.robot_reaction_s
        return float(lo if hi <= lo else rng.uniform(lo, hi))

    def draw_stop(self, rng: np.random.Generator) -> float:
        """One stop duration (s)."""
        if self.brake_spread <= 0:
            return self.brake_ramp_s
        e = float(np.clip(rng.normal(0.0, self.brake_spread), -self.brake_clip * self.brake_spread,
                          self.brake_clip * self.brake_spread))  # fmt: skip
        return self.brake_ramp_s * (1.0 + e)


class PathMotion:
    """Path parameter ``s(t)`` (tcp path length) from a piecewise-linear speed profile.

    At rest until :meth:`start`; then a linear ramp to the cruise speed ``v`` over ``accel_time``;
    :meth:`scale` ramps to ``fraction·v`` (up at the start ramp's rate, down at the stop ramp's); :meth:`brake`
    ramps from the current speed to zero over a fixed duration (path-maintaining STOP 1/2: the robot covers
    ``v·T_stop/2``). ``s`` is exact for the profile (trapezoids between breakpoints) and clamped at ``s_end``.

    Args:
        v: Cruise tcp speed (m/s).
        accel_time: Ramp-up duration from rest to ``v`` (s).
        brake_time: Nominal stop duration (s).
        s_end: Path length at the end of the trajectory (m).
    """

    def __init__(self, v: float, accel_time: float, brake_time: float, s_end: float):
        self.v, self.accel_time, self.brake_time, self.s_end = float(v), float(accel_time), float(brake_time), s_end
        self._t, self._v, self._s = [0.0], [0.0], [0.0]
        self.t_start = self.t_brake = self.t_rest = math.inf
        self.fraction = 1.0

    def speed(self, t: float) -> float:
        """Commanded path speed at ``t`` (before the clamp at the path end)."""
        i = int(np.searchsorted(self._t, t, side="right")) - 1
        if i < 0:
            return 0.0
        if i + 1 >= len(self._t):
            return self._v[-1]
        t0, t1, v0, v1 = self._t[i], self._t[i + 1], self._v[i], self._v[i + 1]
        return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1

    def _distance(self, t: float) -> float:
        i = int(np.searchsorted(self._t, t, side="right")) - 1
        if i < 0:
            return 0.0
        v = self.speed(t)
        return self._s[i] + 0.5 * (self._v[i] + v) * (t - self._t[i])

    def _ramp(self, t: float, v_target: float, duration: float) -> None:
        v0 = self.speed(t)
        s0 = self._distance(t)
        i = int(np.searchsorted(self._t, t, side="right"))
        self._t, self._v, self._s = self._t[:i], self._v[:i], self._s[:i]
        self._t.append(t), self._v.append(v0), self._s.append(s0)
        if duration > 0:
            s1 = s0 + 0.5 * (v0 + v_target) * duration
            self._t.append(t + duration), self._v.append(v_target), self._s.append(s1)
        else:
            self._t.append(t), self._v.append(v_target), self._s.append(s0)

    def start(self, t: float) -> None:
        """Start moving at ``t`` (the ramp to ``fraction·v``)."""
        if self.t_start < math.inf:
            return
        self.t_start = t
        self._ramp(t, self.fraction * self.v, self.accel_time * self.fraction)

    def scale(self, t: float, fraction: float) -> None:
        """Change the commanded speed to ``fraction·v`` at ``t`` (an SSM speed limit; no-op while stopping)."""
        fraction = float(min(max(fraction, 0.0), 1.0))
        if abs(fraction - self.fraction) < 1e-9 or self.t_brake < math.inf:
            self.fraction = fraction if self.t_brake == math.inf else self.fraction
            return
        self.fraction = fraction
        if self.t_start == math.inf:
            return
        v0, target = self.speed(t), fraction * self.v
        rate = self.v / (self.accel_time if target > v0 else self.brake_time)
        self._ramp(t, target, abs(target - v0) / rate if rate > 0 else 0.0)

    def brake(self, t: float, duration: float | None = None) -> None:
        """Stop: from ``t`` a linear ramp of the current speed to zero over ``duration`` (default the nominal)."""
        if self.t_brake < math.inf:
            return
        d = self.brake_time if duration is None else float(duration)
        self.t_brake, self.t_rest = t, t + d
        self._ramp(t, 0.0, d)

    def at(self, t: float) -> tuple[float, float]:
        """``(s, ṡ)`` at time ``t`` (clamped at the path end)."""
        s = self._distance(t)
        if s >= self.s_end:
            return self.s_end, 0.0
        return s, self.speed(t)

    def stopped(self, t: float) -> bool:
        """True once the stop ramp is complete."""
        return t >= self.t_rest


class PathSampler:
    """``q(s)`` and ``dq/ds(s)`` of a sampled joint path with tcp path length ``s`` (linear in each segment)."""

    def __init__(self, q_path: np.ndarray, s: np.ndarray):
        self.q, self.s = q_path, s
        self.dqds = np.diff(q_path, axis=0) / np.maximum(np.diff(s), 1e-12)[:, None]

    def __call__(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(q, dq/ds)`` at path length ``s``."""
        k = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2))
        lam = (s - self.s[k]) / max(self.s[k + 1] - self.s[k], 1e-12)
        return self.q[k] + lam * (self.q[k + 1] - self.q[k]), self.dqds[k]


_EYES = ((1.9, 0.6, 1.5), (-0.4, 1.3, 1.7), (1.8, -1.4, 1.6), (-0.6, -1.3, 1.8))


def default_cameras(
    n: int,
    width: int,
    height: int,
    hfov_deg: float,
    rate_hz: float,
    latency_s: float,
    noise_m: float,
    target=(0.8, -0.15, 0.3),
    eyes=_EYES,
) -> list[DepthCamera]:
    """Up to ``len(eyes)`` cameras on stands around the cell, looking at ``target`` (staggered phases)."""
    if not 1 <= n <= len(eyes):
        raise ValueError(f"n_cameras = {n!r}: expected 1..{len(eyes)}")
    intr = Intrinsics.from_fov(width, height, hfov_deg)
    return [
        DepthCamera(
            intr,
            tuple(map(tuple, look_at(e, target))),
            rate_hz,
            latency_s,
            phase_s=i / (n * rate_hz),
            noise_std_m=noise_m,
        )
        for i, e in enumerate(eyes[:n])
    ]


class ObstacleScene:
    """Obstacles: static boxes and optionally one mover (e.g. a :class:`~safety_gpu.Person`) on a device.

    Args:
        static: Boxes that never move.
        mover: An object with ``boxes(t) -> list[Box]`` and ``speed(t) -> float`` (its true speed, m/s).
        device: Where the boxes are rendered.
    """

    def __init__(self, static: list[Box], mover=None, device="cpu"):
        self.static, self.mover, self.device = list(static), mover, device
        self._static_set = BoxSet(self.static, device) if mover is None else None

    def boxes(self, t: float) -> list[Box]:
        """Every box at time ``t``."""
        return self.static + (self.mover.boxes(t) if self.mover is not None else [])

    def box_set(self, t: float) -> BoxSet:
        """The boxes at ``t`` on the device (built once for a static scene)."""
        return self._static_set if self._static_set is not None else BoxSet(self.boxes(t), self.device)

    def gaps(self, volume: RobotVolume, q: np.ndarray, t: float) -> np.ndarray:
        """Surface distance of every capsule to the nearest box at ``t`` ``(K,)`` (m; negative: overlap)."""
        boxes = self.boxes(t)
        a, b, r = volume.world_capsules_q(q).numpy()
        c = np.array([x.center for x in boxes])
        h = np.array([x.half_size for x in boxes])
        R = np.array([x.rotation for x in boxes])
        return capsule_box_distance(a[0], b[0], r[0], c, h, R, volume.device).min(axis=1)


@dataclass
class RunRecord:
    """What one scenario run produced (a row of Table 5.2 or of the scenario study)."""

    speed_scale: float
    tcp_speed_mps: float
    stop_distance_m: float
    closest_capsule: str
    detected: bool
    reason: str
    hit_capsule: str | None
    t_detect_s: float
    S_v_at_detect_m: float
    gap_at_detect_m: float
    v_at_detect_mps: float
    v_reach_at_detect_mps: float
    margin_at_detect_m: float
    human_speed_mps: float
    stop_duration_s: float
    t_first_slowdown_s: float
    static_stop_at_start: bool
    utilization: float
    n_checks: int
    n_frames: int
    detection: SafetyResult | None


def simulate_run(
    monitor: SafetyMonitor,
    path: PathSampler,
    motion: PathMotion,
    cameras: list[DepthCamera],
    scene: ObstacleScene,
    timing: CellTiming,
    rng: np.random.Generator,
    max_time: float,
    speed_scaling: bool = False,
    tracker: Callable[[float], float] | None = None,
    utilization_every: int = 10,
    recorder=None,
) -> RunRecord:
    """One run: cameras → the monitor every detection cycle → decisions act on the robot → rest → measure.

    Args:
        monitor: The monitor (reset here); its ``T_R``/``T_B`` must cover ``timing``.
        path: ``q(s)`` of the trajectory.
        motion: The path-speed profile (started by the first clear decision).
        cameras: Depth cameras (rendered at capture time, delivered after their latency).
        scene: Obstacles.
        timing: The safety loop's timing and noise (cycles, latency, reaction, stop-duration spread).
        rng: Draws the cycle phase and durations, reactions, the stop duration and the depth noise seeds.
        max_time: Simulated time limit (s).
        speed_scaling: Apply the monitor's SSM speed scale to the robot (else only its stops).
        tracker: ``t → the person's measured speed`` passed to each check (``None``: the default ``v_H``).
        utilization_every: Count reserved voxels every this many checks.
        recorder: Optional :class:`~safety_gpu._record.Recorder`.
    """
    volume = monitor.volume
    monitor.reset()
    dt = timing.control_dt_s
    pending: list[list[tuple[float, float, np.ndarray, int]]] = [[] for _ in cameras]
    decisions: list[tuple[float, SafetyResult, float, float]] = []
    next_capture = [c.phase_s for c in cameras]
    lo, hi = timing.detect_cycle_s
    next_check = float(rng.uniform(0.0, lo)) if hi > lo else 0.0
    started, detection, t_detect, gap_detect, stop_dur, t_slow = False, None, math.nan, math.nan, math.nan, math.nan
    static_at_start, dyn_sum, stat_sum, n_util, n_checks, n_frames, vh_detect = None, 0, 0, 0, 0, 0, math.nan
    noise_seed, n_rendered = int(rng.integers(0, 2**31 - 1)), 0
    k, t, res, t_first = 0, 0.0, None, math.nan
    while t <= max_time:
        t = k * dt
        for dec in [d for d in decisions if d[0] <= t + 1e-12]:  # decisions acting by now, in order
            decisions.remove(dec)
            t_apply, r, t_check, vh = dec
            if not started:
                if r.clear:
                    motion.start(t_apply)
                    started, static_at_start = True, r.static_hit_sample is not None
            elif detection is None:
                if r.stop:
                    detection, t_detect, vh_detect = r, t_check, vh
                    stop_dur = timing.draw_stop(rng)
                    motion.brake(t_apply, stop_dur)
                    s_c, _ = motion.at(t_check)
                    gap_detect = float(scene.gaps(volume, path(s_c)[0], t_check).min())
                    if recorder is not None:
                        recorder.detect(t_check, r, path(s_c)[0])
                elif speed_scaling:
                    if r.speed_scale < 1.0 and math.isnan(t_slow):
                        t_slow = t_apply
                    motion.scale(t_apply, r.speed_scale)
        s, sd = motion.at(t)
        q, dqds = path(s)
        for i, cam in enumerate(cameras):  # captures (rendered lazily: only a frame a check uses is drawn)
            while next_capture[i] <= t + 1e-12:
                tc = next_capture[i]
                pending[i].append((tc + cam.latency_s, tc, path(motion.at(tc)[0])[0], n_frames))
                next_capture[i] += 1.0 / cam.rate_hz
                n_frames += 1
        if t >= next_check - 1e-12 and detection is None:
            for i, cam in enumerate(cameras):  # the newest delivered frame of each camera reaches the monitor
                due = [f for f in pending[i] if f[0] <= t + 1e-12]
                if not due:
                    continue
                pending[i] = [f for f in pending[i] if f[0] > t + 1e-12]
                _, tc, qc, n = due[-1]
                seed = (noise_seed + 7919 * n) % 2**31
                img = render_depth(cam, scene.box_set(tc), volume.world_capsules_q(qc), seed=seed)
                monitor.update_depth(i, img, cam.intrinsics, cam.pose, tc, qc)
                n_rendered += 1
                if recorder is not None:
                    recorder.frame(t, i, qc)
            vh = tracker(t) if tracker is not None else None
            res = monitor.check(q, dqds * sd, t, vh)
            n_checks += 1
            t_first = t if math.isnan(t_first) else t_first
            cycle = math.ceil(timing.draw_cycle(rng) / dt - 1e-9) * dt
            next_check = t + cycle
            t_ready = t + (cycle if timing.detect_latency == "cycle" else 0.0)
            decisions.append((t_ready + timing.draw_reaction(rng), res, t, math.nan if vh is None else vh))
            if started and res.clear and n_checks % utilization_every == 0 and res.window is not None:
                k0, k1 = res.window
                dyn_sum += monitor.sweep.reserved_count(k0, k1 - 1)
                stat_sum += monitor.sweep.reserved_count(k0, monitor.sweep.n_segments - 1)
                n_util += 1
        if recorder is not None and started:
            recorder.state(t, q, res)
        if detection is not None and motion.stopped(t):
            break
        if started and s >= motion.s_end:
            break
        k += 1
    # Measure at rest: when the stop ramp ended, at the path end, or (never started) at the first check.
    t_end = min(t, motion.t_rest) if started else (t_first if math.isfinite(t_first) else t)
    s_final, _ = motion.at(t_end)
    d = scene.gaps(volume, path(s_final)[0], t_end)
    j = int(np.argmin(d))
    det = detection
    return RunRecord(
        speed_scale=math.nan,
        tcp_speed_mps=motion.v,
        stop_distance_m=float(d[j]),
        closest_capsule=volume.names[j],
        detected=det is not None,
        reason=(
            det.reason.value
            if det is not None
            else "none"
            if started
            else f"blocked at start: {res.reason.value if res else 'no check'}"
        ),
        hit_capsule=det.hit_capsule if det is not None else None,
        t_detect_s=t_detect,
        S_v_at_detect_m=det.S_v if det is not None else math.nan,
        gap_at_detect_m=gap_detect,
        v_at_detect_mps=det.v_R if det is not None else math.nan,
        v_reach_at_detect_mps=det.v_reach if det is not None else math.nan,
        margin_at_detect_m=det.margin_m if det is not None else math.nan,
        human_speed_mps=vh_detect,
        stop_duration_s=stop_dur,
        t_first_slowdown_s=t_slow,
        static_stop_at_start=bool(static_at_start),
        utilization=(dyn_sum / stat_sum if stat_sum else math.nan),
        n_checks=n_checks,
        n_frames=n_rendered,
        detection=det,
    )
