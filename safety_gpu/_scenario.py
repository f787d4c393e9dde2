"""The thesis' Table 5.2 scenario: the KR10 repeats one linear motion toward a static box at rising speeds.

* **Path.** A Cartesian straight line of the tcp at constant tool orientation (KUKA ``LIN``), sampled every
  ``path_step_m`` and solved by damped least-squares IK, or a joint-space line (``PTP``).
* **Timing.** "Max joint velocities ``q̇0·k``" (Table 5.2): the tcp moves at the largest constant speed for
  which no joint exceeds ``k·q̇0`` anywhere on the path, after a linear acceleration ramp.
* **Cameras.** :class:`~safety_gpu.DepthCamera` frames are rendered at capture time (robot at its
  capture-time pose) and delivered ``latency_s`` later; the monitor self-removes the robot at that pose.
* **Monitor.** Checks every control cycle (``control_dt_s``, KUKA RSI 4 ms) with the latest frames.
* **Reaction and braking.** A STOP seen at cycle ``t_k`` reaches the robot one control cycle later; the
  robot then performs a path-maintaining stop (STOP 1/2) modelled as a linear speed ramp to zero over
  ``brake_ramp_s``, i.e. it covers ``v·brake_ramp_s/2``. The final surface distance to the obstacle is
  measured exactly (capsule–box distance).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from cfw_learn import FRAMES, RobotModel, pose_error

from ._camera import Intrinsics, look_at
from ._geometry import capsule_box_distance
from ._monitor import SafetyMonitor, SafetyResult
from ._robot_volume import RobotVolume
from ._sensors import Box, BoxSet, DepthCamera, render_depth

log = logging.getLogger(__name__)
_TCP = FRAMES.index("tcp")


def solve_ik(volume: RobotVolume, T_target: np.ndarray, q_seed: np.ndarray, iters: int = 100,
             tol: float = 1e-10, damping: float = 1e-4) -> np.ndarray:  # fmt: skip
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


@dataclass
class PathMotion:
    """Path parameter ``s(t)`` (tcp path length): rest, linear ramp-up, cruise, optional linear ramp-down.

    Attributes:
        v: Cruise tcp speed (m/s).
        accel_time: Ramp-up duration (s).
        brake_time: Ramp-down duration (s) of a stop (linear speed ramp, fixed duration).
        s_end: Path length at the end of the trajectory (m).
    """

    v: float
    accel_time: float
    brake_time: float
    s_end: float
    t_start: float = math.inf
    t_brake: float = math.inf

    def _free(self, t: float) -> tuple[float, float]:
        tau = t - self.t_start
        if tau <= 0:
            return 0.0, 0.0
        if tau < self.accel_time:
            return 0.5 * self.v * tau * tau / self.accel_time, self.v * tau / self.accel_time
        return 0.5 * self.v * self.accel_time + self.v * (tau - self.accel_time), self.v

    def at(self, t: float) -> tuple[float, float]:
        """``(s, ṡ)`` at time ``t`` (clamped at the path end)."""
        if t <= self.t_brake:
            s, sd = self._free(t)
        else:
            s0, v0 = self._free(self.t_brake)
            tau = min(t - self.t_brake, self.brake_time)
            s = s0 + v0 * tau - 0.5 * v0 * tau * tau / self.brake_time
            sd = v0 * (1.0 - tau / self.brake_time)
        if s >= self.s_end:
            return self.s_end, 0.0
        return s, sd

    def stopped(self, t: float) -> bool:
        """True once the stop ramp is complete."""
        return t >= self.t_brake + self.brake_time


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


def default_cameras(n: int, width: int, height: int, hfov_deg: float, rate_hz: float, latency_s: float,
                    noise_m: float, target=(0.8, -0.15, 0.3)) -> list[DepthCamera]:  # fmt: skip
    """Up to four cameras on stands around the cell, looking at the obstacle region (staggered phases)."""
    eyes = [(1.9, 0.6, 1.5), (-0.4, 1.3, 1.7), (1.8, -1.4, 1.6), (-0.6, -1.3, 1.8)]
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
        )  # fmt: skip
        for i, e in enumerate(eyes[:n])
    ]


@dataclass
class RunRecord:
    """What one scenario run produced (a row of Table 5.2)."""

    speed_scale: float
    tcp_speed_mps: float
    stop_distance_m: float
    closest_capsule: str
    detected: bool
    reason: str
    t_detect_s: float
    S_v_at_detect_m: float
    gap_at_detect_m: float
    static_stop_at_start: bool
    utilization: float
    n_checks: int
    n_frames: int
    detection: SafetyResult | None


def simulate_run(monitor: SafetyMonitor, model: RobotModel, path: PathSampler, motion: PathMotion,
                 cameras: list[DepthCamera], boxes: BoxSet, obstacle: list[Box], dt: float, max_time: float,
                 seed: int = 0, utilization_every: int = 10, recorder=None) -> RunRecord:  # fmt: skip
    """Run one approach: cameras → monitor every ``dt`` → stop command one cycle later → braking → measure."""
    volume = monitor.volume
    monitor.reset()
    pending: list[tuple[float, int, object, float, np.ndarray]] = []
    next_capture = [c.phase_s for c in cameras]
    started, detection, t_detect, gap_detect = False, None, math.nan, math.nan
    static_at_start, dyn_sum, stat_sum, n_util, n_checks, n_frames = None, 0, 0, 0, 0, 0
    centers = np.array([b.center for b in obstacle])
    halves = np.array([b.half_size for b in obstacle])
    rots = np.array([b.rotation for b in obstacle])

    def gap(q):
        a, b, r = volume.world_capsules_q(q).numpy()
        return capsule_box_distance(a[0], b[0], r[0], centers, halves, rots, volume.device).min(axis=1)

    k, t, res = 0, 0.0, None
    while t <= max_time:
        t = k * dt
        s, sd = motion.at(t)
        q, dqds = path(s)
        for i, cam in enumerate(cameras):
            while next_capture[i] <= t + 1e-12:
                tc = next_capture[i]
                qc, _ = path(motion.at(tc)[0])
                img = render_depth(cam, boxes, volume.world_capsules_q(qc), seed=(seed * 7919 + n_frames) % 2**31)
                pending.append((tc + cam.latency_s, i, img, tc, qc))
                next_capture[i] += 1.0 / cam.rate_hz
                n_frames += 1
        for item in [p for p in pending if p[0] <= t + 1e-12]:
            pending.remove(item)
            _, i, img, tc, qc = item
            monitor.update_depth(i, img, cameras[i].intrinsics, cameras[i].pose, tc, qc)
            if recorder is not None:
                recorder.frame(t, i, qc)
        res = monitor.check(q, dqds * sd, t)
        n_checks += 1
        if not started:
            if res.clear:
                motion.t_start = t + dt  # the start command reaches the robot one cycle later
                started = True
                static_at_start = res.static_hit_sample is not None
        elif detection is None:
            if res.stop:
                detection, t_detect = res, t
                motion.t_brake = t + dt
                gap_detect = float(gap(q).min())
                if recorder is not None:
                    recorder.detect(t, res, q)
            elif k % utilization_every == 0 and res.window is not None:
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
    s_final, _ = motion.at(t)
    q_final, _ = path(s_final)
    d = gap(q_final)
    j = int(np.argmin(d))
    return RunRecord(
        speed_scale=math.nan,
        tcp_speed_mps=motion.v,
        stop_distance_m=float(d[j]),
        closest_capsule=volume.names[j],
        detected=detection is not None,
        reason=(
            detection.reason.value
            if detection is not None
            else "none"
            if started
            else f"blocked at start: {res.reason.value if res else 'no check'}"
        ),  # fmt: skip
        t_detect_s=t_detect,
        S_v_at_detect_m=(detection.S_v if detection is not None else math.nan),
        gap_at_detect_m=gap_detect,
        static_stop_at_start=bool(static_at_start),
        utilization=(dyn_sum / stat_sum if stat_sum else math.nan),
        n_checks=n_checks,
        n_frames=n_frames,
        detection=detection,
    )
