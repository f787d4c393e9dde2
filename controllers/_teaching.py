"""Kinesthetic teaching mode, thesis §4.1 (Eq 4.1–4.2): hand-guiding a stiff industrial arm.

A mode of the one :class:`~controllers.ComplianceController`: per world it switches between the
*autonomous* gain set and a user-friendly *teaching* impedance (:func:`teaching_gains`: the autonomous
spring with a damper chosen by its damping ratio, the same tool inertia ``I_r``). The impedance "pushes the
robot to the desired position" (§4.1), and in teaching that desired pose is corrected every cycle from the
**actual** pose by the motion the sensed wrench produces in one cycle of friction-less motion
``F_sens = I_r Ẍ`` (Eq 4.1, per axis ``ΔX_i = ½ F_sens,i / I_r,i ΔT²``, in the tool frame, rotation part as
roll-pitch-yaw), ``T_base^desired = T_base^actual · ΔT(ΔX)`` (Eq 4.2 with the correction expressed in the
actual tool frame). So the spring does not pull the operator back: the tool moves like the free inertia
``I_r`` (with damping ``0``) or with the teaching damper, and stays where it is released; without the
correction the same impedance would spring back to the pose where teaching began. Eq 4.1 covers the
acceleration of a cycle, not the motion ``v ΔT`` the tool already has: the spring pulls that back, which acts as
a damper ``K ΔT / 2`` on top of the teaching one (2 N·s/m at 1000 N/m, 0.1 N·m·s/rad at 50 N·m/rad, 4 ms).
Force control is off, and the actual tool pose is recorded for programming by demonstration.

Switching is bumpless: the virtual joint state carries over, the PD derivative restarts, and on every
switch the current pose is latched as :attr:`TeachingMode.hold_pose` — give it as ``X_d`` after returning to
autonomous mode and the arm stays where the operator left it.
"""

from __future__ import annotations

import math

import torch

from cfw_learn import matrix_to_pose7, rpy_to_matrix

from ._compliance import ComplianceController, ComplianceGains, ComplianceState, rotate_wrench

__all__ = ["TeachingMode", "teaching_gains"]

MODES = ("auto", "teach")


def teaching_gains(autonomous: ComplianceGains, damping_ratio: float = 1.0) -> ComplianceGains:
    """The teaching impedance of §4.1: the autonomous stiffness, damping ``2 ζ sqrt(K I_r,i)`` per axis.

    Args:
        autonomous: The autonomous set (stiffness, ``I_r`` and PD are kept).
        damping_ratio: ``ζ`` of the teaching damper; ``0`` gives the friction-less motion of Eq 4.1 exactly.
    """
    if not (math.isfinite(damping_ratio) and damping_ratio >= 0):
        raise ValueError(f"damping_ratio must be finite and >= 0, got {damping_ratio!r}")
    return ComplianceGains.critically_damped(
        autonomous.stiffness, autonomous.mass, autonomous.inertia, damping_ratio, kp=autonomous.kp, kd=autonomous.kd
    )


class TeachingMode:
    """Autonomous/teaching switching of a :class:`~controllers.ComplianceController`, per world.

    Args:
        controller: The controller (its current ``config.gains`` is the default autonomous set).
        autonomous: Autonomous gain set; default ``controller.config.gains``.
        teaching: Teaching gain set; default :func:`teaching_gains` of the autonomous set.
        record: Record the actual tcp pose of teaching worlds every step.
    """

    def __init__(
        self,
        controller: ComplianceController,
        autonomous: ComplianceGains | None = None,
        teaching: ComplianceGains | None = None,
        record: bool = True,
    ):
        self.controller = controller
        self.autonomous = autonomous or controller.config.gains
        self.teaching = teaching or teaching_gains(self.autonomous)
        self.autonomous.validate()
        self.teaching.validate()
        c = controller
        self.teaching_mask = torch.zeros(c.n_envs, dtype=torch.bool, device=c.device.torch)
        self.hold_pose = torch.eye(4, dtype=c.dtype, device=c.device.torch).repeat(c.n_envs, 1, 1)
        self.record = record
        self._poses: list[torch.Tensor] = []
        self._masks: list[torch.Tensor] = []

    def set_mode(self, state: ComplianceState, mode: str, env_ids=None) -> torch.Tensor:
        """Switch worlds to ``"teach"`` or ``"auto"``; returns the latched pose ``(n, 4, 4)`` of those worlds.

        Raises:
            ValueError: unknown mode or world ids.
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        c = self.controller
        ids = c.env_ids(env_ids)
        c.set_gains(self.teaching if mode == "teach" else self.autonomous, ids)
        self.teaching_mask[ids] = mode == "teach"
        self.hold_pose[ids] = c.tcp_pose(state.q[ids])
        return self.hold_pose[ids].clone()

    def correction(self, T_actual: torch.Tensor, F_tool: torch.Tensor) -> torch.Tensor:
        """Eq 4.1–4.2: ``T_actual · ΔT`` with ``ΔX_i = ½ F_i / I_r,i ΔT²`` (tool frame) ``(B, 4, 4)``."""
        c = self.controller
        I_diag = torch.cat([c.mass[:, None].expand(-1, 3), torch.diagonal(c.inertia, dim1=-2, dim2=-1)], -1)
        dX = 0.5 * F_tool / I_diag * c.config.cycle**2
        dT = torch.zeros_like(T_actual)
        dT[:, :3, :3] = rpy_to_matrix(dX[:, 3:])
        dT[:, :3, 3] = dX[:, :3]
        dT[:, 3, 3] = 1.0
        return T_actual @ dT

    def step(self, state: ComplianceState, X_d, F_sens, F_d=None, q_meas=None) -> torch.Tensor:
        """One cycle: autonomous worlds track ``X_d``/``F_d``; teaching worlds follow the operator.

        Args:
            state: The controller state.
            X_d: Desired pose of autonomous worlds ``(B, 4, 4)``/``(4, 4)``.
            F_sens: Measured wrench on the tool ``(B, 6)``/``(6,)`` (``wrench_frame`` axes).
            F_d: Desired wrench of autonomous worlds; ignored (0) in teaching.
            q_meas: Measured joints ``(B, 6)`` for the actual pose; ``None`` uses the last command.

        Returns:
            ``q_cmd`` ``(B, 6)``.
        """
        c = self.controller
        X_d = c.batch(X_d, "X_d", (4, 4))
        F_sens = c.batch(F_sens, "F_sens", (6,))
        F_d = torch.zeros_like(F_sens) if F_d is None else c.batch(F_d, "F_d", (6,))
        inputs = {"F_sens": F_sens}
        q_act = state.q
        if q_meas is not None:
            q_act = c.batch(q_meas, "q_meas", (6,))
            inputs["q_meas"] = q_act
        bad = c.check_inputs(state, **inputs)
        q_act = torch.where(bad[:, None], state.q, q_act)
        T_act = c.tcp_pose(q_act.contiguous(), validate=False)
        F_tool = F_sens if c.config.wrench_frame == "tool" else rotate_wrench(T_act[:, :3, :3].mT, F_sens)
        F_tool = torch.where(bad[:, None], 0.0, F_tool)
        teach = self.teaching_mask
        X_eff = torch.where(teach[:, None, None], self.correction(T_act, F_tool), X_d)
        F_d_eff = torch.where(teach[:, None], 0.0, F_d)
        q_cmd = c.step(state, X_eff, F_sens, F_d_eff)
        self.hold_pose = torch.where(teach[:, None, None], T_act, self.hold_pose)
        if self.record:
            self._poses.append(matrix_to_pose7(T_act))
            self._masks.append(teach.clone())
        return q_cmd

    def recording(self, env: int) -> torch.Tensor:
        """Actual tcp poses ``[x y z qx qy qz qw]`` (Eq 4.9) recorded while world ``env`` was teaching ``(N, 7)``."""
        if not 0 <= env < self.controller.n_envs:
            raise ValueError(f"env must lie in [0, {self.controller.n_envs}), got {env}")
        if not self._poses:
            return torch.zeros(0, 7, dtype=self.controller.dtype, device=self.controller.device.torch)
        poses = torch.stack(self._poses)[:, env]
        return poses[torch.stack(self._masks)[:, env]]

    def clear_recording(self) -> None:
        """Drop all recorded poses."""
        self._poses.clear()
        self._masks.clear()
