"""Forward-dynamics compliance control (FDCC) of a stiff position-controlled arm, thesis §3.2 / Fig 3.3.

One controller, batched over ``n_envs`` worlds with gains per world. Each RSI cycle (default 4 ms):

1. **Net wrench** (Fig 3.3) at the tcp, per axis of the *gains frame* (``"tool"`` = current tcp frame, or
   ``"base"``)::

       F_net = K_r ⊙ ΔX_sub − b_r ⊙ Ẋ + F_sens + F_d

   ``K_r ΔX − b_r Ẋ`` is the impedance of Eq 3.2 (pose error ``ΔX`` of Eq 3.11–3.15 via
   :func:`cfw_learn.pose_error`); its inertial term ``− I_r Ẍ`` is realized by the virtual mass itself
   (step 3), so the loop settles where Eq 3.2 balances the external wrench. ``F_sens`` is the admittance
   contribution, ``F_d`` the force-control contribution, and ``ΔX_sub`` is ``ΔX`` with the spring component
   co-linear with ``F_d`` removed (§3.2.1: a 5 mm localization error at 1000 N/m would otherwise turn a
   40 N target into 35 or 45 N). Force and torque parts are substituted separately.
2. **PD to zero**: ``F_ctrl = k_p ⊙ F_net + k_d ⊙ ΔF_net / Δt_cycle`` (backward difference at the cycle
   rate, held over the cycle, reset bumplessly whenever the gains of a world change).
3. **Virtual mass**: ``F_ctrl`` drives the virtual end effector of inertia ``I_r = blockdiag(m·1, I)``:

   * ``mapping="fd"`` (default, Eq 3.7–3.8): ``q̈ = f_FD(q, q̇, F_ctrl)`` through the Warp kernel of
     :mod:`controllers._forward_dynamics` — the chain with all mass in the end effector and small link
     masses, so singular poses do not blow up;
   * ``mapping="jacobian"`` (Eq 3.9–3.10): ``Ẍ = I_r⁻¹ F_ctrl`` in Cartesian space, ``q̇ = J⁺ Ẋ`` with
     damped least squares near singularities.

With ``k_p = 1, k_d = 0`` the realized closed loop is exactly ``I_r Ẍ + b_r Ẋ + K_r (X − X_d) = F_ext``:
``k_p`` divides the effective inertia, ``k_d`` adds ``k_d K_r`` damping and ``k_d b_r`` inertia.

Sign conventions: ``F_sens`` is the wrench the environment exerts **on the tool**; ``F_d`` is the wrench
the tool should exert **on the environment**; in steady contact ``F_sens = −F_d``. Both at the tcp, with
components in ``wrench_frame``. Poses are ``T_base_tcp`` ``(B, 4, 4)``; twists/wrenches ``[v; ω]``/``[f; τ]``.

Integration defaults (explicit in :class:`ComplianceConfig`): classic **RK4**, **one** iteration per
cycle, virtual step = cycle (real-time consistent: the impedance holds in real time), **no** joint
damping. Why: RK4 reproduces the continuous target impedance to < 0.1 % in overshoot and settling at the
default gains (ω_n = 14 rad/s, Δt = 4 ms) for four FK+FD evaluations per cycle, while semi-implicit
Euler — first order — errs by 3.3 % (ζ = 0.5) with one iteration and still by ~5 % (ζ = 0.7,
ω_n = 22 rad/s) with four. Wrenches are held over the cycle (zero-order hold), so RK4 adds no lag in
contact. Joint damping ``c`` adds ``m·c`` of Cartesian damping, distorting the target, and is therefore off;
turn it on (≈1 s⁻¹) to bleed null-space drift when working through singular poses. Use
``"semi_implicit_euler"`` (one evaluation, the Eq 3.10 form) where the CPU budget of a single world is
tight; it also has a little more margin in very stiff contact.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from cfw_learn import Config, Device, RobotModel, check, load_kr10, mm, mv, pose_error, resolve_device

from ._forward_dynamics import DEFAULT_LINK_INERTIA, DEFAULT_LINK_MASS, _spd3
from ._mapping import make_mapping
from ._step_kernel import BAD_F_D, BAD_F_SENS, BAD_X_D, NONFINITE, FusedStep

__all__ = [
    "ComplianceConfig",
    "ComplianceController",
    "ComplianceGains",
    "ComplianceState",
    "CycleInputs",
    "rotate_wrench",
]

log = logging.getLogger(__name__)

MAPPINGS = ("fd", "jacobian")
INTEGRATORS = ("rk4", "semi_implicit_euler")
FRAMES = ("tool", "base")
BACKENDS = ("auto", "torch", "kernel")


def _finite(values) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


@dataclass
class ComplianceGains(Config):
    """One impedance set (Eq 3.3–3.5) plus the PD on the net wrench; per axis ``[x y z rx ry rz]``.

    Attributes:
        stiffness: ``K_r`` (N/m ×3, N·m/rad ×3), in the gains frame.
        damping: ``b_r`` (N·s/m ×3, N·m·s/rad ×3); defaults are critical for the default inertia.
        mass: ``m`` of ``I_r`` (kg): the virtual end-effector mass.
        inertia: Rotational part of ``I_r`` about the tcp in tcp axes (kg·m²): 3 diagonal entries or 9
            row-major entries of a symmetric positive definite matrix.
        kp: Proportional PD gain on ``F_net`` (dimensionless).
        kd: Derivative PD gain on ``F_net`` (s).
    """

    stiffness: tuple[float, ...] = (1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0)
    damping: tuple[float, ...] = (141.42, 141.42, 141.42, 3.1623, 3.1623, 3.1623)
    mass: float = 5.0
    inertia: tuple[float, ...] = (0.05, 0.05, 0.05)
    kp: tuple[float, ...] = (1.0,) * 6
    kd: tuple[float, ...] = (0.0,) * 6

    @classmethod
    def critically_damped(
        cls, stiffness, mass: float = 5.0, inertia=(0.05, 0.05, 0.05), zeta: float = 1.0, **kw
    ) -> ComplianceGains:
        """Gains with ``b_i = 2 ζ sqrt(K_i m_i)`` (``m_i`` = mass, or the diagonal of the inertia)."""
        K = tuple(float(k) for k in stiffness)
        diag = list(inertia[:3]) if len(inertia) == 3 else [inertia[0], inertia[4], inertia[8]]
        m = [mass] * 3 + diag
        b = tuple(2.0 * zeta * math.sqrt(k * mi) for k, mi in zip(K, m, strict=True))
        return cls(stiffness=K, damping=b, mass=float(mass), inertia=tuple(inertia), **kw)

    def inertia_matrix(self) -> np.ndarray:
        """The rotational inertia as ``(3, 3)``."""
        a = np.asarray(self.inertia, float)
        return np.diag(a) if a.size == 3 else a.reshape(3, 3)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field for wrong lengths, non-finite or out-of-range values."""
        for name in ("stiffness", "damping", "kp", "kd"):
            v = getattr(self, name)
            check(len(v) == 6 and _finite(v) and min(v) >= 0, f"ComplianceGains.{name}", v, "6 finite values >= 0")
        check(_finite([self.mass]) and self.mass > 0, "ComplianceGains.mass", self.mass, "a finite mass > 0 kg")
        I = np.asarray(self.inertia, float)  # noqa: E741
        ok = I.size in (3, 9) and np.isfinite(I).all()
        if ok:
            Im = self.inertia_matrix()
            ok = bool(np.allclose(Im, Im.T) and np.linalg.eigvalsh(Im).min() > 0)
        check(ok, "ComplianceGains.inertia", self.inertia, "3 diagonal or 9 entries of an SPD matrix (kg·m²)")


@dataclass
class ComplianceConfig(Config):
    """Controller structure and numerics (gains are per world; these are shared).

    Attributes:
        cycle: Control cycle Δt (s); RSI runs at 4 ms.
        mapping: ``"fd"`` (forward dynamics, Eq 3.7–3.8) or ``"jacobian"`` (Eq 3.9–3.10).
        integrator: ``"rk4"`` or ``"semi_implicit_euler"`` (see the module docstring for the choice).
        iterations: Virtual integration steps per cycle.
        dt_virtual: Virtual step (s); 0 means ``cycle / iterations`` (real-time consistent). Any other value
            time-scales the virtual dynamics by ``iterations·dt_virtual/cycle`` (FZI-style decoupling).
        joint_damping: Velocity damping ``c`` (1/s) on the virtual joints (fd) or twist (jacobian).
        gains_frame: Axes of ``K_r, b_r, k_p, k_d`` and of the PD: ``"tool"`` (tcp frame) or ``"base"``.
        wrench_frame: Axes of ``F_sens`` and ``F_d``: ``"tool"`` or ``"base"``.
        force_substitution: Remove the spring component co-linear with ``F_d`` (§3.2.1).
        link_mass: Virtual mass of each link (kg) for ``mapping="fd"``.
        link_inertia: Virtual isotropic inertia of each link (kg·m²) for ``mapping="fd"``.
        velocity_scale: Fraction of the model's joint speed limits allowed on the command.
        limit_margin: Distance (rad) kept from each joint position limit.
        dls_threshold: Smallest singular value of ``J`` below which least squares are damped.
        dls_lambda: Maximum damping ``λ`` (reached at a singular value of 0).
        on_bad_input: ``"raise"`` (``ValueError`` naming the input) or ``"hold"`` (flag the world in
            ``state.fault`` and hold its command; no host synchronization, for loops on the GPU).
        backend: The step's implementation: ``"torch"`` (batched tensor operations, the public seam below),
            ``"kernel"`` (one fused Warp kernel per cycle, :mod:`controllers._step_kernel`: the same law, to
            rounding), or ``"auto"`` (default): the kernel for one world — the real-time path: one launch instead
            of ~400 small operations —, torch for a batch.
        capturable: The step makes no host synchronization, so a loop that owns the controller can capture it in
            a CUDA graph: inputs are checked on the device and bad worlds held (needs ``on_bad_input="hold"``),
            nothing is logged from inside the step, and ``reset(mask=…)`` skips the limit check of ``q0``.
        gains: Initial gains of every world.
    """

    cycle: float = 0.004
    mapping: str = "fd"
    integrator: str = "rk4"
    iterations: int = 1
    dt_virtual: float = 0.0
    joint_damping: float = 0.0
    gains_frame: str = "tool"
    wrench_frame: str = "tool"
    force_substitution: bool = True
    link_mass: float = DEFAULT_LINK_MASS
    link_inertia: float = DEFAULT_LINK_INERTIA
    velocity_scale: float = 1.0
    limit_margin: float = 0.01
    dls_threshold: float = 0.05
    dls_lambda: float = 0.05
    on_bad_input: str = "raise"
    backend: str = "auto"
    capturable: bool = False
    gains: ComplianceGains = field(default_factory=ComplianceGains)

    @property
    def dt(self) -> float:
        """The virtual integration step (s)."""
        return self.dt_virtual if self.dt_virtual > 0 else self.cycle / self.iterations

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field and value."""
        super().validate()
        c = "ComplianceConfig"
        check(_finite([self.cycle]) and self.cycle > 0, f"{c}.cycle", self.cycle, "a finite cycle > 0 s")
        check(self.mapping in MAPPINGS, f"{c}.mapping", self.mapping, f"one of {MAPPINGS}")
        check(self.integrator in INTEGRATORS, f"{c}.integrator", self.integrator, f"one of {INTEGRATORS}")
        check(isinstance(self.iterations, int) and self.iterations >= 1, f"{c}.iterations", self.iterations, ">= 1")
        check(_finite([self.dt_virtual]) and self.dt_virtual >= 0, f"{c}.dt_virtual", self.dt_virtual, ">= 0 s")
        check(
            _finite([self.joint_damping]) and self.joint_damping >= 0, f"{c}.joint_damping", self.joint_damping, ">= 0"
        )
        check(self.gains_frame in FRAMES, f"{c}.gains_frame", self.gains_frame, f"one of {FRAMES}")
        check(self.wrench_frame in FRAMES, f"{c}.wrench_frame", self.wrench_frame, f"one of {FRAMES}")
        for name in ("link_mass", "link_inertia", "dls_threshold", "dls_lambda"):
            v = getattr(self, name)
            check(_finite([v]) and v > 0, f"{c}.{name}", v, "a finite value > 0")
        check(0 < self.velocity_scale <= 1, f"{c}.velocity_scale", self.velocity_scale, "in (0, 1]")
        check(_finite([self.limit_margin]) and self.limit_margin >= 0, f"{c}.limit_margin", self.limit_margin, ">= 0")
        check(self.on_bad_input in ("raise", "hold"), f"{c}.on_bad_input", self.on_bad_input, "'raise' or 'hold'")
        check(self.backend in BACKENDS, f"{c}.backend", self.backend, f"one of {BACKENDS}")
        check(
            not self.capturable or self.on_bad_input == "hold",
            f"{c}.on_bad_input",
            self.on_bad_input,
            "'hold' with capturable=True (raising needs a host synchronization)",
        )


@dataclass
class ComplianceState:
    """Per-world state of the virtual robot (all tensors have the world index first).

    Preallocated by :meth:`ComplianceController.reset` and written **in place** by every step, so a loop that
    captured a step in a CUDA graph keeps seeing the live values.

    Attributes:
        q: Virtual joint positions = the last command ``(B, 6)`` (rad).
        u: Integrated velocity: ``q̇`` (fd) or the tcp twist ``[v; ω]`` in base axes (jacobian) ``(B, 6)``.
        qd: Commanded joint velocity of the last cycle, ``Δq_cmd / Δt`` ``(B, 6)``.
        T_base_tcp: Virtual tcp pose at the start of the last step ``(B, 4, 4)``.
        twist: Virtual tcp twist ``[v; ω]`` (base axes) at the start of the last step ``(B, 6)``.
        F_net: Net wrench (gains frame) at the start of the last step ``(B, 6)``.
        F_ctrl: PD output (gains frame) at the start of the last step ``(B, 6)``.
        has_prev: Whether ``F_net`` holds a previous value for the PD derivative ``(B,)``.
        fault: Worlds held after bad input or a non-finite result, until :meth:`ComplianceController.reset`.
        limited: Worlds whose command was clipped by a joint position or velocity limit in the last step.
        steps: Steps taken (a 0-d int64 tensor on the device, counted in place).
    """

    q: torch.Tensor
    u: torch.Tensor
    qd: torch.Tensor
    T_base_tcp: torch.Tensor
    twist: torch.Tensor
    F_net: torch.Tensor
    F_ctrl: torch.Tensor
    has_prev: torch.Tensor
    fault: torch.Tensor
    limited: torch.Tensor
    steps: torch.Tensor


def rotate_wrench(R: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``[R a; R b]`` for 6-vectors ``w = [a; b]`` (a wrench or twist into the frame of ``R``'s columns)."""
    return torch.cat([mv(R, w[..., :3]), mv(R, w[..., 3:])], -1)


@dataclass
class CycleInputs:
    """The inputs of one cycle, held over it (zero-order hold), and what its first evaluation formed.

    Made by :meth:`ComplianceController.begin_cycle`; :meth:`~ComplianceController.control_wrench` forms the PD
    derivative at its first call and :meth:`~ComplianceController.derivative` records its first evaluation.

    Attributes:
        X_d: Desired tcp pose ``(B, 4, 4)`` (``None`` for laws that form their own pose error).
        F_sens: Measured wrench ``(B, 6)`` (``wrench_frame`` axes).
        F_d: Desired wrench ``(B, 6)`` (``wrench_frame`` axes).
        F_net_prev: Net wrench of the previous cycle (gains frame) ``(B, 6)``.
        has_prev: Whether ``F_net_prev`` is valid for the PD derivative ``(B,)``.
        D_term: The PD derivative ``k_d ⊙ ΔF_net / Δt``, held over the cycle (set at the first evaluation).
        first: The first evaluation's ``T`` (tcp pose), ``twist``, ``F_net``, ``F_ctrl`` and ``J``.
    """

    X_d: torch.Tensor | None
    F_sens: torch.Tensor
    F_d: torch.Tensor
    F_net_prev: torch.Tensor
    has_prev: torch.Tensor
    D_term: torch.Tensor | None = None
    first: dict[str, torch.Tensor] = field(default_factory=dict)


class ComplianceController:
    """The compliance step of §3.2 for ``n_envs`` worlds on one device (see the module docstring).

    Args:
        model: The arm (kinematics, limits, tool geometry); default :func:`cfw_learn.load_kr10`.
        config: Structure and numerics; ``config.gains`` initializes every world.
        n_envs: Number of worlds ``B``.
        device: ``auto|cpu|cuda[:N]`` or a resolved :class:`~cfw_learn.Device`.
        dtype: ``torch.float64`` (default) or ``torch.float32``.

    Attributes:
        mapping: The mapping strategy (:class:`~controllers.ForwardDynamicsMapping` or
            :class:`~controllers.JacobianMapping`).
        kinematics: The one FK (:class:`cfw_learn.Kinematics`) of the arm with its tool.
        stiffness, damping, kp, kd: Per-world gains ``(B, 6)`` in the gains frame (written in place by
            :meth:`set_gains`; a captured loop may write them in place too).
        mass, inertia, inertia_inv: Per-world virtual mass ``(B,)`` and rotational inertia ``(B, 3, 3)``.
        q_lo, q_hi, qd_max: Joint position limits (minus ``limit_margin``) and speed limits ``(6,)``.

    Example::

        ctrl = ComplianceController(load_kr10("sander"), ComplianceConfig(), n_envs=4)
        state = ctrl.reset(q0)                      # (4, 6)
        q_cmd = ctrl.step(state, T_base_target, F_sens, F_d)
    """

    def __init__(
        self,
        model: RobotModel | None = None,
        config: ComplianceConfig | None = None,
        n_envs: int = 1,
        device: str | Device | None = "cpu",
        dtype: torch.dtype = torch.float64,
    ):
        self.config = config or ComplianceConfig()
        self.config.validate()
        if not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.model = model or load_kr10()
        self.n_envs = n_envs
        self.device = resolve_device(device)
        self.dtype = dtype
        cfg, g = self.config, self.config.gains
        self.mapping = make_mapping(self)
        if cfg.mapping == "fd":
            self.kinematics = self.mapping.fd.kinematics
        else:
            from cfw_learn import Kinematics

            self.kinematics = Kinematics(self.model, self.device, dtype)
        tk = {"dtype": dtype, "device": self.device.torch}
        self.q_lo = torch.as_tensor(self.model.q_lower + cfg.limit_margin, **tk)
        self.q_hi = torch.as_tensor(self.model.q_upper - cfg.limit_margin, **tk)
        self.qd_max = torch.as_tensor(self.model.qd_max * cfg.velocity_scale, **tk)
        self._eye4 = torch.eye(4, **tk)
        B = n_envs
        self.stiffness = torch.zeros(B, 6, **tk)
        self.damping = torch.zeros(B, 6, **tk)
        self.kp = torch.zeros(B, 6, **tk)
        self.kd = torch.zeros(B, 6, **tk)
        self.mass = torch.ones(B, **tk)
        self.inertia = torch.eye(3, **tk).repeat(B, 1, 1)
        self.inertia_inv = self.inertia.clone()
        self._pd_reset = torch.zeros(B, dtype=torch.bool, device=self.device.torch)
        self.set_gains(g)
        use_kernel = cfg.backend == "kernel" or (cfg.backend == "auto" and n_envs == 1)
        self._fused = FusedStep(self) if use_kernel else None
        if abs(cfg.dt * cfg.iterations - cfg.cycle) > 1e-12 * cfg.cycle:
            log.info(
                "virtual time runs %.3g× real time (dt_virtual·iterations/cycle)", cfg.dt * cfg.iterations / cfg.cycle
            )

    @property
    def backend(self) -> str:
        """The step's implementation in use: ``"kernel"`` (fused Warp kernel) or ``"torch"``."""
        return "kernel" if self._fused is not None else "torch"

    @property
    def fd(self):
        """The :class:`~controllers.ForwardDynamics` of the ``fd`` mapping."""
        if self.config.mapping != "fd":
            raise AttributeError("fd: the controller uses the jacobian mapping")
        return self.mapping.fd

    # -- boundary helpers ---------------------------------------------------------------------------
    def env_ids(self, env_ids=None) -> torch.Tensor:
        """World indices as a device tensor (all for ``None``); raises ``ValueError`` outside ``[0, B)``."""
        if env_ids is None:
            return torch.arange(self.n_envs, device=self.device.torch)
        ids = torch.as_tensor(env_ids, device=self.device.torch).long().reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.n_envs):
            raise ValueError(f"env_ids must lie in [0, {self.n_envs}), got {ids.tolist()}")
        return ids

    def _per_env(self, value, name: str, shape: tuple[int, ...], n: int) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(value, float) if not isinstance(value, torch.Tensor) else value)
        t = t.to(dtype=self.dtype, device=self.device.torch)
        if tuple(t.shape) == shape:
            t = t.expand(n, *shape)
        if tuple(t.shape) != (n, *shape):
            raise ValueError(
                f"{name} must have shape {shape} or ({n}, {', '.join(map(str, shape))}), got {tuple(t.shape)}"
            )
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got {t.tolist()}")
        return t

    def batch(self, x, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """``x`` as a ``(B, *shape)`` tensor of this dtype on this device (``shape`` broadcast); shape checks only.

        Raises:
            ValueError: not numeric, or neither ``shape`` nor ``(B, *shape)``.
        """
        B = self.n_envs
        if isinstance(x, torch.Tensor):
            t = x.detach().to(dtype=self.dtype, device=self.device.torch)
        else:
            try:
                t = torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=self.dtype, device=self.device.torch)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{name} must be a numeric array of shape ({B}, {shape})") from e
        if tuple(t.shape) == shape:
            t = t.expand(B, *shape)
        if tuple(t.shape) != (B, *shape):
            want = f"({B}, {', '.join(map(str, shape))})"
            raise ValueError(f"{name} must have shape {want} or {shape}, got {tuple(t.shape)}")
        return t

    def set_gains(
        self,
        gains: ComplianceGains | None = None,
        env_ids=None,
        *,
        stiffness=None,
        damping=None,
        mass=None,
        inertia=None,
        kp=None,
        kd=None,
    ) -> None:
        """Set the gains of some worlds (all by default) from a gain set and/or per-world tensors.

        Per-field arguments take shapes ``(6,)``/``(n, 6)`` (``mass``: ``()``/``(n,)``; ``inertia``:
        ``(3, 3)``/``(n, 3, 3)``) with ``n = len(env_ids)`` and override ``gains``. The PD derivative of the
        changed worlds restarts (bumpless switching). Written in place into the gain tensors.

        Raises:
            ValueError: invalid ids, shapes, or values (negative gains, non-positive or non-SPD inertia).
        """
        ids = self.env_ids(env_ids)
        n = ids.numel()
        if gains is not None:
            gains.validate()
            stiffness = gains.stiffness if stiffness is None else stiffness
            damping = gains.damping if damping is None else damping
            mass = gains.mass if mass is None else mass
            inertia = gains.inertia_matrix() if inertia is None else inertia
            kp = gains.kp if kp is None else kp
            kd = gains.kd if kd is None else kd
        for name, v in (("stiffness", stiffness), ("damping", damping), ("kp", kp), ("kd", kd)):
            if v is not None:
                t = self._per_env(v, name, (6,), n)
                if bool((t < 0).any()):
                    raise ValueError(f"{name} must be >= 0, got {t.tolist()}")
                getattr(self, name)[ids] = t
        if mass is not None:
            t = self._per_env(mass, "mass", (), n)
            if bool((t <= 0).any()):
                raise ValueError(f"mass must be > 0 kg, got {t.tolist()}")
            self.mass[ids] = t
        if inertia is not None:
            t = self._per_env(inertia, "inertia", (3, 3), n)
            if not _spd3(t):
                raise ValueError(f"inertia must be symmetric positive definite (kg·m²), got {t.tolist()}")
            self.inertia[ids] = t
            self.inertia_inv[ids] = torch.linalg.inv(t)
        self._pd_reset[ids] = True

    # -- state ---------------------------------------------------------------------------------------
    def new_state(self) -> ComplianceState:
        """Preallocated zero state of all worlds (at the identity pose; start it with :meth:`reset`)."""
        B, tk = self.n_envs, {"dtype": self.dtype, "device": self.device.torch}
        z6 = lambda: torch.zeros(B, 6, **tk)  # noqa: E731
        flag = lambda: torch.zeros(B, dtype=torch.bool, device=self.device.torch)  # noqa: E731
        steps = torch.zeros((), dtype=torch.int64, device=self.device.torch)
        return ComplianceState(
            z6(), z6(), z6(), self._eye4.repeat(B, 1, 1), z6(), z6(), z6(), flag(), flag(), flag(), steps
        )

    def reset(self, q0, env_ids=None, state: ComplianceState | None = None, mask=None) -> ComplianceState:
        """Start (or restart some worlds of) the virtual robot at joint positions ``q0`` at rest, in place.

        Args:
            q0: ``(B, 6)`` or ``(6,)`` (or ``(len(env_ids), 6)`` when restarting some worlds), within limits.
            env_ids: Worlds to restart in ``state``; ``None`` restarts all.
            state: Existing state to update in place; ``None`` creates one (then ``env_ids``/``mask`` must be
                ``None``).
            mask: ``(B,)`` bool: restart these worlds with ``q0`` ``(6,)``/``(B, 6)`` — a masked write without
                index tensors (no host synchronization when ``capturable``, which also skips the limit check).

        Raises:
            ValueError: ``q0`` has the wrong shape, is not finite or lies outside the joint limits.
        """
        if mask is not None:
            if state is None or env_ids is not None:
                raise ValueError("mask needs an existing state and no env_ids")
            return self._reset_masked(q0, state, mask)
        ids = self.env_ids(env_ids)
        q0 = self._per_env(q0, "q0", (6,), ids.numel())
        self._check_limits(q0)
        if state is None:
            if env_ids is not None:
                raise ValueError("env_ids needs an existing state")
            state = self.new_state()
        state.q[ids] = q0
        for t in (state.u, state.qd, state.twist, state.F_net, state.F_ctrl):
            t[ids] = 0.0
        state.has_prev[ids] = False
        state.fault[ids] = False
        state.limited[ids] = False
        state.T_base_tcp[ids] = self.tcp_pose(q0, validate=False)
        return state

    def _check_limits(self, q0: torch.Tensor) -> None:
        if bool(((q0 < self.q_lo) | (q0 > self.q_hi)).any()):
            raise ValueError(
                f"q0 must lie within the joint limits minus limit_margin: [{self.q_lo.tolist()}, "
                f"{self.q_hi.tolist()}], got {q0.tolist()}"
            )

    def _reset_masked(self, q0, state: ComplianceState, mask) -> ComplianceState:
        m = torch.as_tensor(mask, device=self.device.torch).to(torch.bool).reshape(-1)
        if m.numel() != self.n_envs:
            raise ValueError(f"mask must have {self.n_envs} entries, got {m.numel()}")
        q = self.batch(q0, "q0", (6,))
        if not self.config.capturable:
            if not bool(torch.isfinite(q).all()):
                raise ValueError(f"q0 must be finite, got {q.tolist()}")
            self._check_limits(q[m])
        state.q.copy_(torch.where(m[:, None], q, state.q))
        for t in (state.u, state.qd, state.twist, state.F_net, state.F_ctrl):
            t.masked_fill_(m[:, None], 0.0)
        state.T_base_tcp.copy_(
            torch.where(m[:, None, None], self.tcp_pose(q.contiguous(), validate=False), state.T_base_tcp)
        )
        for t in (state.has_prev, state.fault, state.limited):
            t.masked_fill_(m, False)
        return state

    def tcp_pose(self, q, validate: bool = True) -> torch.Tensor:
        """``T_base_tcp`` ``(B, 4, 4)`` of joint positions ``q`` (the one FK, :class:`cfw_learn.Kinematics`).

        ``validate=False``: launch only (``q`` a finite ``(B, 6)`` tensor of this dtype and device).
        """
        return self.kinematics.fk_jacobian(q, validate=validate)[0][..., -1, :, :]

    # -- the law (the public seam that drill, teaching, plastering and the envs build on) ----------
    def net_wrench(self, dX, twist, F_sens, F_d) -> torch.Tensor:
        """``F_net = K_r ⊙ ΔX_sub − b_r ⊙ Ẋ + F_sens + F_d`` ``(B, 6)``, all in the gains frame (Fig 3.3)."""
        F_sp = self.stiffness * dX
        if self.config.force_substitution:
            parts = []
            for sl in (slice(0, 3), slice(3, 6)):
                fd = F_d[:, sl]
                n = fd.norm(dim=-1, keepdim=True)
                nh = torch.where(n > 1e-9, fd / n.clamp_min(1e-300), torch.zeros_like(fd))
                sp = F_sp[:, sl]
                parts.append(sp - (sp * nh).sum(-1, keepdim=True) * nh)
            F_sp = torch.cat(parts, -1)
        return F_sp - self.damping * twist + F_sens + F_d

    def to_gains_frame(self, R: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """A wrench ``(B, 6)`` from the wrench frame into the gains frame (``R = R_base_tcp``)."""
        cfg = self.config
        if cfg.wrench_frame == cfg.gains_frame:
            return w
        return rotate_wrench(R, w) if cfg.wrench_frame == "tool" else rotate_wrench(R.mT, w)

    def begin_cycle(self, state: ComplianceState, X_d, F_sens, F_d) -> CycleInputs:
        """The cycle's held inputs (prepared tensors, no checks) with the PD memory of ``state``."""
        return CycleInputs(X_d, F_sens, F_d, state.F_net, state.has_prev & ~self._pd_reset)

    def control_wrench(self, cyc: CycleInputs, dX, twist_g, R) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F_net, F_ctrl)`` in the gains frame; ``F_ctrl = k_p ⊙ F_net + D``, ``D`` formed at the first call."""
        F_net = self.net_wrench(dX, twist_g, self.to_gains_frame(R, cyc.F_sens), self.to_gains_frame(R, cyc.F_d))
        if cyc.D_term is None:
            use = cyc.has_prev[:, None]
            cyc.D_term = torch.where(
                use, self.kd * (F_net - cyc.F_net_prev) / self.config.cycle, torch.zeros_like(F_net)
            )
        return F_net, self.kp * F_net + cyc.D_term

    def derivative(self, cyc: CycleInputs, q: torch.Tensor, u: torch.Tensor):
        """Right-hand side of the virtual robot at ``(q, u)``: ``(qdot_of, u̇)`` with ``qdot_of(u) = q̇``.

        FK and Jacobian (the one :class:`cfw_learn.Kinematics`, launch only), the pose error of Eq 3.11–3.15
        against ``cyc.X_d``, the control wrench, and the mapping. Records the first evaluation in ``cyc.first``.
        """
        cfg = self.config
        frames, J = self.kinematics.fk_jacobian(q, validate=False)
        T = frames[:, -1]
        R = T[:, :3, :3]
        twist = self.mapping.twist(J, u)
        if cfg.gains_frame == "tool":
            dX = pose_error(T, cyc.X_d, frame="e")
            twist_g = rotate_wrench(R.mT, twist)
        else:
            dX = pose_error(T, cyc.X_d, frame="base")
            twist_g = twist
        F_net, F_ctrl = self.control_wrench(cyc, dX, twist_g, R)
        F_base = rotate_wrench(R, F_ctrl) if cfg.gains_frame == "tool" else F_ctrl
        if "T" not in cyc.first:
            cyc.first.update(T=T, twist=twist, F_net=F_net, F_ctrl=F_ctrl, J=J)
        return self.mapping.derivative(self, frames, J, R, u, F_base)

    def integrate(self, deriv, x: torch.Tensor, u: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """One virtual step of ``ẋ = qdot_of(u), u̇ = f(x, u)`` with the configured scheme."""
        if self.config.integrator == "semi_implicit_euler":
            qdot_of, a = deriv(x, u)
            u1 = u + dt * a
            return x + dt * qdot_of(u1), u1
        f1, a1 = deriv(x, u)
        v1 = f1(u)
        f2, a2 = deriv(x + 0.5 * dt * v1, u + 0.5 * dt * a1)
        v2 = f2(u + 0.5 * dt * a1)
        f3, a3 = deriv(x + 0.5 * dt * v2, u + 0.5 * dt * a2)
        v3 = f3(u + 0.5 * dt * a2)
        f4, a4 = deriv(x + dt * v3, u + dt * a3)
        v4 = f4(u + dt * a3)
        return x + dt / 6 * (v1 + 2 * v2 + 2 * v3 + v4), u + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)

    def limit_command(self, q_prev: torch.Tensor, q_new: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Clip ``q_new`` to the joint speed limits (per cycle) and the position limits; ``(q, limited)``."""
        step = self.qd_max * self.config.cycle
        dq_raw = q_new - q_prev
        dq = torch.maximum(torch.minimum(dq_raw, step), -step)
        q1 = q_prev + dq
        q = torch.maximum(torch.minimum(q1, self.q_hi), self.q_lo)
        return q, ((dq != dq_raw) | (q != q1)).any(-1)  # a clip, not the rounding of q_prev + (q_new − q_prev)

    def commit(
        self,
        state: ComplianceState,
        q_new: torch.Tensor,
        u: torch.Tensor,
        limited: torch.Tensor,
        F_net: torch.Tensor,
        first: dict[str, torch.Tensor] | None = None,
        hold: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """End a cycle: hold faulted (and ``hold``) worlds, then write the state in place; returns ``q_cmd``.

        Args:
            state: The state (``q`` is still the previous command).
            q_new: Limited new command ``(B, 6)``.
            u: New integrated velocity ``(B, 6)``.
            limited: Worlds clipped by a limit ``(B,)``.
            F_net: Net wrench of the cycle's first evaluation ``(B, 6)`` (the next cycle's PD memory).
            first: ``T``, ``twist``, ``F_ctrl`` of the first evaluation (``T_base_tcp``, ``twist``, ``F_ctrl`` of the
                state); ``None`` leaves those untouched.
            hold: Extra worlds to hold this cycle without faulting them (e.g. the drill's abort).
        """
        cfg = self.config
        q0 = state.q
        nonfinite = ~(torch.isfinite(q_new).all(-1) & torch.isfinite(u).all(-1))
        if cfg.on_bad_input == "raise" and not cfg.capturable and bool(nonfinite.any()):
            log.warning("non-finite virtual state in worlds %s: holding them", torch.nonzero(nonfinite)[:, 0].tolist())
        fault = state.fault | nonfinite
        held = fault if hold is None else fault | hold
        q_new = torch.where(held[:, None], q0, q_new)
        u = torch.where(held[:, None], 0.0, u)
        if first is not None:  # first: they may alias the state (the jacobian mapping's twist is state.u)
            state.T_base_tcp.copy_(first["T"])
            state.twist.copy_(first["twist"])
            state.F_ctrl.copy_(first["F_ctrl"])
        state.F_net.copy_(torch.where(held[:, None], 0.0, F_net))
        state.qd.copy_((q_new - q0) / cfg.cycle)
        state.q.copy_(q_new)
        state.u.copy_(u)
        state.has_prev.copy_(~held)
        state.limited.copy_(limited & ~held)
        state.fault.copy_(fault)
        state.steps += 1
        self._pd_reset.zero_()
        return state.q.clone()

    # -- input checks --------------------------------------------------------------------------------
    def check_inputs(self, state: ComplianceState, **named: torch.Tensor) -> torch.Tensor:
        """Worlds with non-finite inputs (or a non-rigid pose); raises in ``on_bad_input="raise"`` mode.

        Args:
            state: The state (its ``fault`` is updated in place in ``"hold"`` mode).
            named: Batched inputs by name; ``(B, 4, 4)`` entries are also checked for a rigid transform.

        Returns:
            ``(B,)`` bool of worlds with bad input in this call.
        """
        bad = torch.zeros(self.n_envs, dtype=torch.bool, device=self.device.torch)
        why = {}
        for name, t in named.items():
            b = ~torch.isfinite(t).reshape(self.n_envs, -1).all(-1)
            if t.shape[1:] == (4, 4):
                R = torch.nan_to_num(t[:, :3, :3])
                ortho = (mm(R.mT, R) - torch.eye(3, dtype=t.dtype, device=t.device)).abs().amax((-1, -2))
                row = (torch.nan_to_num(t[:, 3]) - self._eye4[3]).abs().amax(-1)
                b = b | (ortho > 1e-5) | (row > 1e-9)
            why[name] = b
            bad = bad | b
        if self.config.on_bad_input == "raise":
            for name, b in why.items():
                if bool(b.any()):
                    i = int(torch.nonzero(b)[0])
                    what = "a rigid transform (orthonormal R, last row 0 0 0 1)" if named[name].ndim == 3 else "finite"
                    raise ValueError(f"{name}[{i}] must be {what}, got {named[name][i].tolist()}")
        else:
            state.fault |= bad
        return bad

    # -- the step ------------------------------------------------------------------------------------
    def step(self, state: ComplianceState, X_d, F_sens, F_d=None) -> torch.Tensor:
        """One control cycle for all worlds; updates ``state`` in place.

        Args:
            state: From :meth:`reset`.
            X_d: Desired tcp pose ``T_base_target`` ``(B, 4, 4)`` or ``(4, 4)``.
            F_sens: Measured wrench on the tool at the tcp ``(B, 6)`` or ``(6,)`` (``wrench_frame`` axes).
            F_d: Desired wrench of the tool on the environment ``(B, 6)``/``(6,)``; ``None`` = 0.
                Both wrenches are held over the cycle in their own frame (zero-order hold).

        Returns:
            ``q_cmd`` ``(B, 6)`` (rad): within position limits, steps within speed limits; held for faulted
            worlds (never NaN).

        Raises:
            ValueError: bad shapes; non-finite or non-rigid inputs when ``on_bad_input="raise"``.
        """
        cfg = self.config
        if self._fused is not None:
            return self._step_fused(state, X_d, F_sens, F_d)
        X_d = self.batch(X_d, "X_d", (4, 4))
        F_sens = self.batch(F_sens, "F_sens", (6,))
        F_d = torch.zeros_like(F_sens) if F_d is None else self.batch(F_d, "F_d", (6,))
        bad = self.check_inputs(state, X_d=X_d, F_sens=F_sens, F_d=F_d)
        if cfg.on_bad_input == "hold":  # keep the arithmetic finite; these worlds are held below
            X_d = torch.where(bad[:, None, None], self._eye4, X_d)
            F_sens = torch.where(bad[:, None], 0.0, F_sens)
            F_d = torch.where(bad[:, None], 0.0, F_d)
        cyc = self.begin_cycle(state, X_d, F_sens, F_d)
        q0 = state.q
        q, u = q0, state.u
        for _ in range(cfg.iterations):
            q, u = self.integrate(lambda x, v: self.derivative(cyc, x, v), q, u, cfg.dt)
        q_new, limited = self.limit_command(q0, q)
        u = self.mapping.settle(self, q0, q_new, u, limited, cyc.first["J"])
        return self.commit(state, q_new, u, limited, cyc.first["F_net"], cyc.first)

    def _staged(self, x, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """``x`` ready to be copied into a ``(B, *shape)`` staging buffer.

        Tensors of that shape (or ``shape``) as they are (the copy converts dtype and device), anything else
        through :meth:`batch`.
        """
        if isinstance(x, torch.Tensor) and (x.shape == shape or x.shape == (self.n_envs, *shape)):
            return x
        return self.batch(x, name, shape)

    def _step_fused(self, state: ComplianceState, X_d, F_sens, F_d) -> torch.Tensor:
        """The step as one fused kernel launch (``backend`` ``"kernel"``, or ``"auto"`` with one world)."""
        k = self._fused
        X_d = self._staged(X_d, "X_d", (4, 4))
        F_sens = self._staged(F_sens, "F_sens", (6,))
        F_d = None if F_d is None else self._staged(F_d, "F_d", (6,))
        flags = k(state, X_d, F_sens, F_d)
        if flags & (BAD_X_D | BAD_F_SENS | BAD_F_D):
            per = k.bad_flags()
            for name, bit, t in (("X_d", BAD_X_D, X_d), ("F_sens", BAD_F_SENS, F_sens), ("F_d", BAD_F_D, F_d)):
                hit = np.nonzero(per & bit)[0]
                if hit.size:
                    i = int(hit[0])
                    t = t.expand(self.n_envs, *t.shape[-2 if bit == BAD_X_D else -1 :])
                    what = "a rigid transform (orthonormal R, last row 0 0 0 1)" if bit == BAD_X_D else "finite"
                    raise ValueError(f"{name}[{i}] must be {what}, got {t[i].tolist()}")
        if flags & NONFINITE and not self.config.capturable:
            bad = np.nonzero(k.bad_flags() & NONFINITE)[0].tolist()
            log.warning("non-finite virtual state in worlds %s: holding them", bad)
        return k.q_cmd.clone()
