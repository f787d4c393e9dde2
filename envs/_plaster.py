"""The plastering batch: the knife estimator closes the inclination loop of the compliant KR10 (thesis §6.3.1).

:class:`PlasterBatch` holds ``B`` worlds as tensors (world index first) and runs one clock for all of them, in
repeating 100 ms patterns of 100 plant ticks:

* **plant, 1 kHz** — the joint servos follow the RSI-interpolated command (a PT2 per joint, discretized exactly);
  the knife tip touches a piece-wise flat surface with a step (smoothed over ``step_width_mm``); the blade's load
  and shape come from the quasi-static elastica (:class:`knife_net.ContactTable`) and the F/T sensor reads the
  contact wrench at the mount, with noise;
* **compliance controller, 250 Hz** (RSI 4 ms) — the one :class:`controllers.ComplianceController` tracks the
  commanded mount pose with the measured wrench (admittance) and, with ``force_control``, a normal force;
* **outer loop, 100 Hz** — the constant-velocity Kalman upsampler (an update where a delayed estimate arrives,
  a prediction everywhere), the PT1, the signed angle error (Eq 6.15) between the desired and the estimated tip
  tangent, the PI, and the rotation of the commanded mount pose about the estimated tip (Eq 6.16); the path
  advances along the surface;
* **camera + estimator, 30 Hz** — frames at 0, 33 and 67 ms of every 100 ms: the knife simulator renders the
  blade under the contact load (``estimator="cnn"``: :class:`knife_net.KnifeStream` + :class:`knife_net.
  KnifeEstimator` on the device, frames never leave it), or the truth plus noise (``"oracle"``); the estimate
  reaches the outer loop ``latency`` later (per world, 1–2 frames). ``"truth"`` feeds the true shape at 100 Hz.

Per-world differences (latency, estimator noise, step position, appearance) are tensor data drawn from each world's
counter-based stream (:mod:`envs._rng`), so world ``i`` of a batch equals a single world seeded ``i`` (except the
rendered appearance in ``cnn`` mode, which the knife stream draws per batch). The geometry (mount frame ``M``,
surface normal ``n``, path ``−t``) is built from the robot's start pose: ``x_M`` (the blade) along the tcp's
approach axis, the surface inclined to it so that the blade meets it at ``inclination_deg`` minus the initial
error after it deflects.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
import torch

from cfw_learn import Config, Device, check, load_kr10, resolve_device
from controllers import (
    PT1,
    ComplianceConfig,
    ComplianceController,
    ComplianceGains,
    DiscreteLTI,
    InclinationPI,
    KalmanUpsampler,
    StateSpace,
    inclination_error,
    knife_tip_transform,
    rotate_about_tip,
)

from . import _rng

__all__ = ["ESTIMATORS", "PlasterBatch", "PlasterConfig", "Q_PLASTER", "episode_metrics", "summarize"]

log = logging.getLogger(__name__)

ESTIMATORS = ("cnn", "oracle", "truth")
Q_PLASTER = (0.0, -math.pi / 2, math.pi / 2, 0.0, math.pi / 2, 0.0)
"""Start configuration: the tool pointing down (the contact demo's), the blade along the tool's approach axis."""

# tcp → mount frame M of knife_net: x_M (blade) = z_tcp, y_M = y_tcp, z_M = -x_tcp
_R_TCP_M = ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
_C_LAT, _C_NOISE, _C_STEP, _C_FT = 1, 2, 3, 1 << 24
_STATE_FIELDS = ("q", "u", "qd", "T_base_tcp", "twist", "F_net", "F_ctrl", "has_prev", "fault", "limited")


@dataclasses.dataclass
class PlasterConfig(Config):
    """The plastering cell and its loops (every value the thesis leaves open is a field here, with its default).

    Attributes:
        estimator: ``cnn`` (rendered frames + the estimator), ``oracle`` (truth + noise + latency), ``truth``.
        open_loop: no inclination correction (the commanded orientation stays the start one).
        force_control: with a normal force target (``target_force_n``); off, the tip is pressed ``press_mm`` into
            the surface through the impedance (the thesis validated with force control off).
        duration_s: simulated time.
        inclination_deg: reference of the tip's angle to the surface (the thesis: 45°).
        initial_error_deg: the tip starts this far below the reference (the closed-loop step response).
        path_speed_mm_s: speed of the commanded tip along the surface.
        step_time_s: ``(lo, hi)`` of the per-world time at which the tip reaches the step (the thesis: ≈ 12 s).
        step_height_mm: height of the surface step toward the robot.
        step_width_mm: the step rises over this length of path (a smoothstep; the blade rides up its edge). At
            the default speed 10 mm take 1 s, twice the loop's settling time; a 2 mm step (0.2 s) is faster than
            the loop, whose peak error then stays close to the open loop's.
        press_mm: commanded depth of the undeformed tip below the surface at the start.
        target_force_n: normal force with ``force_control``.
        force_pi_scale: with ``force_control`` the inclination PI's gains are scaled by this. The force loop
            moves the mount along the normal (no spring there), so a rotation about the tip no longer keeps the
            tip put and the inner loop the PI was designed on changes; and the soft blade (≈ 0.4 N/mm) makes the
            force loop slow (damping over blade stiffness ≈ 1.6 s). The documented results use force control off,
            as the thesis's validation did.
        friction: kinetic friction coefficient at the tip.
        latency_frames: ``(lo, hi)`` per-world delay of an estimate behind its frame, in camera frames.
        camera_rate_hz: frame rate (30: frames at 0, 33, 67 ms of every 100 ms).
        oracle_std: noise ``(Δx mm, Δz mm, Δφ deg)`` of the ``oracle`` estimator (the shipped estimator's test MAE
            as a Gaussian σ).
        kp, ki: PI gains (rad/rad, 1/s) — what ``cfw plaster design`` gives for the identified inner loop of the
            default cell (5 % overshoot, 455 ms into ±10 % of the start error, with the mean latency as delay).
        pt1_time_constant_s: the low-pass after the Kalman filter.
        ft_noise_n: σ of the F/T force noise per 1 kHz sample (moments: × 0.01 m).
        servo_omega, servo_zeta: the joint servos' PT2 (per joint).
        stiffness, damping, mass: translational impedance of the mount (N/m, N·s/m, kg).
        rot_stiffness, rot_damping, rot_inertia: rotational impedance (N·m/rad, N·m·s/rad, kg·m²): the preset
            that gives the inner inclination loop the thesis's identified dynamics (``cfw plaster identify``).
    """

    estimator: str = "oracle"
    open_loop: bool = False
    force_control: bool = False
    duration_s: float = 20.0
    inclination_deg: float = 45.0
    initial_error_deg: float = 5.0
    path_speed_mm_s: float = 10.0
    step_time_s: tuple[float, float] = (11.0, 13.0)
    step_height_mm: float = 2.0
    step_width_mm: float = 10.0
    press_mm: float = 6.0
    target_force_n: float = 4.0
    force_pi_scale: float = 0.25
    friction: float = 0.3
    latency_frames: tuple[float, float] = (1.0, 2.0)
    camera_rate_hz: float = 30.0
    oracle_std: tuple[float, float, float] = (0.25, 0.4, 0.6)
    kp: float = 0.069
    ki: float = 3.746
    pt1_time_constant_s: float = 0.02
    ft_noise_n: float = 0.1
    servo_omega: float = 2.0 * math.pi * 20.0
    servo_zeta: float = 0.9
    stiffness: float = 4000.0
    damping: float = 2.0 * 1.4 * math.sqrt(4000.0 * 12.0)
    mass: float = 12.0
    rot_stiffness: float = 5.0
    rot_damping: float = 3.0
    rot_inertia: float = 0.12

    def validate(self) -> None:
        super().validate()
        check(self.estimator in ESTIMATORS, "estimator", self.estimator, f"one of {ESTIMATORS}")
        check(self.camera_rate_hz == 30.0, "camera_rate_hz", self.camera_rate_hz, "30 (the 100 ms pattern)")
        for k in (
            "duration_s",
            "path_speed_mm_s",
            "step_width_mm",
            "press_mm",
            "target_force_n",
            "force_pi_scale",
            "servo_omega",
            "servo_zeta",
            "stiffness",
            "damping",
            "mass",
            "rot_stiffness",
            "rot_damping",
            "rot_inertia",
            "pt1_time_constant_s",
        ):
            v = getattr(self, k)
            check(isinstance(v, int | float) and math.isfinite(v) and v > 0, k, v, "a finite number > 0")
        for k in ("step_height_mm", "friction", "ft_noise_n", "kp", "ki", "initial_error_deg"):
            v = getattr(self, k)
            check(isinstance(v, int | float) and math.isfinite(v) and v >= 0, k, v, "a finite number >= 0")
        check(20.0 <= self.inclination_deg <= 70.0, "inclination_deg", self.inclination_deg, "in [20, 70] deg")
        check(0 <= self.step_time_s[0] <= self.step_time_s[1], "step_time_s", self.step_time_s, "0 <= lo <= hi")
        lo, hi = self.latency_frames
        check(0 <= lo <= hi <= 2.9, "latency_frames", self.latency_frames, "0 <= lo <= hi < 3 frames")
        check(all(v >= 0 for v in self.oracle_std), "oracle_std", self.oracle_std, "three values >= 0")

    @property
    def ticks(self) -> int:
        """Plant ticks (1 kHz) of the run, whole 100 ms patterns."""
        return 100 * max(1, round(self.duration_s / 0.1))


def _pt2_lti(omega: float, zeta: float, h: float) -> DiscreteLTI:
    A = np.array([[0.0, 1.0], [-(omega**2), -2 * zeta * omega]])
    B = np.array([[0.0], [omega**2]])
    return DiscreteLTI(StateSpace(A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))), h, "foh")


class PlasterBatch:
    """``B`` plastering worlds on one device (see the module docstring).

    Args:
        config: the cell (validated here).
        num_envs: worlds ``B``.
        device: ``auto|cpu|cuda[:N]`` or a resolved device.
        seeds: per-world seeds ``(B,)`` (default ``0 … B−1``).
        estimator: a :class:`knife_net.KnifeEstimator` (``cnn`` mode; default: the shipped one).
        stream: a :class:`knife_net.KnifeStream` of ``B`` worlds for the renders (``cnn`` mode; default: the
            ``target`` profile).
    """

    def __init__(
        self,
        config: PlasterConfig,
        num_envs: int = 1,
        device: str | Device | None = "cpu",
        seeds: Any = None,
        estimator: Any = None,
        stream: Any = None,
    ) -> None:
        import knife_net as kn

        config.validate()
        check(isinstance(num_envs, int) and num_envs >= 1, "num_envs", num_envs, "an int >= 1")
        self.cfg = cfg = config
        self.B = B = num_envs
        self.device = resolve_device(device)
        dev = self.device.torch
        self.tk = tk = {"dtype": torch.float64, "device": dev}
        self.knife = kn.KnifeParams()
        self.L_mm, self.EI = float(self.knife.length_mm), float(self.knife.ei_nm2)
        self.contact = kn.ContactTable(mu=cfg.friction, device=dev)
        # controller: rotational impedance on the inclination axis (y of the tcp), translational on the rest
        g = ComplianceGains(
            stiffness=(cfg.stiffness,) * 3 + (cfg.rot_stiffness,) * 3,
            damping=(cfg.damping,) * 3 + (cfg.rot_damping,) * 3,
            mass=cfg.mass, inertia=(cfg.rot_inertia,) * 3,
        )  # fmt: skip
        ccfg = ComplianceConfig(cycle=0.004, on_bad_input="hold", gains=g, wrench_frame="base", gains_frame="tool")
        self.model = load_kr10("knife_mount")
        self.ctrl = ComplianceController(self.model, ccfg, n_envs=B, device=self.device, dtype=torch.float64)
        self.kin = self.ctrl.kinematics
        self.q0 = torch.tensor(Q_PLASTER, **tk)
        self.state = self.ctrl.reset(self.q0)
        self.R_tcp_M = torch.tensor(_R_TCP_M, **tk).T  # columns x_M, y_M, z_M in tcp axes
        T0 = self.state.T_base_tcp[0]
        R0 = T0[:3, :3] @ self.R_tcp_M
        self.x_M0, self.y_M0, self.z_M0, self.O0 = R0[:, 0], R0[:, 1], R0[:, 2], T0[:3, 3].clone()
        # task geometry: surface normal n and path direction -t in the blade plane (module docstring)
        ref = math.radians(cfg.inclination_deg)
        self.theta0 = self._start_inclination(ref - math.radians(cfg.initial_error_deg))
        th = self.theta0
        self.n = -math.sin(th) * self.x_M0 + math.cos(th) * self.z_M0
        self.t = math.cos(th) * self.x_M0 + math.sin(th) * self.z_M0
        self.axis = -self.y_M0  # x_K: the inclination axis
        L = self.L_mm * 1e-3
        self.p0 = self.O0 + L * self.x_M0 + cfg.press_mm * 1e-3 * self.n
        self.z_desired = torch.zeros(B, 3, **tk)
        self.set_reference_residual(torch.zeros(B, **tk))
        # servos: one PT2 per joint, FOH over each cycle's four 1 kHz ticks
        lti = _pt2_lti(cfg.servo_omega, cfg.servo_zeta, 1e-3).to_torch(dev)
        self._Phi, self._G1, self._G2 = lti.Phi, lti.G1[:, 0], lti.G2[:, 0]
        # state tensors (all preallocated, updated in place)
        z = lambda *s: torch.zeros(*s, **tk)  # noqa: E731
        self.servo = z(B, 6, 2)  # joint position and velocity
        self.q_prev_cmd, self.q_cmd = z(B, 6), z(B, 6)
        self.X_d = self.state.T_base_tcp.clone()
        self.F_sens, self.F_d = z(B, 6), z(B, 6)
        self.shape_true, self.shape_est = z(B, 3), z(B, 3)
        self._theta_mount, self._T_tcp, self._wrench = z(B), z(B, 4, 4), z(B, 6)  # plant outputs (in place)
        self._s_tip = z(B)  # path coordinate of the tip at the last tick (where the surface height is read)
        self._cyc = {"T_tcp": z(4, B, 4, 4), "theta": z(4, B), "shape": z(4, B, 3), "alpha": z(4, B),
                     "normal_n": z(4, B), "wrench": z(4, B, 6),
                     "in_contact": torch.zeros(4, B, dtype=torch.bool, device=dev),
                     "overload": torch.zeros(4, B, dtype=torch.bool, device=dev)}  # fmt: skip
        self.alpha, self.normal_n = z(B), z(B)
        self.in_contact = torch.zeros(B, dtype=torch.bool, device=dev)
        self.contact_seen = torch.zeros_like(self.in_contact)
        self.losses = torch.zeros(B, dtype=torch.int64, device=dev)
        self.overloads = torch.zeros_like(self.losses)
        self.unstable = torch.zeros_like(self.in_contact)
        self.u_prev = z(B)
        self.tick = 0  # plant ticks since the start (host); the RNG counters use tick_t (device, for capture)
        self.tick_t = torch.zeros((), dtype=torch.int64, device=dev)
        self.holding = False  # warm-up: no correction, no path motion
        self.log: dict[str, torch.Tensor] | None = None
        self.log_i = torch.zeros((), dtype=torch.int64, device=dev)
        self.seed_t = torch.as_tensor(np.arange(B) if seeds is None else seeds, dtype=torch.int64, device=dev)
        check(self.seed_t.numel() == B, "seeds", seeds, f"{B} seeds")
        self.key = _rng.episode_key(self.seed_t, torch.zeros_like(self.seed_t))
        self.latency_ticks = z(B)
        self.step_s = z(B)
        scale = cfg.force_pi_scale if cfg.force_control else 1.0
        self.pi = InclinationPI(cfg.kp * scale, cfg.ki * scale, n_worlds=B, dt=0.01, device=dev, dtype=torch.float64)
        self.kalman = KalmanUpsampler(B, dt=0.01, device=dev, dtype=torch.float64)
        self.pt1 = PT1(cfg.pt1_time_constant_s, 0.01)
        self._ring = z(10, B, 3)  # estimates by the outer tick of their frame, for the per-world delay
        self._ring_has = torch.zeros(10, B, dtype=torch.bool, device=dev)
        self.est, self.stream = estimator, stream
        if cfg.estimator == "cnn":
            self.est = estimator or kn.KnifeEstimator.pretrained(device=self.device)
            self.stream = stream or kn.KnifeStream("target", batch=B, device=self.device, seed=int(self.seed_t[0]))
            check(self.stream.B == B, "stream.B", self.stream.B, f"{B} worlds")
        self.reset()

    # ------------------------------------------------------------------------------------------ set-up
    def reseed(self, seeds: Any) -> None:
        """New per-world seeds ``(B,)``, written in place (a captured CUDA graph stays valid), then :meth:`reset`.

        The worlds then run as in a new batch built with these ``seeds``; the ``cnn`` mode's render stream keeps
        the seed it was built with.
        """
        s = torch.as_tensor(seeds, dtype=torch.int64, device=self.device.torch).reshape(-1)
        check(s.numel() == self.B, "seeds", seeds, f"{self.B} seeds")
        self.seed_t.copy_(s)
        self.key.copy_(_rng.episode_key(self.seed_t, torch.zeros_like(self.seed_t)))
        self.reset()

    def set_reference_residual(self, residual: torch.Tensor) -> None:
        """Per-world offset (rad) ``(B,)`` of the inclination reference: the desired tip tangent, in place."""
        ref = math.radians(self.cfg.inclination_deg) + residual.to(torch.float64)
        self.z_desired.copy_(torch.cos(ref)[:, None] * self.t - torch.sin(ref)[:, None] * self.n)

    def _start_inclination(self, tip_angle: float) -> float:
        """Mount inclination whose deflected tip meets the surface at ``tip_angle`` (rad) at the start press."""
        th = tip_angle
        one = lambda v: torch.tensor([v], **self.tk)  # noqa: E731
        L = self.L_mm * 1e-3
        for _ in range(30):  # fixed point θ = tip + Δφ(θ): Δφ varies slowly with θ
            gap = L * (-math.sin(th)) + self.cfg.press_mm * 1e-3  # unloaded tip press_mm under the surface
            c = self.contact.solve(one(th), one(gap), one(self.L_mm), one(self.EI))
            th_new = tip_angle + math.radians(float(c.shape[0, 2]))
            if abs(th_new - th) < 1e-10:
                break
            th = th_new
        return th

    def reset(self) -> None:
        """All worlds back to the start (at rest, the blade pressed), with their per-world draws."""
        cfg, B = self.cfg, self.B
        s = self.state
        self.ctrl.reset(self.q0, state=s)
        self.servo.zero_()
        self.servo[:, :, 0] = self.q0
        self.q_cmd.copy_(self.q0.expand(B, 6))
        self.q_prev_cmd.copy_(self.q_cmd)
        self.X_d.copy_(s.T_base_tcp)
        lo, hi = cfg.latency_frames
        lat = lo + (hi - lo) * _rng.uniform_k(self.key, _C_LAT)
        self.latency_ticks.copy_(lat * 100.0 / cfg.camera_rate_hz)  # in outer ticks (10 ms)
        a, b = cfg.step_time_s
        self.step_s.copy_(a + (b - a) * _rng.uniform_k(self.key, _C_STEP))
        for t in (self.F_sens, self.shape_true, self.shape_est, self.alpha, self.normal_n, self.u_prev):
            t.zero_()
        for t in (self.in_contact, self.contact_seen, self.unstable, self._ring_has):
            t.fill_(False)
        self.tick = 0
        self.tick_t.zero_()
        self.pi.reset()
        self._plant_start()  # the start shape and wrench
        self.F_sens.copy_(self._wrench)
        self._restart_filters()
        if self.cfg.force_control:
            self.F_d[:, :3] = -cfg.target_force_n * self.n
        if self.stream is not None:
            self.stream.begin_episode()
        self._warm_up()

    def _restart_filters(self) -> None:
        self.kalman.reset(self.shape_true)
        self.pt1.reset(self.shape_true.clone())
        self.shape_est.copy_(self.shape_true)
        self._ring_has.fill_(False)

    def _warm_up(self, patterns: int | None = None) -> None:
        """Settle the compliant arm on the pressed blade, set the start error exactly, settle again (not logged).

        The arm yields to the contact wrench through its impedance, which changes the blade's deflection; after
        the first settle the commanded orientation is rotated about the tip (Eq 6.16) by what the true tip angle
        misses of ``inclination − initial_error``, then the arm settles once more. The clock then restarts at 0.
        """
        cfg = self.cfg
        patterns = patterns or (8 if cfg.force_control else 4)  # the force loop settles slower (≈ 0.4 s)
        self.holding = True
        rounds = 4 if cfg.force_control else 2  # with a force target the deflection keeps moving: re-correct
        for rnd in range(rounds):
            for _ in range(patterns):
                self.pattern()
            if rnd < rounds - 1:
                want = cfg.inclination_deg - cfg.initial_error_deg
                miss = torch.deg2rad(self.true_inclination_deg() - want)
                T_MK = knife_tip_transform(self.shape_true, self.L_mm)
                Xd_M = self.mount_pose(self.X_d)
                new_M = rotate_about_tip(Xd_M @ T_MK, T_MK, miss)
                self.X_d[:, :3, :3] = new_M[:, :3, :3] @ self.R_tcp_M.T
                self.X_d[:, :3, 3] = new_M[:, :3, 3]
        self.holding = False
        self.tick = 0
        self.tick_t.zero_()
        self.pi.reset()
        self.u_prev.zero_()
        self._restart_filters()
        for t in (self.losses, self.overloads):
            t.zero_()
        self.contact_seen.copy_(self.in_contact)
        self.unstable.fill_(False)

    # ------------------------------------------------------------------------------------------ plant
    def mount_pose(self, T_base_tcp: torch.Tensor) -> torch.Tensor:
        """``T_base_M`` ``(B, 4, 4)`` of tcp poses (the mount frame shares the tcp's origin)."""
        T = T_base_tcp.clone()
        T[:, :3, :3] = T_base_tcp[:, :3, :3] @ self.R_tcp_M
        return T

    def surface_height(self, s: torch.Tensor, step_s: torch.Tensor) -> torch.Tensor:
        """Surface height over the path coordinate ``s`` (m): the step lies where the tip is at time ``step_s``."""
        cfg = self.cfg
        v = cfg.path_speed_mm_s * 1e-3
        s_step = self._s_tip0 - v * step_s  # the tip moves along -t
        w = cfg.step_width_mm * 1e-3
        u = ((s_step - s) / w + 0.5).clamp(0.0, 1.0)
        return cfg.step_height_mm * 1e-3 * u * u * (3 - 2 * u)

    def _contact(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """Contact of joint positions ``q`` ``(n, 6)`` (any number of worlds × ticks): shape, load, wrench, pose."""
        n = q.shape[0]
        frames, _ = self.kin.fk_jacobian(q, validate=False)
        T_tcp = frames[:, -1]
        T = self.mount_pose(T_tcp)
        O, xM, zM = T[:, :3, 3], T[:, :3, 0], T[:, :3, 2]
        d = O - self.p0
        n_O, s_O = d @ self.n, d @ self.t
        theta = torch.atan2(-(xM @ self.n), xM @ self.t)
        L = self.L_mm * 1e-3
        Lt = torch.full_like(theta, self.L_mm)
        EI = torch.full_like(theta, self.EI)
        k = n // self.B
        step_s = self.step_s.repeat(k)
        # the surface height under the tip where it was at the last tick (it moves < 0.05 mm in a cycle)
        c = self.contact.solve(theta, self.surface_height(self._s_tip.repeat(k), step_s) - n_O, Lt, EI)
        dxh, dzh = c.shape[:, 0] * 1e-3 / L, c.shape[:, 1] * 1e-3 / L
        s_tip = s_O + L * ((1 - dxh) * torch.cos(theta) + dzh * torch.sin(theta))
        self._s_tip.copy_(s_tip[-self.B :])
        F = c.force_m[:, 0:1] * xM + c.force_m[:, 1:2] * zM  # on the tip, base axes
        r = L * ((1 - dxh[:, None]) * xM + dzh[:, None] * zM)
        wrench = torch.cat([F, torch.linalg.cross(r, F)], -1)
        return {"T_tcp": T_tcp, "theta": theta, "shape": c.shape, "alpha": c.alpha, "normal_n": c.normal_n,
                "wrench": wrench, "in_contact": c.in_contact, "overload": c.overload}  # fmt: skip

    def _plant_start(self) -> None:
        """The contact of the start configuration, as tick 3 of a cycle before the first."""
        self._s_tip.fill_(self._s_tip0)
        self._contact(self.servo[:, :, 0])  # the deflected tip's position, then its contact
        c = self._contact(self.servo[:, :, 0])
        for k, v in c.items():
            self._cyc[k][3].copy_(v)
        self._apply_tick(3)

    def _plant_cycle(self) -> None:
        """The four 1 kHz ticks of one cycle at once: servos toward the interpolated command, contact, F/T samples.

        The servo response over a cycle depends only on the cycle's command (the RSI interpolation), so the four
        ticks' joint positions are stepped first and their contact solved in one batch of ``4 B``.
        """
        B = self.B
        du = (self.q_cmd - self.q_prev_cmd) / 4.0
        x = self.servo
        qs = []
        for j in range(4):
            u = self.q_prev_cmd + du * j
            x = x @ self._Phi.T + self._G1 * u[..., None] + self._G2 * du[..., None]
            qs.append(x[:, :, 0])
        self.servo.copy_(x)
        c = self._contact(torch.cat(qs))
        for k, v in c.items():
            self._cyc[k].copy_(v.reshape(4, B, *v.shape[1:]))
        ticks = self.tick_t + torch.arange(4, device=self.device.torch)
        counter = (ticks[:, None] * 6 + _C_FT) + torch.arange(6, device=self.device.torch)[None]  # (4, 6)
        noise = _rng.normal_k(self.key[None, :, None], counter[:, None, :]) * self.cfg.ft_noise_n
        noise[..., 3:] *= 0.01
        self.F_sens.copy_((self._cyc["wrench"] + noise).mean(0))  # the cycle's mean sample, for the next step
        inc = self._cyc["in_contact"]  # (4, B)
        seen = torch.cummax(inc.long(), 0).values.bool() | self.contact_seen  # contact seen by each tick
        self.losses += (seen & ~inc).long().sum(0)
        self.contact_seen.copy_(seen[-1])
        self.overloads += self._cyc["overload"].long().sum(0)

    def _apply_tick(self, j: int) -> None:
        """Expose the plant state after tick ``j`` of the current cycle (what the events of the next tick see)."""
        c = self._cyc
        self.shape_true.copy_(c["shape"][j])
        self.alpha.copy_(c["alpha"][j])
        self.normal_n.copy_(c["normal_n"][j])
        self.in_contact.copy_(c["in_contact"][j])
        self._theta_mount.copy_(c["theta"][j])
        self._T_tcp.copy_(c["T_tcp"][j])
        self._wrench.copy_(c["wrench"][j])

    # ------------------------------------------------------------------------------------------ loops
    def _controller_cycle(self) -> None:
        """250 Hz: the compliance step on the commanded pose and the last cycle's mean wrench."""
        self.q_prev_cmd.copy_(self.q_cmd)
        self.q_cmd.copy_(self.ctrl.step(self.state, self.X_d, self.F_sens, self.F_d))

    def _camera(self, k_outer: int) -> None:
        """A frame now: its estimate goes into the ring at this outer tick's slot."""
        cfg = self.cfg
        if cfg.estimator == "cnn":
            frames = self.stream.render_loads(self._load_m())
            est = self.est.forward_frames(frames).to(torch.float64)
        else:
            counter = self.tick_t * 3 + _C_NOISE + torch.arange(3, device=self.device.torch)
            noise = _rng.normal_k(self.key[:, None], counter[None])
            est = self.shape_true + noise * torch.tensor(cfg.oracle_std, **self.tk)
        slot = k_outer % 10
        self._ring[slot].copy_(est)
        self._ring_has[slot] = True

    def _load_m(self) -> torch.Tensor:
        """The contact load as ``(B, 2)`` mount-frame force on the tip (N), for the renders."""
        th = self._theta_mount
        F = self.alpha * self.EI / (self.L_mm * 1e-3) ** 2
        beta = th - math.atan(self.cfg.friction)
        return torch.stack([-F * torch.sin(beta), F * torch.cos(beta)], -1)

    def _outer_tick(self, k_outer: int) -> None:
        """100 Hz: Kalman (+ delayed updates), PT1, Eq 6.15, PI, Eq 6.16, the path."""
        cfg = self.cfg
        if cfg.estimator == "truth":
            z, mask, delay = self.shape_true, torch.ones_like(self.in_contact), torch.zeros_like(self.latency_ticks)
        else:
            # the estimate of the frame taken d ticks ago arrives now (d = round(latency) per world)
            d = self.latency_ticks.round().long().clamp(0, 9)
            slot = (k_outer - d) % 10
            idx = torch.arange(self.B, device=self.device.torch)
            z = self._ring[slot, idx]
            mask = self._ring_has[slot, idx]
            delay = d.to(torch.float64)
            self._ring_has[slot, idx] = self._ring_has[slot, idx] & ~mask
        est = self.kalman.step(z, mask, delay)
        self.shape_est.copy_(self.pt1.step(est))
        T_M = self.mount_pose(self._T_tcp)  # the measured pose (FK of the joints at the last plant tick)
        T_MK = knife_tip_transform(self.shape_est, self.L_mm)
        T_BK = T_M @ T_MK
        err = inclination_error(self.z_desired, T_BK[:, :3, 2], T_BK[:, :3, 0])
        u = torch.zeros_like(err) if (cfg.open_loop or self.holding) else self.pi.step(err)
        delta = u - self.u_prev
        self.u_prev.copy_(u)
        Xd_M = self.mount_pose(self.X_d)
        T_BK_cmd = Xd_M @ T_MK
        new_M = rotate_about_tip(T_BK_cmd, T_MK, delta)
        if not self.holding:
            new_M[:, :3, 3] -= cfg.path_speed_mm_s * 1e-3 * 0.01 * self.t
        Xd = new_M.clone()
        Xd[:, :3, :3] = new_M[:, :3, :3] @ self.R_tcp_M.T
        self.X_d.copy_(Xd)
        if self.log is not None:
            self._record(T_M, err)

    # ------------------------------------------------------------------------------------------ the clock
    def pattern(self) -> None:
        """100 ms of every loop for all worlds (100 plant ticks, 25 cycles, 10 outer ticks, 3 frames).

        Per 4 ms cycle: the events of its first tick, the compliance step, the plant's four ticks, then the events
        of the other three ticks, each seeing the plant state after the tick before it.
        """
        for _ in range(25):
            t0 = self.tick
            self._events(t0)
            self._controller_cycle()
            self._plant_cycle()
            for j in range(1, 4):
                self._apply_tick(j - 1)
                self._events(t0 + j)
            self._apply_tick(3)
            self.tick += 4
            self.tick_t += 4

    def _events(self, tick: int) -> None:
        j = tick % 100
        if j in (0, 33, 67):
            self._camera(tick // 10)
        if j % 10 == 0:
            self._outer_tick(tick // 10)

    # ------------------------------------------------------------------------------------------ logs and metrics
    LOG_KEYS = ("incl", "incl_est", "err_est", "tip_s", "tip_n", "normal_n", "rate", "in_contact")

    def start_log(self, outer_ticks: int) -> None:
        """Preallocate the 100 Hz log of ``outer_ticks`` rows (true/estimated inclination, tip, force, rate)."""
        self.log = {k: torch.zeros(outer_ticks, self.B, **self.tk) for k in self.LOG_KEYS}
        self.log_i.zero_()
        self._prev_angle = self._theta_mount.clone()

    def _record(self, T_M: torch.Tensor, err: torch.Tensor) -> None:
        i = self.log_i.clamp_max(self.log["incl"].shape[0] - 1)
        incl = self.true_inclination_deg()
        incl_est = torch.rad2deg(self._theta_mount) - self.shape_est[:, 2]
        L = self.L_mm * 1e-3
        xM, zM = T_M[:, :3, 0], T_M[:, :3, 2]
        sh = self.shape_true * torch.tensor([1e-3, 1e-3, 0.0], **self.tk)
        tip = T_M[:, :3, 3] + (L - sh[:, 0:1]) * xM + sh[:, 1:2] * zM
        d = tip - self.p0
        ang = self._theta_mount  # mount inclination (rad): its rate is the flange's about the axis
        rate = (ang - self._prev_angle) / 0.01
        self._prev_angle.copy_(ang)
        for k, v in (
            ("incl", incl),
            ("incl_est", incl_est),
            ("err_est", torch.rad2deg(err)),
            ("tip_s", d @ self.t),
            ("tip_n", d @ self.n),
            ("normal_n", self.normal_n),
            ("rate", rate),
            ("in_contact", self.in_contact.double()),
        ):
            self.log[k].index_copy_(0, i[None], v[None])
        self.log_i += 1
        bad = (
            ~torch.isfinite(incl)
            | self.state.fault
            | (self.normal_n > 60.0)
            | ((incl - self.cfg.inclination_deg).abs() > 25)
        )
        self.unstable |= bad

    def run(self, duration_s: float | None = None, progress: Any = None) -> dict[str, Any]:
        """Run ``duration_s`` (default the config's) from the current state, logging at 100 Hz.

        Returns ``{"per_world": {metric: (B,)}, "summary": {metric: {mean, p5, p95}}, "log": {key: (T, B)},
        "contact_losses": (B,), "unstable": (B,), "step_s": (B,)}`` (tensors on the device).
        """
        n_pat = max(1, round((duration_s or self.cfg.duration_s) / 0.1))
        self.start_log(10 * n_pat)
        it = range(n_pat) if progress is None else progress(range(n_pat))
        for _ in it:
            self.step_pattern()
        pw = episode_metrics(self.log, self.cfg, self.step_s)
        pw["contact_losses"] = self.losses.double()
        pw["unstable"] = (self.unstable | (self.overloads > 0)).double()
        return {"per_world": pw, "summary": summarize(pw), "log": self.log, "step_s": self.step_s}

    def capture(self) -> bool:
        """Capture one 100 ms :meth:`pattern` of all worlds in a CUDA graph (CUDA only); returns whether it did.

        Every state the pattern carries over lives in preallocated tensors written in place (the controller's
        rebound state tensors are copied back into theirs), so :meth:`reset` between replays stays valid. The
        warm-up pattern advances the worlds: call :meth:`reset` afterwards for a clean start.
        """
        if not self.device.is_cuda:
            return False
        from cfw_learn import warp_module

        wp = warp_module()
        dev = self.device.torch
        persist = {n: getattr(self.state, n) for n in _STATE_FIELDS}

        def body():
            self.pattern()
            for n, buf in persist.items():
                new = getattr(self.state, n)
                if new is not buf:
                    buf.copy_(new)
                    setattr(self.state, n, buf)

        side = torch.cuda.Stream(dev)
        side.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.stream(side), wp.ScopedStream(wp.stream_from_torch(side)):
            body()
        torch.cuda.current_stream(dev).wait_stream(side)
        if self.stream is not None:
            self.stream.use_graph = False
        g = torch.cuda.CUDAGraph()
        if self.stream is not None and hasattr(g, "register_generator_state"):
            g.register_generator_state(self.stream.gen)
        tick = self.tick
        try:
            with torch.cuda.graph(g), wp.ScopedStream(wp.stream_from_torch(dev), sync_enter=False):
                body()
        except RuntimeError as e:  # pragma: no cover - depends on the CUDA stack
            log.warning("plaster: CUDA graph capture failed (%s): stepping eagerly", e)
            return False
        finally:
            self.tick = tick
        self._graph = g
        self.reset()
        return True

    def step_pattern(self) -> None:
        """One 100 ms pattern: replayed from the CUDA graph when :meth:`capture` made one, else eagerly."""
        if getattr(self, "_graph", None) is not None:
            self._graph.replay()
            self.tick += 100
        else:
            self.pattern()

    def true_inclination_deg(self) -> torch.Tensor:
        """The tip's true angle to the surface (deg) ``(B,)``: mount inclination minus the tip angle."""
        return torch.rad2deg(self._theta_mount) - self.shape_true[:, 2]

    @property
    def _s_tip0(self) -> float:
        return float((self.L_mm * 1e-3 * math.cos(self.theta0)) + ((self.O0 - self.p0) @ self.t))


def _band_last_exit(err: torch.Tensor, band: float) -> torch.Tensor:
    """Index after the last sample outside ``±band`` along dim 0 (0 if always inside) ``(B,)``."""
    out = err.abs() > band
    idx = torch.arange(1, err.shape[0] + 1, device=err.device)[:, None].expand_as(out)
    return torch.where(out, idx, torch.zeros_like(idx)).amax(0)


def episode_metrics(log: dict[str, torch.Tensor], cfg: PlasterConfig, step_s: torch.Tensor, band: float = 1.0) -> dict:
    """Per-world metrics ``(B,)`` of a logged run (100 Hz rows from ``t = 0``).

    * ``overshoot_pct`` — the start response (before the step): ``max(α − α_ref) / initial error`` (NaN without
      a start error);
    * ``settling_s`` — last exit from ``α_ref ± band`` before the step;
    * ``rms_err_deg`` — RMS of ``α − α_ref`` on the flat segments: from 2 s to 0.2 s before the step, and from 2 s
      after it to the end;
    * ``peak_err_deg`` — largest ``|α − α_ref|`` from 0.2 s before to 2 s after the step; ``recovery_s`` — time
      from the step to the last exit from the band within 4 s after it;
    * ``est_rms_deg`` — RMS of the estimated minus the true inclination (flat segments);
    * ``shaky_rad_s`` — RMS of the mount's angular rate about the inclination axis above 5 Hz;
    * ``normal_n`` — mean normal force on the flat segments.
    """
    incl = log["incl"]
    n, B = incl.shape
    dt = 0.01
    t = torch.arange(n, device=incl.device, dtype=incl.dtype)[:, None] * dt
    ref = cfg.inclination_deg
    e = incl - ref
    before = t < (step_s[None] - 0.2)
    flat = ((t >= 2.0) & before) | (t >= step_s[None] + 2.0)
    around = (t >= step_s[None] - 0.2) & (t <= step_s[None] + 2.0)
    after = (t >= step_s[None]) & (t <= step_s[None] + 4.0)
    over = torch.where(before, e, torch.full_like(e, -1e9)).amax(0).clamp_min(0.0) / max(cfg.initial_error_deg, 1e-9)
    over = over * 100.0 if cfg.initial_error_deg > 0 else torch.full_like(over, math.nan)  # no start error: none
    settle = _band_last_exit(torch.where(before, e, torch.zeros_like(e)), band).double() * dt
    nf = flat.sum(0).clamp_min(1)
    rms = torch.sqrt((torch.where(flat, e, 0.0) ** 2).sum(0) / nf)
    peak = torch.where(around, e.abs(), torch.zeros_like(e)).amax(0)
    rec_i = _band_last_exit(torch.where(after, e, torch.zeros_like(e)), band).double() * dt
    recovery = (rec_i - step_s).clamp_min(0.0)
    est = log["incl_est"] - incl
    est_rms = torch.sqrt((torch.where(flat, est, 0.0) ** 2).sum(0) / nf)
    spec = torch.fft.rfft(log["rate"][1:], dim=0)
    f = torch.fft.rfftfreq(n - 1, d=dt, device=incl.device)
    spec[f < 5.0] = 0
    shaky = torch.fft.irfft(spec, n=n - 1, dim=0).pow(2).mean(0).sqrt()
    force = (torch.where(flat, log["normal_n"], 0.0)).sum(0) / nf
    return {"overshoot_pct": over, "settling_s": settle, "rms_err_deg": rms, "peak_err_deg": peak,
            "recovery_s": recovery, "est_rms_deg": est_rms, "shaky_rad_s": shaky, "normal_n": force}  # fmt: skip


def summarize(per_world: dict[str, torch.Tensor]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "p5", "p95"}}`` over the worlds (host floats)."""
    out = {}
    for k, v in per_world.items():
        x = v.double().cpu()
        out[k] = {"mean": float(x.mean()), "p5": float(torch.quantile(x, 0.05)), "p95": float(torch.quantile(x, 0.95))}
    return out
