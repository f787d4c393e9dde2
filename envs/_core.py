"""The batched simulation behind every env: controller + plant + sensor + task + reward, on one device.

:class:`ContactBatch` holds ``B`` worlds as torch tensors with the world index first and never loops over
worlds in Python. One :meth:`ContactBatch.step` is one 4 ms RSI cycle for all worlds:

1. the action sets the normal-axis impedance (:mod:`envs._params`; latched at the first step of an
   episode in ``fixed`` mode);
2. the one :class:`~controllers.ComplianceController` steps with the desired pose on the path, the
   measured wrench and the desired force, and returns ``q_cmd``;
3. the plant advances one cycle with the previous command (RSI transport delay) and returns the true
   force at each sensor sample; the sensor adds noise and the optional 90 Hz low-pass;
4. reward, termination (force or velocity beyond limits, controller fault) and truncation (time limit),
   plus per-episode metrics for tuning (peak force, settling, steady-state error, contact losses).

Every random draw comes from the counter-based stream of the world (:mod:`envs._rng`).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import torch

from cfw_learn import Device, load_kr10, mv, resolve_device
from controllers import Q_TOOL_DOWN, ButterworthLowpass, ComplianceController, ComplianceGains

from . import _rng
from ._config import ContactEnvConfig
from ._params import ImpedanceSpace, apply_gains

__all__ = ["OBS_NAMES", "ContactBatch"]

log = logging.getLogger(__name__)

OBS_NAMES = (
    "force",
    "force_error",
    "force_ref",
    "normal_velocity",
    "path_error",
    "time",
    "log_env_stiffness",
) + tuple(f"param_{n}" for n in ("stiffness", "damping_ratio", "mass", "kp", "kd"))
"""Observation entries (all scaled to O(1); see docs/ENVS.md)."""

_C_KE, _C_FT, _C_PROFILE, _C_NOISE = 1, 2, 3, 1 << 20  # RNG counter offsets per episode
_OBS_CLIP = 10.0
_OBS_LOG_KE = (3.0, 7.0)  # log10 K_e observed as 2 (log10 K_e - 3) / 4 - 1: 1e3 -> -1, 1e5 -> 0, 1e7 -> +1 N/m
_SETTLE_BAND = 0.02


class ContactBatch:
    """``B`` worlds of the contact task (see the module docstring).

    Args:
        config: Env config (validated here).
        num_envs: Number of worlds ``B``.
        device: ``auto|cpu|cuda[:N]`` or a resolved device.
    """

    def __init__(self, config: ContactEnvConfig, num_envs: int, device: str | Device | None = "cpu"):
        config.validate()
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r}: expected an integer >= 1")
        self.cfg = cfg = config
        self.B = B = num_envs
        self.device = resolve_device(device)
        dev, dt = self.device.torch, torch.float64
        self.tk = tk = {"dtype": dt, "device": dev}
        self.space = ImpedanceSpace(cfg.bounds, dev, dt)
        # The env writes the gains every step (the action and the lateral impedance), and owns the step: the
        # controller runs capturable (checks on the device, no host synchronization).
        gains = ComplianceGains(inertia=(cfg.lateral.inertia,) * 3)
        ccfg = dataclasses.replace(cfg.controller, gains=gains, capturable=True)
        self.ctrl = ComplianceController(load_kr10(cfg.tool), ccfg, n_envs=B, device=self.device, dtype=dt)
        self.q0 = torch.tensor(Q_TOOL_DOWN, **tk)
        self.state = self.ctrl.reset(self.q0)
        self.T0 = self.state.T_base_tcp[0].clone()
        self.normal = self.T0[:3, 2].clone()  # into the surface
        self.tangent = self.T0[:3, 0].clone()  # path direction
        self.p0 = self.T0[:3, 3].clone()
        if cfg.plant == "analytic":
            from ._analytic_plant import AnalyticPlant

            self.plant = AnalyticPlant(cfg, B, dev, dt)
        else:
            from ._mujoco_plant import MujocoPlant

            self.plant = MujocoPlant(cfg, B, self.device, self.ctrl.model, self.q0)
        self.C = self.plant.channels
        self.n_sub = cfg.substeps
        self.filter = ButterworthLowpass(cfg.sensor.cutoff, cfg.sensor.rate, cfg.sensor.order)
        self.filter.reset(shape=(B, self.C))
        self.filter.state = torch.zeros((B, self.C, self.filter.n_sections, 2), **tk)
        self.F_samples = torch.zeros(B, self.n_sub, self.C, **tk)
        z = lambda: torch.zeros(B, **tk)  # noqa: E731
        zi = lambda: torch.zeros(B, dtype=torch.int64, device=dev)  # noqa: E731
        zb = lambda: torch.zeros(B, dtype=torch.bool, device=dev)  # noqa: E731
        self.seed_t, self.episode, self.t, self.key = zi(), zi(), zi(), zi()
        self._noise_idx = torch.arange(self.n_sub * self.C, device=dev).reshape(1, self.n_sub, self.C)
        self.env_stiffness, self.F_target, self.profile = z(), z(), zi()
        self.log_params = torch.zeros(B, self.space.dim, **tk)
        sched = torch.tensor(cfg.schedule, **tk).reshape(-1, 1 + self.space.dim)
        self._sched_logk, self._sched_action = sched[:, 0], self.space.to_action(sched[:, 1:])
        self.base_action = torch.zeros(B, self.space.dim, **tk)  # residual mode: the schedule at K_e
        self.latched = zb()
        self.F_meas = torch.zeros(B, self.C, **tk)
        self.F_true, self.F_prev, self.v_n, self.path_err = z(), z(), z(), z()
        self.contact_seen, self.ended, self.half_seen = zb(), zb(), zb()
        self.peak, self.ss_sum, self.ret = z(), z(), z()
        self.dev_mid, self.dev_end, self.f_min, self.f_dip = z(), z(), z(), z()
        self.last_out, self.ss_n, self.losses, self.invalid = zi(), zi(), zi(), zi()
        self.last_out_tight = zi()
        self.unstable = zb()
        self.X_d = self.T0.expand(B, 4, 4).clone()
        self.F_sens = torch.zeros(B, 6, **tk)
        self.F_d = torch.zeros(B, 6, **tk)
        self.materials = None
        if cfg.environment.changes:  # material changes within the episode (analytic plant)
            from ._materials import MaterialChanges

            self.materials = MaterialChanges(self)
        self.pinned_stiffness: torch.Tensor | None = None
        self.pinned_params: torch.Tensor | None = None
        self._graph = None
        self._capturing = False
        self._gains_dirty = True
        self._ss_start = int(math.floor(0.8 * cfg.max_steps))
        self._mid = (int(0.4 * cfg.max_steps), int(0.6 * cfg.max_steps))
        self.seed(torch.arange(B, device=dev))

    # -- seeding / pinning ----------------------------------------------------------------------------
    def seed(self, seeds, mask: torch.Tensor | None = None) -> None:
        """Set the RNG seed of every world ``(B,)``, or of the worlds in ``mask``; their next reset starts episode 0."""
        s = torch.as_tensor(seeds, dtype=torch.int64, device=self.device.torch).reshape(-1)
        if s.numel() != self.B:
            raise ValueError(f"seeds has {s.numel()} entries: expected one per world ({self.B})")
        if mask is None:
            self.seed_t.copy_(s)
            self.episode.fill_(-1)
        else:
            self.seed_t.copy_(torch.where(mask, s, self.seed_t))
            self.episode.masked_fill_(mask, -1)

    def pin(self, env_stiffness=None, log_params=None) -> None:
        """Fix per-world environment stiffness ``(B,)`` (N/m) and/or parameters ``(B, 5)`` (log10) for tuning.

        Pinned parameters replace the actions; ``None`` leaves a pin unchanged. Takes effect at the next reset
        (stiffness) or step (parameters).

        Raises:
            ValueError: wrong shapes, non-finite or non-positive stiffness, parameters outside the bounds.
        """
        if env_stiffness is not None:
            k = torch.as_tensor(env_stiffness, **self.tk).reshape(-1)
            if k.numel() != self.B or not bool((torch.isfinite(k) & (k > 0)).all()):
                raise ValueError(f"env_stiffness must be {self.B} finite stiffnesses > 0 N/m, got {k.tolist()}")
            self.pinned_stiffness = k
        if log_params is not None:
            self.pinned_params = self.space.check_log(log_params, "log_params")
            self._gains_dirty = True
            if self.pinned_params.shape[0] != self.B:
                raise ValueError(f"log_params has {self.pinned_params.shape[0]} rows: expected {self.B}")

    # -- reset ----------------------------------------------------------------------------------------
    def reset(
        self,
        mask: torch.Tensor | None = None,
        env_stiffness: torch.Tensor | None = None,
        target_force: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Start a new episode in the worlds of ``mask`` (all by default); returns the observation ``(B, obs)``.

        ``env_stiffness`` (N/m) / ``target_force`` (N), ``(B,)`` each, replace this episode's draws (and a pin)
        in the worlds of ``mask`` (``reset(options=...)`` of the envs, which validate them); the other draws of
        the world's stream are unchanged.
        """
        cfg, B = self.cfg, self.B
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=self.device.torch)
        self.episode += mask.long()
        self.key.copy_(torch.where(mask, _rng.episode_key(self.seed_t, self.episode), self.key))
        u = _rng.uniform_k(self.key, _C_KE)
        if env_stiffness is not None:
            self.env_stiffness.copy_(torch.where(mask, env_stiffness.to(**self.tk), self.env_stiffness))
            ids = torch.nonzero(mask)[:, 0]
            self.plant.configure(self.env_stiffness[ids], ids)
        elif self.pinned_stiffness is None:
            n = self.plant.levels.numel()
            idx = (u * n).long().clamp_max(n - 1)
            self.plant.configure_levels(idx, mask)
            self.env_stiffness.copy_(torch.where(mask, self.plant.levels[idx], self.env_stiffness))
        else:
            self.env_stiffness.copy_(torch.where(mask, self.pinned_stiffness, self.env_stiffness))
            ids = torch.nonzero(mask)[:, 0]
            self.plant.configure(self.env_stiffness[ids], ids)
        if self.materials is not None:
            self.materials.draw(self.key, mask, self.plant.levels.numel())
        if cfg.action_mode == "residual":
            self.update_schedule(mask)
        flo, fhi = cfg.target_force
        F_t = flo + (fhi - flo) * _rng.uniform_k(self.key, _C_FT)
        if target_force is not None:
            F_t = target_force.to(**self.tk)
        self.F_target.copy_(torch.where(mask, F_t, self.F_target))
        if cfg.profile == "random":
            prof = (_rng.uniform_k(self.key, _C_PROFILE) * 3).long().clamp_max(2)
        else:
            prof = torch.full_like(self.profile, ("step", "ramp", "sine").index(cfg.profile))
        self.profile.copy_(torch.where(mask, prof, self.profile))
        self.plant.reset(mask)
        self._reset_controller(mask)
        self.filter.state.masked_fill_(mask[:, None, None, None], 0.0)
        m = mask
        for t in (self.F_meas,):
            t.masked_fill_(m[:, None], 0.0)
        for t in (
            self.F_true,
            self.F_prev,
            self.v_n,
            self.path_err,
            self.peak,
            self.ss_sum,
            self.ret,
            self.dev_mid,
            self.dev_end,
        ):
            t.masked_fill_(m, 0.0)
        for t in (self.t, self.last_out, self.last_out_tight, self.ss_n, self.losses, self.invalid):
            t.masked_fill_(m, 0)
        self.f_min.masked_fill_(m, math.inf)
        self.f_dip.masked_fill_(m, math.inf)
        for t in (self.latched, self.contact_seen, self.ended, self.unstable, self.half_seen):
            t.masked_fill_(m, False)
        self.log_params.copy_(torch.where(m[:, None], 0.5 * (self.space.lo + self.space.hi), self.log_params))
        return self.observation()

    def update_schedule(self, mask: torch.Tensor) -> None:
        """``residual`` mode: the worlds of ``mask`` take the schedule's row nearest their ``log10 K_e``."""
        near = (torch.log10(self.env_stiffness)[:, None] - self._sched_logk).abs().argmin(-1)
        self.base_action.copy_(torch.where(mask[:, None], self._sched_action[near], self.base_action))

    def _reset_controller(self, mask: torch.Tensor) -> None:
        """Masked restart of the controller state at ``q0`` at rest (in place, no host sync)."""
        self.ctrl.reset(self.q0, state=self.state, mask=mask)

    # -- task -----------------------------------------------------------------------------------------
    def force_reference(self, t: torch.Tensor) -> torch.Tensor:
        """``F_d (B,)`` at times ``t (B,)`` (s) for each world's profile and target."""
        cfg = self.cfg
        F = self.F_target
        ramp = F * torch.clamp(t / cfg.ramp_time, max=1.0)
        sine = F * (1.0 + cfg.sine_amplitude * torch.sin((2.0 * math.pi * cfg.sine_frequency) * t))
        return torch.where(self.profile == 0, F, torch.where(self.profile == 1, ramp, sine))

    def _action(self, action) -> torch.Tensor:
        a = torch.as_tensor(action, device=self.device.torch).to(torch.float64)
        if a.shape != (self.B, self.space.dim):
            raise ValueError(f"action has shape {tuple(a.shape)}: expected ({self.B}, {self.space.dim})")
        finite = torch.isfinite(a)
        if self.cfg.invalid_action == "raise":
            if not bool(finite.all()):
                i = int(torch.nonzero(~finite.all(-1))[0])
                raise ValueError(f"action[{i}] = {a[i].tolist()}: expected finite values in [-1, 1]")
        else:
            self.invalid += (~finite).any(-1).long()
            a = torch.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0)
        return a.clamp(-1.0, 1.0)

    # -- step -----------------------------------------------------------------------------------------
    def step(self, action) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One control cycle; returns ``(obs (B, obs), reward (B,), terminated (B,), truncated (B,))``.

        Args:
            action: ``(B, 5)`` in ``[-1, 1]`` (clipped); see ``invalid_action`` for NaN/inf.
        """
        return self._advance(self._to_log(self._action(action)))

    def _to_log(self, a: torch.Tensor) -> torch.Tensor:
        """``log10`` parameters of clipped actions ``(B, 5)`` (the residual mode adds them to the schedule)."""
        if self.cfg.action_mode == "residual":
            a = (self.base_action + self.cfg.residual_scale * a).clamp(-1.0, 1.0)
        return self.space.to_log(a)

    def _advance(self, logp: torch.Tensor):
        cfg, s = self.cfg, self.state
        if self.pinned_params is not None:
            logp = self.pinned_params
        if cfg.action_mode == "fixed":
            logp = torch.where(self.latched[:, None], self.log_params, logp)
        self.log_params.copy_(logp)
        # Fixed parameters are written once per episode (the first step after a reset); variable every step.
        if self._capturing or cfg.action_mode != "fixed" or self._gains_dirty or not bool(self.latched.all()):
            apply_gains(self.ctrl, self.space.physical(logp), cfg.lateral)
            self._gains_dirty = False
        self.latched.fill_(True)
        tk = self.t.to(torch.float64) * cfg.cycle
        F_d = self.force_reference(tk)
        self.X_d[:, :3, 3] = self.p0 + self.tangent * (cfg.path_speed * tk)[:, None]
        self.F_d[:, 2] = F_d
        self._sensor_wrench()
        self.ctrl.step(s, self.X_d, self.F_sens, self.F_d)
        # The plant runs the previous command: T_base_tcp is the pose at the start of this step.
        p = s.T_base_tcp[:, :3, 3]
        d = p - self.X_d[:, :3, 3]
        dn = mv(d, self.normal)
        self.path_err.copy_((d - dn[:, None] * self.normal).norm(dim=-1))
        self.v_n.copy_(mv(s.twist[:, :3], self.normal))
        x_cmd = mv(p - self.p0, self.normal)
        if self.materials is not None:
            self.materials.apply(self)
        self.plant.step(x_cmd, self.F_samples, s)
        self._sense()
        return self._score(F_d)

    def _sensor_wrench(self) -> None:
        if self.C == 1:
            self.F_sens[:, 2] = -self.F_meas[:, 0]
        else:
            self.F_sens.copy_(self.F_meas)

    def _sense(self) -> None:
        cfg = self.cfg
        sd = cfg.sensor.noise_std
        x = self.F_samples
        if sd > 0:
            counter = (self.t * (self.n_sub * self.C) + _C_NOISE)[:, None, None] + self._noise_idx
            x = x + sd * _rng.normal_k(self.key[:, None, None], counter)
        y = x[:, -1]
        if cfg.sensor.lowpass:
            for j in range(self.n_sub):
                y = self.filter.step(x[:, j])
        self.F_meas.copy_(y)

    def _score(self, F_d: torch.Tensor):
        cfg, rw, s = self.cfg, self.cfg.reward, self.state
        F = self.plant.normal_force(self.F_samples)  # (B, n_sub) true contact force along the normal
        Fc = F[:, -1]
        scale = float(cfg.target_force[1])
        err = (Fc - F_d).abs() / scale
        over = (Fc - F_d).clamp_min(0.0) / scale
        osc = (Fc - self.F_true).abs() / scale
        self.F_prev.copy_(self.F_true)
        self.F_true.copy_(Fc)
        self.contact_seen |= Fc > 0.1 * self.F_target
        F_lo = F.amin(1)
        lost = self.contact_seen & (F_lo <= 0.0)
        self.f_min.copy_(torch.where(self.contact_seen, torch.minimum(self.f_min, F_lo), self.f_min))
        # impact dip: the smallest sample after the force first reached half the target (that sample included)
        half = F > (0.5 * self.F_target)[:, None]
        after = self.half_seen[:, None] | (torch.cumsum(half.to(torch.int32), 1) > 0)
        self.f_dip.copy_(torch.minimum(self.f_dip, torch.where(after, F, math.inf).amin(1)))
        self.half_seen |= half.any(1)
        unstable = (
            (F.amax(1) > rw.force_limit)
            | (self.v_n.abs() > rw.velocity_limit)
            | s.fault
            | ~torch.isfinite(Fc)
            | ~torch.isfinite(self.F_meas).all(-1)
        )
        reward = -(
            rw.force_error * err
            + rw.overshoot * over
            + rw.oscillation * osc
            + rw.contact_loss * lost.double()
            + rw.path_error * 100.0 * self.path_err
        )
        # Ending on instability costs the one-off penalty plus a full force error for every remaining cycle,
        # so that failing early never pays better than a poor but stable episode.
        remaining = (cfg.max_steps - self.t - 1).clamp_min(0).double()
        penalty = -(rw.termination + rw.force_error * remaining)
        reward = torch.where(unstable, penalty, torch.nan_to_num(reward, nan=0.0, posinf=0.0, neginf=0.0))
        # episode metrics (against the final target of the profile)
        self.peak.copy_(torch.maximum(self.peak, torch.nan_to_num(F.amax(1), nan=math.inf)))
        outside = (F - self.F_target[:, None]).abs() > _SETTLE_BAND * self.F_target[:, None]
        self.last_out.copy_(torch.where(outside.any(1), self.t + 1, self.last_out))
        tight = (F - self.F_target[:, None]).abs() > (0.75 * _SETTLE_BAND) * self.F_target[:, None]
        self.last_out_tight.copy_(torch.where(tight.any(1), self.t + 1, self.last_out_tight))
        dev = torch.nan_to_num((F - self.F_target[:, None]).abs().amax(1), nan=math.inf)
        in_mid = (self.t >= self._mid[0]) & (self.t < self._mid[1])
        in_ss = self.t >= self._ss_start
        self.dev_mid.copy_(torch.where(in_mid, torch.maximum(self.dev_mid, dev), self.dev_mid))
        self.dev_end.copy_(torch.where(in_ss, torch.maximum(self.dev_end, dev), self.dev_end))
        self.ss_sum += torch.where(in_ss, torch.nan_to_num(Fc), 0.0)
        self.ss_n += in_ss.long()
        self.losses += lost.long()
        self.unstable |= unstable
        self.ret += reward
        self.t += 1
        terminated = unstable
        truncated = (self.t >= cfg.max_steps) & ~terminated
        self.ended.copy_(terminated | truncated)
        return self.observation(), reward, terminated, truncated

    # -- CUDA graph -----------------------------------------------------------------------------------
    def capture(self) -> bool:
        """Capture one :meth:`step` of all worlds (``invalid_action="clip"`` semantics) in a CUDA graph.

        Afterwards :meth:`step_graph` replays it: one graph launch per cycle instead of ~300 kernel launches
        (controller, Warp FK/FD kernels, plant, sensor, reward). Analytic plant on CUDA only; the two warm-up
        steps advance the worlds (reset afterwards for clean episodes). Returns whether a graph is in use.
        """
        if not self.device.is_cuda or self.cfg.plant != "analytic":
            return False
        from cfw_learn import warp_module

        wp = warp_module()
        self._g_action = torch.zeros(self.B, self.space.dim, **self.tk)

        def body():  # the controller, the plant and the filter write their state in place: nothing to copy back
            a = torch.nan_to_num(self._g_action, nan=0.0, posinf=1.0, neginf=-1.0).clamp(-1.0, 1.0)
            return self._advance(self._to_log(a))

        self._capturing = True  # inside the graph the gains are written every step (no host decisions)
        side = torch.cuda.Stream(self.device.torch)
        side.wait_stream(torch.cuda.current_stream(self.device.torch))
        with torch.cuda.stream(side), wp.ScopedStream(wp.stream_from_torch(side)):
            for _ in range(2):
                body()
        torch.cuda.current_stream(self.device.torch).wait_stream(side)
        g = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(g):
                # sync_enter=False: joining Warp's previous (uncaptured) stream from inside a capture is CUDA error 905
                with wp.ScopedStream(wp.stream_from_torch(self.device.torch), sync_enter=False):
                    self._g_out = body()
        except RuntimeError as e:  # pragma: no cover - depends on the CUDA stack
            log.warning("CUDA graph capture failed (%s): stepping eagerly", e)
            return False
        self._graph = g
        return True

    def step_graph(self, action: torch.Tensor):
        """Replay the captured step with ``action (B, 5)``; same returns as :meth:`step` (static tensors)."""
        if self._graph is None:
            return self.step(action)
        self._g_action.copy_(action)
        self._graph.replay()
        return self._g_out

    # -- observation / metrics --------------------------------------------------------------------------
    def observation(self) -> torch.Tensor:
        """Observation ``(B, 12)`` float32 (see :data:`OBS_NAMES`), clipped to ``±10``."""
        cfg = self.cfg
        scale = float(cfg.target_force[1])
        tk = self.t.to(torch.float64) * cfg.cycle
        F_d = self.force_reference(tk)
        Fm = self.plant.normal_measurement(self.F_meas)
        if cfg.observe_stiffness:  # a fixed scale: the same value means the same stiffness in every config
            lo, hi = _OBS_LOG_KE
            ke = 2.0 * (torch.log10(self.env_stiffness) - lo) / (hi - lo) - 1.0
        else:
            ke = torch.zeros_like(Fm)
        cols = [
            Fm / scale,
            (F_d - Fm) / scale,
            F_d / scale,
            self.v_n / 0.1,
            self.path_err / 0.01,
            tk / cfg.episode_seconds,
            ke,
        ]
        obs = torch.cat([torch.stack(cols, -1), self.space.to_action(self.log_params)], -1)
        return torch.nan_to_num(obs, nan=0.0).clamp(-_OBS_CLIP, _OBS_CLIP).to(torch.float32)

    def metrics(self) -> dict[str, torch.Tensor]:
        """Per-world episode metrics so far ``(B,)`` each (step-response view against the target force).

        ``overshoot`` (fraction of the target), ``settling_time`` (s; last exit from ±2 % of the target, the
        episode length if never settled; ``settling_time_tight``: the same into ±1.5 %, a robustness margin
        for tuning), ``steady_state_error`` (N; mean over the last 20 % of the episode),
        ``contact_losses`` (cycles without contact after the first contact), ``unstable`` (terminated),
        ``growing`` (the deviation from the target over the last 20 % exceeds that over 40–60 % and 5 % of the
        target: an oscillation that has not decayed), ``min_force`` (smallest contact force after the first
        contact, N; ``inf`` before it), ``impact_dip`` (smallest contact force after the force first reached half
        the target, as a fraction of the target; ``inf`` before that: how far the force falls back after the
        impact), ``return``, ``steps``.
        """
        cfg = self.cfg
        ss = (self.ss_sum / self.ss_n.clamp_min(1)) - self.F_target
        never = self.last_out >= cfg.max_steps
        return {
            "overshoot": (self.peak - self.F_target).clamp_min(0.0) / self.F_target,
            "settling_time": torch.where(never, math.inf, self.last_out.double() * cfg.cycle),
            "settling_time_tight": torch.where(
                self.last_out_tight >= cfg.max_steps, math.inf, self.last_out_tight.double() * cfg.cycle
            ),
            "steady_state_error": torch.where(self.ss_n > 0, ss.abs(), math.inf),
            "contact_losses": self.losses,
            "unstable": self.unstable,
            "growing": (self.dev_end > self.dev_mid) & (self.dev_end > 0.05 * self.F_target),
            "min_force": self.f_min,
            "impact_dip": self.f_dip / self.F_target,
            "return": self.ret,
            "steps": self.t,
            "env_stiffness": self.env_stiffness,
        }
