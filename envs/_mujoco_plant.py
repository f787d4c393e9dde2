"""The ``mujoco`` plant: the KR10 in MuJoCo (Warp, or C for small CPU runs) pressing a plate on a spring slide.

One MJCF (:func:`build_mjcf`): the arm of :meth:`cfw_learn.RobotModel.to_mjcf`, a plate under the tcp on a
vertical slide joint whose stiffness and damping are per world, and a frictionless sphere at the tcp touching it.
The scene is shifted so that the tcp at ``q0`` is the world origin: the contact then happens near zero, where
MuJoCo Warp's float32 resolves the micrometre penetrations of a stiff contact (at the tcp's ~1 m from the base
float32 steps by ~6e-8 m, which at 1e7 N/m is 0.6 N of spurious force).

Two servo models (``mujoco.servo``):

* ``"model"`` (default, the closed-loop-faithful plant): the joints follow the env's joint-servo model
  (``cfg.servo.model()``, the same :class:`controllers.ServoModel` as the analytic plant and the loop model, one
  per joint: equal joint dynamics, Eq 6.9–6.12) of the command interpolated over the next cycle, stepped exactly
  at the physics step (FOH for a PT2, the RSI PD held for a Table 6.2 preset). The position-controlled arm's
  servos reject the contact force, so the arm is prescribed: its joints are set to the servo model's state
  before every physics step, and a separate sphere body on three prescribed slide joints is moved to the tcp of
  those joints (float64 forward kinematics, :class:`cfw_learn.Kinematics`) — the only geom that touches the plate.
  MuJoCo simulates the plate on its spring and the unilateral contact in 3-D. The contact is matched to the
  analytic plant's sensor (``K_s``, ``b_s`` in series with ``K_e``): MuJoCo's soft contact with a constant
  impedance ``d`` (``mujoco.contact_impedance``) gives ``f = d_eff (a_ref − a_0) / A`` with ``A = 1 / m_p``,
  ``d_eff = A / (A + R)`` (``R``: MuJoCo's regularizer, probed once by :func:`contact_match`) and
  ``a_ref = −(damping v + stiffness r) / d`` (the negated ``solref``), so the spring–damper part is
  ``K_s r + b_s v`` when ``stiffness = K_s d / (m_p d_eff)`` and ``damping = b_s d / (m_p d_eff)``. The rest,
  ``−d_eff m_p a_0``, takes the fraction ``d_eff`` (≈ 0.1 % at ``d = 1e-3``) of the plate's own spring force
  into the contact: neglected. The contact is explicit in the constraint solve, so the timestep is chosen for
  the sensor/plate mode: ``timestep · sqrt((K_s + K_e,max) / m_p) <= 1`` (validated; 0.25 ms by default).
* ``"actuators"``: MuJoCo's position actuators (the cfw_learn MJCF servos, stiffness ×``servo_kp_scale``) track the
  interpolated command and the tip on the arm's tool touches the plate through a soft contact of time constant
  ``contact_timeconst``: a compliant arm, unlike the analytic plant (docs/ENVS.md has its stiffness table). Only
  this mode can read MuJoCo's wrist F/T sensor (``mujoco.sensor="ft"``).

After each sensor period (``1 / sensor.rate``, an integer number of physics steps) the wrench of the environment
on the tool at the tcp in tcp axes (what :class:`~controllers.ComplianceController` takes as ``F_sens``) is read:
the tip–plate contact force from the constraint solver (``sensor="contact"``: an F/T sensor with ideal tool weight
and inertia compensation) or, with actuators, MuJoCo's wrist sensor negated (``"ft"``). The force computed in a
physics step is that of the state at its start, so the samples lag the analytic plant's by one physics step.

Backends (``mujoco.backend``): ``"warp"`` (MuJoCo Warp, batched, replayed Warp graphs of ``mjw.step`` on the GPU)
and ``"c"`` (the C ``mujoco`` package, one ``MjModel``/``MjData`` per world stepped in a loop: the same MJCF and the
same servo, kinematics and read-out code, for CPU tests and tables with a few worlds).
"""

from __future__ import annotations

import copy
import logging
import math

import numpy as np
import torch

from cfw_learn import Device, Kinematics, RobotModel, quat_to_matrix, warp_module
from controllers import DiscreteLTI, StateSpace

from ._config import ContactEnvConfig

__all__ = ["MujocoPlant", "build_mjcf", "contact_match", "effective_stiffness"]

log = logging.getLogger(__name__)

N_LEVELS = 2048
TIP_RADIUS = 0.01
_TIP_ARMATURE = 1e8  # the prescribed tip: immovable for the constraint solver (A_tip ≈ 0)


def _tcp0(model: RobotModel, q0) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    probe = mujoco.MjModel.from_xml_string(model.to_mjcf(gravity=False))
    d = mujoco.MjData(probe)
    d.qpos[:] = np.asarray(q0, float)
    mujoco.mj_kinematics(probe, d)
    return d.site("tcp").xpos.copy(), d.site("tcp").xmat.reshape(3, 3)[:, 2].copy()


def _xml(cfg: ContactEnvConfig, model: RobotModel, tcp: np.ndarray, solref: tuple[float, float]) -> str:
    mc = cfg.mujoco
    prescribed = mc.servo == "model"
    if prescribed:
        sol = f'solref="{-solref[0]:.12g} {-solref[1]:.12g}" solimp="{mc.contact_impedance:.12g} ' \
              f'{mc.contact_impedance:.12g} 0.001"'  # fmt: skip
    else:
        sol = f'solref="{mc.contact_timeconst:.6g} 1" solimp="0.99 0.999 0.0001"'
    plate = (
        f'    <body name="plate" pos="0 0 {-TIP_RADIUS:.12g}">\n'
        '      <joint name="plate_slide" type="slide" axis="0 0 1" stiffness="1000" damping="10" springref="0"/>\n'
        f'      <inertial pos="0 0 -0.01" mass="{mc.plate_mass:.12g}" diaginertia="0.01 0.01 0.01"/>\n'
        f'      <geom name="plate_geom" type="box" size="0.25 0.25 0.01" pos="0 0 -0.01" contype="1" '
        f'conaffinity="1" condim="1" {sol}/>\n'
        "    </body>"
    )
    p = model.tool.T_ft_tcp[:3, 3]
    touch = 'contype="0" conaffinity="0"' if prescribed else f'contype="1" conaffinity="1" condim="1" {sol}'
    tool_tip = (
        f'        <geom name="tip" type="sphere" size="{TIP_RADIUS}" pos="{p[0]:.12g} {p[1]:.12g} {p[2]:.12g}" '
        f'mass="0" {touch}/>'
    )
    if prescribed:  # the sphere that touches the plate: on three prescribed slides at the tcp (invisible)
        a = f'armature="{_TIP_ARMATURE:g}"'
        plate += (
            '\n    <body name="contact_tip" pos="0 0 0">\n'
            + "".join(
                f'      <joint name="tip_{c}" type="slide" axis="{ax}" {a}/>\n'
                for c, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
            )
            + f'      <geom name="contact_tip_geom" type="sphere" size="{TIP_RADIUS}" mass="0.1" rgba="0 0 0 0" '
            f'contype="1" conaffinity="1" condim="1" group="3" {sol}/>\n'
            "    </body>"
        )
    kp = tuple(mc.servo_kp_scale * k for k in _mjcf_kp())
    xml = model.to_mjcf(timestep=mc.timestep, gravity=mc.gravity, kp=kp, extra_worldbody=plate, extra_tool=tool_tip,
                        actuators=not prescribed)  # fmt: skip
    # the arm's base so that the tcp at q0 is the world origin (the contact near zero: float32 resolution)
    base = '<body name="base_link">'
    if xml.count(base) != 1:
        raise RuntimeError("the arm MJCF changed: expected one base_link body to place")
    return xml.replace(base, f'<body name="base_link" pos="{-tcp[0]:.12g} {-tcp[1]:.12g} {-tcp[2]:.12g}">')


def _mjcf_kp() -> tuple[float, ...]:
    from cfw_learn import _mjcf

    return _mjcf.KP


def contact_match(cfg: ContactEnvConfig, model: RobotModel, q0) -> dict[str, float]:
    """The soft-contact parameters that make the tip–plate contact the analytic plant's sensor (see module doc).

    Probes MuJoCo's regularizer ``R`` of the contact row with the tip pressed 1 µm into the plate.

    Returns:
        ``{"stiffness", "damping"}`` (the negated ``solref``, mass-normalized as MuJoCo reads them), ``d_eff``,
        ``A`` (``1 / m_p``) and ``R``.
    """
    import mujoco

    mc, s = cfg.mujoco, cfg.sensor
    tcp, _ = _tcp0(model, q0)
    m = mujoco.MjModel.from_xml_string(_xml(cfg, model, tcp, (1.0, 1.0)))
    d = mujoco.MjData(m)
    d.qpos[:6] = np.asarray(q0, float)
    d.qpos[m.jnt_qposadr[m.joint("plate_slide").id]] = 1e-6
    mujoco.mj_forward(m, d)
    rows = np.flatnonzero(d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)
    if len(rows) != 1:
        raise RuntimeError(f"contact probe: expected one tip–plate contact row, found {len(rows)}")
    R = float(d.efc_R[rows[0]])
    A = 1.0 / mc.plate_mass
    d_eff = A / (A + R)
    imp = mc.contact_impedance
    b_s = 2.0 * s.damping_ratio * math.sqrt(s.stiffness * s.mass)
    # f = m_p d_eff (K imp r + B v) with K = stiffness / imp², B = damping / imp (MuJoCo's direct solref)
    return {
        "stiffness": s.stiffness * imp / (mc.plate_mass * d_eff),
        "damping": b_s * imp / (mc.plate_mass * d_eff),
        "d_eff": d_eff,
        "A": A,
        "R": R,
    }


def build_mjcf(cfg: ContactEnvConfig, model: RobotModel, q0) -> tuple[str, np.ndarray]:
    """MJCF of arm + plate on a slide (+ the prescribed contact sphere); returns ``(xml, tcp position at q0)``.

    The tcp position is in the robot's base frame; the scene's world origin is that point.
    """
    tcp, z_axis = _tcp0(model, q0)
    if z_axis[2] > -0.999:
        raise ValueError(f"q0 must point the tool straight down (tcp z = {z_axis.tolist()}): the plate slides along z")
    solref = (1.0, 1.0)
    if cfg.mujoco.servo == "model":
        c = contact_match(cfg, model, q0)
        solref = (c["stiffness"], c["damping"])
    return _xml(cfg, model, tcp, solref), tcp


class _JointServo:
    """The env's servo model on every joint, stepped exactly at the physics step (torch, batched ``(B, 6)``)."""

    def __init__(self, cfg: ContactEnvConfig, n_envs: int, h: float, device: torch.device):
        servo = cfg.servo.model()
        As, Bs, Cs = servo.state_space()
        self.rsi = servo.kind == "rsi"
        lti = DiscreteLTI(StateSpace(As, Bs, Cs, np.zeros((1, 1))), h, "zoh" if self.rsi else "foh")
        tk = {"dtype": torch.float64, "device": device}
        self.PhiT = torch.as_tensor(lti.Phi.T, **tk)
        self.G1, self.G2 = torch.as_tensor(lti.G1[:, 0], **tk), torch.as_tensor(lti.G2[:, 0], **tk)
        a0, a1 = servo.pd_coefficients(cfg.cycle) if self.rsi else (0.0, 0.0)
        self.a0, self.a1 = float(a0), float(a1)
        self.x = torch.zeros(n_envs, 6, As.shape[0], **tk)  # per joint [q, q̇, …]
        self.e_prev = torch.zeros(n_envs, 6, **tk)
        self.u = torch.zeros(n_envs, 6, **tk)

    def reset(self, mask: torch.Tensor, q0: torch.Tensor) -> None:
        m = mask[:, None]
        self.x.masked_fill_(mask[:, None, None], 0.0)
        self.x[..., 0] = torch.where(m, q0, self.x[..., 0])
        self.e_prev.masked_fill_(m, 0.0)

    def begin_cycle(self, r_start: torch.Tensor) -> None:
        """RSI: the PD samples the reference at the start of the cycle; its output is held over the cycle."""
        if self.rsi:
            e = r_start - self.x[..., 0]
            self.u.copy_(self.a0 * e + self.a1 * self.e_prev)
            self.e_prev.copy_(e)

    def step(self, u: torch.Tensor, du: torch.Tensor) -> None:
        """One physics step with the (interpolated) reference ``u`` at its start and its change ``du`` over it."""
        if self.rsi:
            u, du = self.u, torch.zeros_like(self.u)
        self.x.copy_(self.x @ self.PhiT + self.G1 * u[..., None] + self.G2 * du[..., None])


class MujocoPlant:
    """Batched MuJoCo plant (see the module docstring).

    Args:
        cfg: Env config (``mujoco`` section; the plate mass is ``mujoco.plate_mass``).
        n_envs: Number of worlds.
        device: Resolved device (Warp and torch; the ``c`` backend runs on the host).
        model: The arm with its tool (the controller's model).
        q0: Initial joint positions (tool pointing down).
    """

    channels = 6
    """Force channels per sample: the full wrench at the tcp, tcp axes."""

    def __init__(self, cfg: ContactEnvConfig, n_envs: int, device: Device, model: RobotModel, q0: torch.Tensor):
        import mujoco

        mc = cfg.mujoco
        self.cfg, self.B, self.device = cfg, n_envs, device
        self.warp = mc.backend == "warp"
        self.prescribed = mc.servo == "model"
        self.n_sub = cfg.substeps  # sensor samples per cycle
        self.n_phys = max(1, round(cfg.cycle / mc.timestep))
        self.per_sample = self.n_phys // self.n_sub
        xml, self.tcp0 = build_mjcf(cfg, model, q0.cpu().numpy())
        self.mjm = mujoco.MjModel.from_xml_string(xml)
        self.j_plate = self.mjm.joint("plate_slide").id
        self.dof_plate = int(self.mjm.jnt_dofadr[self.j_plate])
        self.q_plate = int(self.mjm.jnt_qposadr[self.j_plate])
        tips = [self.mjm.joint(f"tip_{c}").id for c in "xyz"] if self.prescribed else []
        self.q_tip = [int(self.mjm.jnt_qposadr[j]) for j in tips]
        self.v_tip = [int(self.mjm.jnt_dofadr[j]) for j in tips]
        self._contact_type = int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)
        self.contact = contact_match(cfg, model, q0.cpu().numpy()) if self.prescribed else None
        dev = device.torch
        self._tk = {"dtype": torch.float64, "device": dev}
        if self.warp:
            self._init_warp(n_envs)
        else:
            self._init_c(n_envs)
        self._tcp_site = self.mjm.site("tcp").id
        self._tcp_body = int(self.mjm.site_bodyid[self._tcp_site])
        R_site = quat_to_matrix(self.mjm.site_quat[self._tcp_site][[1, 2, 3, 0]].astype(np.float64))
        self._R_site = torch.as_tensor(R_site, **self._tk)
        self.q0 = q0.to(dev, torch.float64)
        self.q_from = self.q0.expand(n_envs, 6).clone()
        self.q_to = self.q_from.clone()
        lo, hi = cfg.environment.stiffness
        self.levels = torch.as_tensor(np.geomspace(lo, hi, N_LEVELS) if hi > lo else np.array([lo]), **self._tk)
        self.K_e = torch.zeros(n_envs, **self._tk)
        T = model.tool.T_ft_tcp
        self._R = torch.as_tensor(T[:3, :3].T, **self._tk)  # ft axes → tcp axes
        self._r = torch.as_tensor(T[:3, 3], **self._tk)  # tcp origin in ft axes
        self._zeta, self._m_p = cfg.environment.damping_ratio, mc.plate_mass
        if self.prescribed:
            self.servo = _JointServo(cfg, n_envs, mc.timestep, dev)
            self.servo.reset(torch.ones(n_envs, dtype=torch.bool, device=dev), self.q0)
            self._kin = Kinematics(model, device)
            self._i_tcp = self._kin.frame_index("tcp")
            self._fk_out = (torch.empty(n_envs, 11, 4, 4, **self._tk), torch.empty(n_envs, 6, 6, **self._tk))
            self._tcp0_t = torch.as_tensor(self.tcp0, **self._tk)
            self._R_tcp = torch.eye(3, **self._tk).expand(n_envs, 3, 3).clone()
        else:
            self._set_ctrl(self.q_from)

    # -- backends ----------------------------------------------------------------------------------------
    def _init_warp(self, n: int) -> None:
        import mujoco_warp as mjw

        wp = warp_module()
        mc = self.cfg.mujoco
        with wp.ScopedDevice(self.device.warp):
            self.m = mjw.put_model(self.mjm, batch_sizes={"jnt_stiffness": n, "dof_damping": n})
            self.d = mjw.make_data(self.mjm, nworld=n, nconmax=mc.nconmax, njmax=4 * mc.nconmax)
        self._mjw, self._wp = mjw, wp
        t = wp.to_torch
        self.qpos, self.qvel, self._ctrl = t(self.d.qpos), t(self.d.qvel), t(self.d.ctrl)
        self.sensordata = t(self.d.sensordata)
        self.stiff, self.damp = t(self.m.jnt_stiffness), t(self.m.dof_damping)
        self._warm = t(self.d.qacc_warmstart)
        self._nefc, self._efc_type, self._efc_force = t(self.d.nefc), t(self.d.efc.type), t(self.d.efc.force)
        self._xquat = t(self.d.xquat)
        self._rows = torch.arange(self._efc_force.shape[1], device=self.device.torch)
        self._graph = None
        if self.device.is_cuda:  # the plant's own stream and its one Warp wrapper (see _physics_step)
            self._stream = torch.cuda.Stream(self.device.torch)
            self._wp_stream = wp.stream_from_torch(self._stream)

    def _init_c(self, n: int) -> None:
        import mujoco

        self._mj = mujoco
        self.models = [copy.deepcopy(self.mjm) for _ in range(n)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        nq, nv = self.mjm.nq, self.mjm.nv
        self.qpos = torch.zeros(n, nq, dtype=torch.float64)
        self.qvel = torch.zeros(n, nv, dtype=torch.float64)
        self._ctrl = torch.zeros(n, self.mjm.nu, dtype=torch.float64)
        self.sensordata = torch.zeros(n, self.mjm.nsensordata, dtype=torch.float64)
        self.stiff = torch.as_tensor(np.tile(self.mjm.jnt_stiffness, (n, 1)))
        self.damp = torch.as_tensor(np.tile(self.mjm.dof_damping, (n, 1)))
        self._f_contact = torch.zeros(n, dtype=torch.float64)
        self._xquat = torch.zeros(n, self.mjm.nbody, 4, dtype=torch.float64)

    def _physics_step(self) -> None:
        """One physics step of every world."""
        if not self.warp:
            return self._physics_step_c()
        wp = self._wp
        if not self.device.is_cuda:
            self._mjw.step(self.m, self.d)
            return None
        # The plant steps on its own torch/Warp stream, joined to and from torch's current stream: Warp cannot
        # capture on torch's default (legacy) stream ("Warp error: unknown stream" from ``wp.ScopedCapture``).
        cur = torch.cuda.current_stream(self.device.torch)
        self._stream.wait_stream(cur)
        with torch.cuda.stream(self._stream), wp.ScopedStream(self._wp_stream):
            if self._graph is None:
                self._mjw.step(self.m, self.d)  # this substep's step; loads the modules before capturing
                try:
                    with wp.ScopedCapture() as cap:  # recorded, not executed
                        self._mjw.step(self.m, self.d)
                    self._graph = cap.graph
                except RuntimeError as e:  # pragma: no cover - depends on the CUDA stack
                    log.warning("MuJoCo Warp graph capture failed (%s): stepping eagerly", e)
                    self._graph = False
            elif self._graph is False:
                self._mjw.step(self.m, self.d)
            else:
                wp.capture_launch(self._graph)
        cur.wait_stream(self._stream)
        return None

    def _physics_step_c(self) -> None:
        mj = self._mj
        qpos, qvel, ctrl = self.qpos.numpy(), self.qvel.numpy(), self._ctrl.numpy()
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
            if m.nu:
                d.ctrl[:] = ctrl[i]
            mj.mj_step(m, d)
            qpos[i], qvel[i] = d.qpos, d.qvel
            rows = d.efc_type[: d.nefc] == self._contact_type
            self._f_contact[i] = float(d.efc_force[: d.nefc][rows].sum())
            self.sensordata[i] = torch.from_numpy(d.sensordata)
            self._xquat[i] = torch.from_numpy(d.xquat)

    def _set_ctrl(self, q: torch.Tensor) -> None:
        self._ctrl.copy_(q.to(self._ctrl.dtype))

    # -- environment -----------------------------------------------------------------------------------
    def _write_env(self, K: torch.Tensor, mask: torch.Tensor) -> None:
        b = 2.0 * self._zeta * torch.sqrt(K * self._m_p)
        self.stiff[:, self.j_plate] = torch.where(mask, K.to(self.stiff.dtype), self.stiff[:, self.j_plate])
        self.damp[:, self.dof_plate] = torch.where(mask, b.to(self.damp.dtype), self.damp[:, self.dof_plate])
        self.K_e.copy_(torch.where(mask, K, self.K_e))
        if not self.warp:
            for i in torch.nonzero(mask)[:, 0].tolist():
                self.models[i].jnt_stiffness[self.j_plate] = float(self.stiff[i, self.j_plate])
                self.models[i].dof_damping[self.dof_plate] = float(self.damp[i, self.dof_plate])

    def configure_levels(self, index: torch.Tensor, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` take stiffness level ``index (B,)`` (device writes into the batched model)."""
        self._write_env(self.levels[index], mask)

    def configure(self, env_stiffness: torch.Tensor, ids: torch.Tensor) -> None:
        """Worlds ``ids`` take the given stiffnesses ``(len(ids),)`` (N/m)."""
        K = self.K_e.clone()
        K[ids] = env_stiffness.to(K.dtype)
        mask = torch.zeros(self.B, dtype=torch.bool, device=K.device)
        mask[ids] = True
        self._write_env(K, mask)

    def reset(self, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` restart at ``q0`` at rest, the plate at its spring's rest position (touching)."""
        m2 = mask[:, None]
        qpos0 = torch.zeros(self.qpos.shape[1], **self._tk)
        qpos0[:6] = self.q0
        self.qpos.copy_(torch.where(m2, qpos0.to(self.qpos.dtype), self.qpos))
        self.qvel.masked_fill_(m2, 0.0)
        if self.warp:
            self._warm.masked_fill_(m2, 0.0)
        self.q_from.copy_(torch.where(m2, self.q0, self.q_from))
        self.q_to.copy_(torch.where(m2, self.q0, self.q_to))
        if self.prescribed:
            self.servo.reset(mask, self.q0)
        else:
            self._set_ctrl(torch.where(m2, self.q0, self._ctrl.to(torch.float64)))

    # -- stepping --------------------------------------------------------------------------------------
    @staticmethod
    def normal_force(samples: torch.Tensor) -> torch.Tensor:
        """Contact force along the normal (into the surface) ``(B, n)``: the environment pushes along −z_tool."""
        return -samples[..., 2]

    @staticmethod
    def normal_measurement(measured: torch.Tensor) -> torch.Tensor:
        """Measured normal contact force ``(B,)``."""
        return -measured[:, 2]

    def contact_normal_force(self) -> torch.Tensor:
        """Normal force of the tip–plate contact ``(B,)`` (N), from the constraint solver's contact rows."""
        if not self.warp:
            return self._f_contact.to(self.device.torch)
        rows = (self._rows < self._nefc[:, None]) & (self._efc_type == self._contact_type)
        return (self._efc_force.to(torch.float64) * rows).sum(1)

    def _wrench(self) -> torch.Tensor:
        if self.cfg.mujoco.sensor == "contact":
            # The plate pushes the tool along +z_world at the contact point below the tcp (no moment about it).
            if self.prescribed:
                R = self._R_tcp
            else:
                q = self._xquat[:, self._tcp_body].to(torch.float64).roll(-1, -1)  # w,x,y,z → x,y,z,w
                R = quat_to_matrix(q, check=False) @ self._R_site  # tcp axes in world
            f_world = torch.zeros(self.B, 3, **self._tk)
            f_world[:, 2] = self.contact_normal_force()
            f_tool = (R.mT @ f_world[..., None])[..., 0]
            return torch.cat([f_tool, torch.zeros_like(f_tool)], -1)
        s = self.sensordata.to(torch.float64)
        f, tau = s[:, :3], s[:, 3:6]
        tau_tcp = tau - torch.linalg.cross(self._r.expand_as(f), f)
        # the sensor reads the wrist's wrench on the tool; the environment's is its negative (quasi-static)
        return -torch.cat([f @ self._R.T, tau_tcp @ self._R.T], -1)

    def _prescribe(self) -> None:
        """Arm joints and the contact sphere at the servo model's state (float64 FK of the joints → tcp)."""
        sv = self.servo.x
        q, qd = sv[..., 0], sv[..., 1]
        frames, jac = self._kin.fk_jacobian(q, validate=False, out=self._fk_out)
        T = frames[:, self._i_tcp]
        self._R_tcp.copy_(T[:, :3, :3])
        p = T[:, :3, 3] - self._tcp0_t
        v = (jac[:, :3] @ qd[..., None])[..., 0]
        dt = self.qpos.dtype
        self.qpos[:, :6] = q.to(dt)
        self.qvel[:, :6] = qd.to(dt)
        self.qpos[:, self.q_tip] = p.to(dt)
        self.qvel[:, self.v_tip] = v.to(dt)

    def step(self, x_cmd: torch.Tensor, out: torch.Tensor, ctrl_state) -> None:
        """One control cycle of physics steps; writes the tool wrench per sensor sample into ``out (B, n_sub, 6)``.

        Args:
            x_cmd: Unused (the analytic plant's normal command).
            out: Output samples.
            ctrl_state: The controller state; its ``q`` (this cycle's command) is applied from the next cycle.
        """
        n = self.n_phys
        dq = self.q_to - self.q_from
        if self.prescribed:
            self.servo.begin_cycle(self.q_from)
        for j in range(n):
            if self.prescribed:
                self._prescribe()
            else:
                self._set_ctrl(self.q_from + ((j + 1) / n) * dq)
            self._physics_step()
            if self.prescribed:
                self.servo.step(self.q_from + (j / n) * dq, dq / n)
            if (j + 1) % self.per_sample == 0:
                out[:, (j + 1) // self.per_sample - 1] = self._wrench()
        self.q_from.copy_(self.q_to)
        self.q_to.copy_(ctrl_state.q)

    def close(self) -> None:
        """Nothing to release explicitly (Warp arrays and MuJoCo data are garbage-collected)."""


def effective_stiffness(
    cfg: ContactEnvConfig, stiffness, force: float = 20.0, seconds: float = 1.5, device="cpu"
) -> dict[str, np.ndarray]:
    """Stiffness the tool sees in the MuJoCo plant: press by ``depth = force / K_e``, settle, ``F / depth``.

    The tcp is commanded ``depth`` into the surface (joint targets from the Jacobian at ``q0``) and held;
    the contact force over ``depth``, averaged over the last quarter of ``seconds``, is the series stiffness
    of environment, contact (and, with actuators, the servos). ``stable`` is False where a world blew up
    (non-finite force, no contact, or more than twice the plate's stiffness). ``series`` is what the analytic plant
    has: the environment in series with the sensor, ``K_s K_e / (K_s + K_e)``.

    Returns:
        ``{"stiffness", "effective", "plate_spring", "ratio", "series", "stable"}`` arrays over the stiffnesses.
    """
    from cfw_learn import load_kr10, resolve_device
    from controllers import Q_TOOL_DOWN

    dev = resolve_device(device)
    K = np.asarray(stiffness, float)
    model = load_kr10(cfg.tool)
    q0 = torch.tensor(Q_TOOL_DOWN, dtype=torch.float64, device=dev.torch)
    plant = MujocoPlant(cfg, len(K), dev, model, q0)
    plant.configure(torch.as_tensor(K, device=dev.torch), torch.arange(len(K), device=dev.torch))
    plant.reset(torch.ones(len(K), dtype=torch.bool, device=dev.torch))
    K_s = cfg.sensor.stiffness
    series = K_s * K / (K_s + K)
    depth = np.minimum(force / series, 0.02)
    J = Kinematics(model, dev).jacobian(q0[None])[0]
    dx = torch.zeros(len(K), 6, dtype=torch.float64, device=dev.torch)
    dx[:, 2] = -torch.as_tensor(depth, device=dev.torch)
    q_cmd = q0 + torch.linalg.solve(J, dx.T).T
    plant.q_to.copy_(q_cmd)

    class _S:
        q = q_cmd

    out = torch.zeros(len(K), plant.n_sub, 6, dtype=torch.float64, device=dev.torch)
    peak = torch.zeros(len(K), dtype=torch.float64, device=dev.torch)
    n = max(4, round(seconds / cfg.cycle))
    F_sum = torch.zeros_like(peak)
    x_sum = torch.zeros_like(peak)
    for k in range(n):
        plant.step(None, out, _S)
        F = plant.normal_force(out)
        peak = torch.maximum(peak, torch.nan_to_num(F.abs().amax(1), nan=math.inf))
        if k >= 3 * n // 4:  # average over the last quarter (residual ringing of a lightly damped plate)
            F_sum += F[:, -1]
            x_sum += -plant.qpos[:, plant.q_plate].double().to(dev.torch)
    F = (F_sum / (n - 3 * n // 4)).cpu().numpy()
    x_plate = (x_sum / (n - 3 * n // 4)).cpu().numpy()
    eff = F / depth
    stable = np.isfinite(F) & (F > 0) & np.isfinite(peak.cpu().numpy()) & (eff <= 2 * K)
    return {"stiffness": K, "effective": eff, "plate_spring": K * x_plate / np.where(F != 0, F, 1.0),
            "ratio": eff / K, "series": series, "stable": stable}  # fmt: skip
