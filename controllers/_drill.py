"""Position-constrained 1-DOF drill controller, thesis §3.2.4 (Fig 3.5, Eq 3.16–3.17).

A thin mode of the one :class:`~controllers.ComplianceController`: the same gains, net-wrench law, PD,
integrator, joint limits and input checks, restricted to the approach axis ``ẑ`` of the tool (the gains'
``z`` entries: ``K_r``, ``b_r``, ``k_p``, ``k_d`` and the mass ``m``). Per cycle:

1. the virtual depth ``d`` (offset from the start pose ``T_e0`` along its ``ẑ0``) follows the reference
   ``d_ref`` through ``m d̈ = k_p F_net + k_d ΔF_net/Δt``, ``F_net = K (d_ref − d) − b ḋ + F_sens·ẑ``;
2. the target ``T_t = T_e0 · Trans(d ẑ0)`` (Eq 3.16) and the pose error ``ΔE`` of the actual tcp pose
   ``T_e`` (Eq 3.13–3.15) give ``q_ref = q_e + J(q_e)⁻¹ ΔE`` (Eq 3.17, damped least squares near
   singularities), repeated from ``q_ref`` (``newton_steps``, default 2). ``ΔE`` is taken against the fixed
   line of ``T_e0``, so errors never accumulate and the tool moves only along its axis.

Power and force limiting (ISO/TS 15066, thesis §5.2): when ``‖f_sens‖`` exceeds ``abort_force`` the world
is aborted: its command is held from that cycle on (``state.aborted``) until :meth:`DrillController.reset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from cfw_learn import Config, Device, RobotModel, check, pose_error

from ._compliance import ComplianceConfig, ComplianceController, ComplianceGains, ComplianceState, rotate_wrench
from ._dls import damped_pinv

__all__ = ["DrillConfig", "DrillController", "DrillState"]


def _drill_gains() -> ComplianceGains:
    # Axial: 2000 N/m, 5 kg, critically damped; lateral entries are unused by the 1-DOF law.
    return ComplianceGains.critically_damped((2000.0, 2000.0, 2000.0, 50.0, 50.0, 50.0), mass=5.0)


@dataclass
class DrillConfig(Config):
    """The drill mode: the compliance config (its gains' ``z`` entries are the axial gains) + a force limit.

    Attributes:
        compliance: Structure and numerics; ``gains_frame`` must be ``"tool"`` (the drill axis is tool z).
        abort_force: Abort threshold on the magnitude of the measured force ``‖f_sens‖`` (N).
        newton_steps: Steps of Eq 3.17 per cycle. One (the thesis's) leaves the second-order error of a
            linearization, tens of nm per mm of feed; the second step, from the first one's estimate, puts the
            command on the line to rounding (away from singularities, where the damping of ``J⁺`` holds it off).
    """

    compliance: ComplianceConfig = field(default_factory=lambda: ComplianceConfig(gains=_drill_gains()))
    abort_force: float = 50.0
    newton_steps: int = 2

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field and value."""
        super().validate()
        check(
            self.compliance.gains_frame == "tool",
            "DrillConfig.compliance.gains_frame",
            self.compliance.gains_frame,
            "'tool'",
        )
        ok = isinstance(self.abort_force, int | float) and math.isfinite(self.abort_force) and self.abort_force > 0
        check(ok, "DrillConfig.abort_force", self.abort_force, "a finite force > 0 N")
        ok = isinstance(self.newton_steps, int) and not isinstance(self.newton_steps, bool) and self.newton_steps >= 1
        check(ok, "DrillConfig.newton_steps", self.newton_steps, "an integer >= 1")


@dataclass
class DrillState:
    """Per-world drill state (world index first).

    Attributes:
        compliance: The underlying controller state (``q`` = last command, PD memory, fault flags).
        T_e0: Start pose ``T_base_tcp`` that defines the drilling line ``(B, 4, 4)``.
        d: Virtual depth along ``ẑ0`` (m) ``(B,)``.
        d_dot: Its rate (m/s) ``(B,)``.
        f_axis: Measured axial force on the tool ``F_sens·ẑ`` of the last step (N) ``(B,)``.
        aborted: Worlds stopped by the force limit ``(B,)``.
    """

    compliance: ComplianceState
    T_e0: torch.Tensor
    d: torch.Tensor
    d_dot: torch.Tensor
    f_axis: torch.Tensor
    aborted: torch.Tensor


class DrillController:
    """1-DOF drill controller over ``n_envs`` worlds (see the module docstring).

    Args:
        model: The arm with its drill tool (``load_kr10("drill")``).
        config: :class:`DrillConfig`.
        n_envs: Number of worlds.
        device: ``auto|cpu|cuda[:N]`` or a resolved device.
        dtype: ``torch.float64`` (default) or ``torch.float32``.

    Attributes:
        controller: The one :class:`~controllers.ComplianceController` whose law this mode runs; change the
            axial gains with ``controller.set_gains``.
    """

    def __init__(
        self,
        model: RobotModel | None = None,
        config: DrillConfig | None = None,
        n_envs: int = 1,
        device: str | Device | None = "cpu",
        dtype: torch.dtype = torch.float64,
    ):
        self.config = config or DrillConfig()
        self.config.validate()
        self.controller = ComplianceController(model, self.config.compliance, n_envs, device, dtype)
        self.n_envs = n_envs

    def reset(self, q0, env_ids=None, state: DrillState | None = None) -> DrillState:
        """Start (or restart some worlds) at ``q0``; the tcp pose there becomes the drilling line ``T_e0``."""
        c = self.controller
        cs = c.reset(q0, env_ids, None if state is None else state.compliance)
        ids = c.env_ids(env_ids)
        if state is None:
            B, tk = self.n_envs, {"dtype": c.dtype, "device": c.device.torch}
            z = torch.zeros(B, **tk)
            state = DrillState(
                cs, cs.T_base_tcp.clone(), z.clone(), z.clone(), z.clone(), torch.zeros_like(z, dtype=torch.bool)
            )
        state.T_e0[ids] = cs.T_base_tcp[ids]
        for t in (state.d, state.d_dot, state.f_axis):
            t[ids] = 0.0
        state.aborted[ids] = False
        return state

    def step(self, state: DrillState, d_ref, F_sens, q_meas=None) -> torch.Tensor:
        """One cycle: returns ``q_cmd`` ``(B, 6)``.

        Args:
            state: From :meth:`reset`.
            d_ref: Depth reference along the start pose's approach axis ``(B,)`` or scalar (m).
            F_sens: Measured wrench on the tool at the tcp ``(B, 6)``/``(6,)`` (``wrench_frame`` axes).
            q_meas: Measured joint positions ``q_e`` ``(B, 6)``; ``None`` uses the last command (kinematic).

        Raises:
            ValueError: bad shapes; non-finite inputs in ``on_bad_input="raise"`` mode.
        """
        c, cfg = self.controller, self.controller.config
        cs = state.compliance
        d_ref = c.batch(d_ref, "d_ref", ())
        F_sens = c.batch(F_sens, "F_sens", (6,))
        inputs = {"d_ref": d_ref[:, None], "F_sens": F_sens}
        q_e = cs.q
        if q_meas is not None:
            q_e = c.batch(q_meas, "q_meas", (6,))
            inputs["q_meas"] = q_e
        bad = c.check_inputs(cs, **inputs)
        if cfg.on_bad_input == "hold":
            d_ref = torch.where(bad, 0.0, d_ref)
            F_sens = torch.where(bad[:, None], 0.0, F_sens)
            q_e = torch.where(bad[:, None], cs.q, q_e)
        frames, J = c.kinematics.fk_jacobian(q_e.contiguous(), validate=False)
        T_e = frames[:, -1]
        R = T_e[:, :3, :3]
        F_tool = F_sens if cfg.wrench_frame == "tool" else rotate_wrench(R.mT, F_sens)
        aborted = state.aborted | (F_tool[:, :3].norm(dim=-1) > self.config.abort_force)

        # 1-DOF virtual dynamics with the controller's law, PD and integrator (tool frame = gains frame).
        F_axis = torch.zeros_like(F_tool)
        F_axis[:, 2] = F_tool[:, 2]
        F_in = F_axis if cfg.wrench_frame == "tool" else rotate_wrench(R, F_axis)
        cyc = c.begin_cycle(cs, None, F_in, torch.zeros_like(F_axis))

        def deriv(x: torch.Tensor, v: torch.Tensor):
            dX = torch.zeros_like(F_tool)
            tw = torch.zeros_like(F_tool)
            dX[:, 2] = d_ref - x[:, 0]
            tw[:, 2] = v[:, 0]
            F_net, F_ctrl = c.control_wrench(cyc, dX, tw, R)
            cyc.first.setdefault("F_net", F_net)
            return (lambda u: u), F_ctrl[:, 2:3] / c.mass[:, None]

        x, v = state.d[:, None], state.d_dot[:, None]
        for _ in range(cfg.iterations):
            x, v = c.integrate(deriv, x, v, cfg.dt)
        stop = aborted | cs.fault
        d = torch.where(stop, state.d, x[:, 0])
        d_dot = torch.where(stop, 0.0, v[:, 0])

        # Eq 3.16–3.17: target on the drilling line, Newton steps from the actual joints onto it.
        T_t = state.T_e0.clone()
        T_t[:, :3, 3] = state.T_e0[:, :3, 3] + d[:, None] * state.T_e0[:, :3, 2]
        q_ref = q_e
        Tq, Jq = T_e, J
        for k in range(self.config.newton_steps):
            if k:
                fr, Jq = c.kinematics.fk_jacobian(q_ref.contiguous(), validate=False)
                Tq = fr[:, -1]
            dE = pose_error(Tq, T_t, frame="base")
            q_ref = q_ref + (damped_pinv(Jq, cfg.dls_threshold, cfg.dls_lambda) @ dE[..., None])[..., 0]
        q_cmd, limited = c.limit_command(cs.q, q_ref)
        q_cmd = c.commit(cs, q_cmd, torch.zeros_like(q_cmd), limited, cyc.first["F_net"], hold=aborted)
        cs.T_base_tcp.copy_(T_e)
        state.d.copy_(d)
        state.d_dot.copy_(d_dot)
        state.f_axis.copy_(F_tool[:, 2])
        state.aborted.copy_(aborted)
        return q_cmd
