"""The force loop as the KR10 runs it: sampled every cycle, delayed by the interpolator, lagged by the servos.

The analysis of §3.3 (:func:`controllers.kf_max` on ``ContactParams`` alone) treats the force law as
continuous. On the robot it runs once per RSI cycle ``T`` (4 ms), its command reaches the joints through the
fine interpolator one cycle later, and the joint servos of §6.2.3 lag behind the command. A
:class:`SampledLoop` describes that implementation; this module lifts it to an exact one-cycle map
``z⁺ = A(K) z + b F_d`` and finds its stable gains from the eigenvalues of ``A`` (z-plane).

Two structures (``SampledLoop.structure``):

* ``"adjusted"`` (default) — the normal axis of the :class:`~controllers.ComplianceController` in contact
  (Fig 3.12 with the controller in it): ``F_net = F_d − F_s − b ẋ − K_r x`` (``K_r`` dropped with force
  substitution), PD ``F_ctrl = K_f F_net + k_d ΔF_net / T`` (the derivative formed once per cycle) on the
  virtual mass ``m``, integrated like the controller (semi-implicit Euler or RK4, ``iterations`` virtual steps
  of ``dt`` per cycle). Its position command → hold/delay → :class:`~controllers.ServoModel` → tcp ``x_r``,
  which presses the massless sensor spring–damper ``K_s, b_s`` onto the environment ``m_e, K_e, b_e``
  (Eq 3.35); the sensor reads ``F_s = K_s (x_r − x_e)``, optionally low-passed at the sensor rate, and the
  controller sees the last sample of the cycle. From :class:`~controllers.ContactParams`: ``m = m_r``,
  ``b = b_r + b_1``, ``K_r``, ``K_s``, ``b_s``, ``m_e``, ``K_e``, ``b_e`` (``m_s`` is not used). The continuous
  limit of this loop is :func:`controllers.adjusted_loop_tf` (Eq 3.35–3.37).
* ``"three_mass"`` — the thesis's P force law ``F = K_f (F_d − F_s)`` (Eq 3.32) computed every cycle and
  held (or interpolated) into the continuous 3-mass model of Eq 3.18–3.20: the continuous analysis with
  sampling added. The robot there is a mass driven by a force, so it has no position command and no servo.

Timing, per cycle ``[t_k, t_{k+1})``: at ``t_k`` the controller reads the measurement and computes command
``c_k``; the servo reference is ``r(t) = c_{k−d}`` (``hold="zoh"``) or moves linearly from ``c_{k−d−1}`` to
``c_{k−d}`` (``hold="linear"``, the RSI fine interpolation), ``d = delay``. An ``"rsi"`` servo samples
``r(t_k)``. ``delay=1, hold="linear"`` is the cell of ``envs`` (the command of cycle ``k`` is interpolated
over cycle ``k + 1``). The plant is discretized exactly (:class:`~controllers.DiscreteLTI`, FOH for a linear
reference, ZOH otherwise) at ``substeps`` sensor samples per cycle.

Stable gains: the spectral radius ``ρ(A(K))`` on a log grid of ``K``, every change of ``ρ < 1`` refined by
bisection (relative ``1e-11``), stability of each interval from the grid; ``K_f,max`` is the end of the
stable interval that starts at the smallest gain. The same scan over the environment stiffness gives
:func:`ke_max`. Everything is batched: parameters of ``ContactParams``, of the servo and ``kd`` broadcast.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import scipy.signal

from ._contact_model import ContactParams, DiscreteLTI, StateSpace, adjusted_state_space, contact_state_space
from ._servo import ServoModel

__all__ = [
    "LOOP_STRUCTURES",
    "LoopPlant",
    "SampledLoop",
    "ke_max",
    "sampled_gain_margin",
    "sampled_loop_matrices",
    "sampled_poles",
    "sampled_step_response",
]

LOOP_STRUCTURES = ("adjusted", "three_mass")
HOLDS = ("linear", "zoh")
LOOP_INTEGRATORS = ("semi_implicit_euler", "rk4")
CONTACTS = ("sensor", "spring")
_RTOL = 1e-11


def _finite(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclasses.dataclass(frozen=True, eq=False)
class SampledLoop:
    """How the force loop is implemented in time (see the module docstring).

    Attributes:
        cycle: Control cycle ``T`` (s); RSI: 0.004.
        delay: Whole cycles between computing a command and the end of its interpolation (>= 0).
        hold: ``"linear"`` (RSI fine interpolation) or ``"zoh"`` (the command held over the cycle).
        substeps: Plant/sensor samples per cycle (sensor rate ``substeps / cycle``).
        servo: Joint-servo model between command and tcp (``"adjusted"`` only).
        structure: ``"adjusted"`` or ``"three_mass"``.
        contact: ``"adjusted"`` only: ``"sensor"`` — the sensor spring–damper on the environment mass (Eq 3.35);
            ``"spring"`` — a rigid sensor on a massless spring environment, ``F_s = K_e x_r`` (the limit
            ``K_s → ∞, m_e → 0``; ``m_s, K_s, b_s, m_e, b_e`` unused): the plant of the controller's spring tests
            and the contact demo.
        integrator: Virtual-mass integration of the controller: ``"semi_implicit_euler"`` or ``"rk4"``.
        iterations: Virtual steps per cycle.
        dt_virtual: Virtual step (s); 0 means ``cycle / iterations``.
        force_substitution: Drop the spring along ``F_d`` from the net force (§3.2.1).
        kd: Derivative PD gain ``k_d`` (s); array to batch.
        joint_damping: Velocity damping of the virtual mass (1/s).
        lowpass_cutoff: Butterworth cut-off (Hz) of the F/T signal at the sensor rate; ``None``: no filter.
        lowpass_order: Its order.
    """

    cycle: float = 0.004
    delay: int = 1
    hold: str = "linear"
    substeps: int = 4
    servo: ServoModel = dataclasses.field(default_factory=ServoModel.ideal)
    structure: str = "adjusted"
    contact: str = "sensor"
    integrator: str = "semi_implicit_euler"
    iterations: int = 1
    dt_virtual: float = 0.0
    force_substitution: bool = False
    kd: Any = 0.0
    joint_damping: float = 0.0
    lowpass_cutoff: float | None = None
    lowpass_order: int = 3

    def __post_init__(self) -> None:
        c = "SampledLoop"
        if not (_finite(self.cycle) and self.cycle > 0):
            raise ValueError(f"{c}.cycle = {self.cycle!r}: expected a finite cycle time > 0 s")
        if not (isinstance(self.delay, int) and not isinstance(self.delay, bool) and self.delay >= 0):
            raise ValueError(f"{c}.delay = {self.delay!r}: expected an integer number of cycles >= 0")
        if self.hold not in HOLDS:
            raise ValueError(f"{c}.hold = {self.hold!r}: expected one of {HOLDS}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"{c}.substeps = {self.substeps!r}: expected an integer >= 1")
        if not isinstance(self.servo, ServoModel):
            raise TypeError(f"{c}.servo must be a controllers.ServoModel, got {type(self.servo).__name__}")
        if self.structure not in LOOP_STRUCTURES:
            raise ValueError(f"{c}.structure = {self.structure!r}: expected one of {LOOP_STRUCTURES}")
        if self.structure == "three_mass" and self.servo.kind != "ideal":
            raise ValueError(
                f"{c}.servo = {self.servo.label!r}: the 'three_mass' structure drives the robot mass with a force, "
                "so it has no position command for a servo; use structure='adjusted'"
            )
        if self.contact not in CONTACTS:
            raise ValueError(f"{c}.contact = {self.contact!r}: expected one of {CONTACTS}")
        if self.contact == "spring" and self.structure != "adjusted":
            raise ValueError(f"{c}.contact = 'spring' needs structure='adjusted' (the 3-mass model has its own sensor)")
        if self.integrator not in LOOP_INTEGRATORS:
            raise ValueError(f"{c}.integrator = {self.integrator!r}: expected one of {LOOP_INTEGRATORS}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"{c}.iterations = {self.iterations!r}: expected an integer >= 1")
        if not (_finite(self.dt_virtual) and self.dt_virtual >= 0):
            raise ValueError(f"{c}.dt_virtual = {self.dt_virtual!r}: expected a finite step >= 0 s")
        kd = np.asarray(self.kd, float)
        if not np.all(np.isfinite(kd)) or np.any(kd < 0):
            raise ValueError(f"{c}.kd = {self.kd!r}: expected finite values >= 0 s")
        object.__setattr__(self, "kd", kd)
        if not (_finite(self.joint_damping) and self.joint_damping >= 0):
            raise ValueError(f"{c}.joint_damping = {self.joint_damping!r}: expected a finite value >= 0")
        if self.lowpass_cutoff is not None:
            fs = self.substeps / self.cycle
            if not (_finite(self.lowpass_cutoff) and 0 < self.lowpass_cutoff < fs / 2):
                raise ValueError(
                    f"{c}.lowpass_cutoff = {self.lowpass_cutoff!r}: expected 0 < cutoff < sensor rate / 2 = {fs / 2} Hz"
                )
            if not (isinstance(self.lowpass_order, int) and 1 <= self.lowpass_order <= 8):
                raise ValueError(f"{c}.lowpass_order = {self.lowpass_order!r}: expected an integer 1..8")

    @property
    def dt(self) -> float:
        """Virtual integration step (s)."""
        return self.dt_virtual if self.dt_virtual > 0 else self.cycle / self.iterations

    def replace(self, **changes: Any) -> SampledLoop:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def for_controller(cls, config, servo: ServoModel | None = None, **kw: Any) -> SampledLoop:
        """The loop of a :class:`~controllers.ComplianceConfig`.

        Its cycle, integrator, iterations, virtual step, substitution and joint damping; ``kw`` sets the timing,
        servo and filter fields.
        """
        return cls(
            cycle=config.cycle, integrator=config.integrator, iterations=config.iterations,
            dt_virtual=config.dt_virtual, force_substitution=config.force_substitution,
            joint_damping=config.joint_damping, servo=servo or ServoModel.ideal(), **kw,
        )  # fmt: skip


# ----------------------------------------------------------------------------------------- the lift
class _Lift:
    """Exact one-cycle maps of a flattened batch of loops; state layout in the class docstring of the module.

    The full state is ``[controller (3 | 0), command line (L), rsi (2 | 0), plant, filter, y_meas, F_d]``;
    ``F_d`` is carried as a constant last coordinate, so ``A_full = [[A, b], [0, 1]]``.
    """

    def __init__(self, p: ContactParams, loop: SampledLoop, shape: tuple[int, ...]):
        self.loop, self.shape = loop, shape
        B = int(np.prod(shape)) if shape else 1
        self.B = B
        flat = lambda x: np.broadcast_to(np.asarray(x, float), shape).reshape(B)  # noqa: E731
        T, n = loop.cycle, loop.substeps
        adjusted = loop.structure == "adjusted"
        rsi = loop.servo.kind == "rsi"
        # plant: continuous (A, B, C_y, D_y) with input u (the reference, or the held PD output)
        if adjusted:
            As, Bs, Cs = loop.servo.state_space(shape)
            ns = As.shape[-1]
            As, Bs, Cs = (a.reshape(B, *a.shape[len(shape) :]) for a in (As, Bs, Cs))
            K_e = flat(p.K_e)
            spring = loop.contact == "spring"
            npl = ns + (0 if spring else 2)
            A = np.zeros((B, npl, npl))
            Bm = np.zeros((B, npl, 1))
            Cy = np.zeros((B, 1, npl))
            Dy = np.zeros((B, 1, 1))
            A[:, :ns, :ns] = As
            Bm[:, :ns] = Bs
            if spring:  # F_s = K_e x_r
                if ns:
                    Cy[:, 0, :ns] = K_e[:, None] * Cs[:, 0]
                else:
                    Dy[:, 0, 0] = K_e
            else:  # the adjusted model (Eq 3.35–3.37) driven by x_r; the sensor reads y = K_s (x_r − x_e)
                fields = ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")
                ad = adjusted_state_space(ContactParams(**{f: flat(getattr(p, f)) for f in fields}))
                Ae, Be, Ce, De = ad.A, ad.B[:, :, 0], -ad.C[:, 1], -ad.D[:, 1, 0]  # Eq 3.37's F_s = −y
                ie = ns
                A[:, ie:, ie:] = Ae
                Cy[:, 0, ie:] = Ce
                if ns:
                    A[:, ie:, :ns] = Be[:, :, None] * Cs  # x_r = C_s x_s
                    Cy[:, 0, :ns] = De[:, None] * Cs[:, 0]
                else:
                    Bm[:, ie:, 0] = Be
                    Dy[:, 0, 0] = De
            self.q_row_plant = Cs[:, 0] if ns else None
        else:
            pp = ContactParams(**{f: flat(getattr(p, f)) for f in ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e",
                                                                       "K_e", "b_e", "b_1")})  # fmt: skip
            ss = contact_state_space(pp)
            A, Bm, Cy, Dy = ss.A, ss.B, ss.C[:, 3:4], ss.D[:, 3:4]
            npl = 6
            self.q_row_plant = None
        hold = "zoh" if (rsi or loop.hold == "zoh") else "foh"
        lti = DiscreteLTI(StateSpace(A, Bm, Cy, Dy), T / n, hold)
        # filter
        if loop.lowpass_cutoff is not None:
            bf, af = scipy.signal.butter(loop.lowpass_order, loop.lowpass_cutoff, btype="low", fs=n / T)
            Af, Bf, Cf, Df = scipy.signal.tf2ss(bf, af)
        else:
            Af, Bf, Cf, Df = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
        nf = Af.shape[0]
        d = loop.delay
        L = d + 2 if (loop.hold == "linear") else d + 1
        nc = 3 if adjusted else 0
        nr = 2 if rsi else 0
        idx, o = {}, 0
        for name, size in (("c", nc), ("line", L), ("rsi", nr), ("p", npl), ("f", nf), ("y", 1), ("Fd", 1)):
            idx[name] = slice(o, o + size)
            o += size
        N = o
        self.N, self.idx, self.L, self.nf = N, idx, L, nf
        I = np.eye(N)  # noqa: E741
        e = lambda name, i=0: I[idx[name].start + i]  # noqa: E731
        line = lambda i: e("line", i)  # noqa: E731  (c_{k−i} after the controller update)
        # reference rows (on the state after the controller update)
        if loop.hold == "linear":
            r_start, r_end = line(d + 1), line(d)
        else:
            r_start = r_end = line(d)
        # (1) RSI PD at t_k, then (2) the substeps.
        P = np.broadcast_to(I, (B, N, N)).copy()
        if rsi:
            a0, a1 = loop.servo.pd_coefficients(T, shape)
            a0, a1 = a0.reshape(B), a1.reshape(B)
            q_row = np.zeros((B, N))
            q_row[:, idx["p"]] = np.pad(self.q_row_plant, ((0, 0), (0, npl - self.q_row_plant.shape[1])))
            err = r_start[None] - q_row  # r(t_k) − q(t_k)
            P[:, idx["rsi"].start] = err
            P[:, idx["rsi"].start + 1] = a0[:, None] * err + a1[:, None] * e("rsi", 0)[None]
            u_rows = [np.broadcast_to(e("rsi", 1), (B, N))] * (n + 1)
        else:
            u_rows = [np.broadcast_to(r_start + (j / n) * (r_end - r_start), (B, N)) for j in range(n + 1)]
        ip, jf, iy = idx["p"], idx["f"], idx["y"].start
        Phi, G1, G2 = lti.Phi, lti.G1[..., 0], lti.G2[..., 0]
        for j in range(n):
            S = np.broadcast_to(I, (B, N, N)).copy()
            xp_rows = np.zeros((B, npl, N))
            xp_rows[:, :, ip] = Phi
            xp_rows += G1[:, :, None] * u_rows[j][:, None, :] + G2[:, :, None] * (u_rows[j + 1] - u_rows[j])[:, None, :]
            y_row = np.einsum("bp,bpn->bn", Cy[:, 0], xp_rows) + Dy[:, 0, :1] * u_rows[j + 1]
            S[:, ip] = xp_rows
            if nf:
                f_rows = np.zeros((B, nf, N))
                f_rows[:, :, jf] = Af
                f_rows += Bf[None, :, :1] * y_row[:, None, :]
                S[:, jf] = f_rows
                ym = np.zeros((B, N))
                ym[:, jf] = Cf[0]
                S[:, iy] = ym + Df[0, 0] * y_row
            else:
                S[:, iy] = y_row
            P = S @ P
        self.P = P
        # force output: the true sensor force at the end of the cycle
        c_out = np.zeros((B, N))
        c_out[:, ip] = Cy[:, 0]
        c_out += Dy[:, 0, :1] * u_rows[n]
        self.c_out = c_out
        # controller constants
        self.kd = flat(loop.kd)
        if adjusted:
            self.m = flat(p.m_r)
            self.b = flat(p.b_r) + flat(p.b_1)
            self.ksp = np.zeros(B) if loop.force_substitution else flat(p.K_r)

    # -- the controller update -----------------------------------------------------------------------
    def control(self, k: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """Controller update maps ``(M, N, N)`` for gains ``k (M,)`` of batch elements ``sel (M,)``."""
        loop, idx, N, L = self.loop, self.idx, self.N, self.L
        M = k.shape[0]
        I = np.eye(N)  # noqa: E741
        C = np.broadcast_to(I, (M, N, N)).copy()
        e = lambda name, i=0: I[idx[name].start + i]  # noqa: E731
        Y, FD = e("y"), e("Fd")
        if loop.structure == "three_mass":
            cmd = k[:, None] * (FD - Y)[None]
        else:
            m, b, ksp, kd = self.m[sel], self.b[sel], self.ksp[sel], self.kd[sel]
            X0, V0, FP = (np.broadcast_to(e("c", i), (M, N)) for i in range(3))
            T, dt, c = loop.cycle, loop.dt, loop.joint_damping
            col = lambda a: a[:, None]  # noqa: E731

            def f_net(X, V):
                return FD[None] - Y[None] - col(b) * V - col(ksp) * X

            F0 = f_net(X0, V0)
            D = col(kd / T) * (F0 - FP)

            def acc(X, V):
                return (col(k) * f_net(X, V) + D) / col(m) - c * V

            X, V = X0, V0
            for _ in range(loop.iterations):
                if loop.integrator == "semi_implicit_euler":
                    V = V + dt * acc(X, V)
                    X = X + dt * V
                else:
                    k1x, k1v = V, acc(X, V)
                    k2x, k2v = V + 0.5 * dt * k1v, acc(X + 0.5 * dt * k1x, V + 0.5 * dt * k1v)
                    k3x, k3v = V + 0.5 * dt * k2v, acc(X + 0.5 * dt * k2x, V + 0.5 * dt * k2v)
                    k4x, k4v = V + dt * k3v, acc(X + dt * k3x, V + dt * k3v)
                    X = X + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
                    V = V + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            ic = idx["c"].start
            C[:, ic], C[:, ic + 1], C[:, ic + 2] = X, V, F0
            cmd = X
        il = idx["line"].start
        for i in range(L - 1, 0, -1):
            C[:, il + i] = I[il + i - 1]
        C[:, il] = cmd
        return C

    def full(self, k: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """``A_full (M, N, N)`` at gains ``k`` of elements ``sel``."""
        return self.P[sel] @ self.control(k, sel)

    def closed(self, k: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A (M, n, n), b (M, n))`` without the constant ``F_d`` coordinate."""
        F = self.full(k, sel)
        return F[:, :-1, :-1], F[:, :-1, -1]

    def rho(self, k: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """Spectral radius ``(M,)``."""
        A, _ = self.closed(k, sel)
        with np.errstate(all="ignore"):
            ok = np.isfinite(A).all((-1, -2))
            out = np.full(len(k), np.inf)
            if ok.any():
                out[ok] = np.abs(np.linalg.eigvals(A[ok])).max(-1)
        return out


def _shape(p: ContactParams, loop: SampledLoop, *extra) -> tuple[int, ...]:
    return np.broadcast_shapes(p.batch_shape, loop.servo.batch_shape, np.shape(loop.kd), *extra)


def _check_p(p: ContactParams, loop: SampledLoop) -> None:
    if not isinstance(p, ContactParams):
        raise TypeError(f"p must be controllers.ContactParams, got {type(p).__name__}")
    if not isinstance(loop, SampledLoop):
        raise TypeError(f"loop must be controllers.SampledLoop, got {type(loop).__name__}")


def _gain(K: Any, name: str) -> np.ndarray:
    K = np.asarray(K, float)
    if not np.all(np.isfinite(K)) or np.any(K < 0):
        raise ValueError(f"{name} = {K!r}: expected finite values >= 0")
    return K


# ------------------------------------------------------------------------------------------ public
def sampled_loop_matrices(p: ContactParams, loop: SampledLoop, K_f: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one-cycle closed loop ``z⁺ = A z + b F_d`` and its force row ``c`` (``F_s(t_{k+1}) = c·z_{k+1}``).

    Args:
        p: Parameters, batch shape ``S``.
        loop: The implementation.
        K_f: Force gain (``k_p`` of the controller; ``K_f`` of Eq 3.32 for ``three_mass``), broadcast.

    Returns:
        ``A (*S', n, n)``, ``b (*S', n)``, ``c (*S', n)``; ``S'`` broadcasts ``S``, the servo, ``kd`` and ``K_f``.
        State order: controller ``[x, v, F_net,prev]`` (adjusted), the command line ``c_k, c_{k−1}, …``, the RSI
        PD ``[e_{k−1}, u_k]`` (rsi servo), the plant (servo, then the sensor/environment), the filter, ``y_meas``.
    """
    _check_p(p, loop)
    K = _gain(K_f, "K_f")
    shape = _shape(p, loop, K.shape)
    lift = _Lift(p, loop, shape)
    sel = np.arange(lift.B)
    A, b = lift.closed(np.broadcast_to(K, shape).reshape(-1), sel)
    c = lift.c_out[:, :-1]
    n = A.shape[-1]
    return A.reshape(*shape, n, n), b.reshape(*shape, n), c.reshape(*shape, n)


def sampled_poles(p: ContactParams, loop: SampledLoop, K_f: Any) -> np.ndarray:
    """Closed-loop z-plane poles ``(*S', n)``, by decreasing modulus (see :func:`sampled_loop_matrices`)."""
    A, _, _ = sampled_loop_matrices(p, loop, K_f)
    z = np.linalg.eigvals(A)
    return np.take_along_axis(z, np.argsort(-np.abs(z), -1), -1)


def sampled_step_response(p: ContactParams, loop: SampledLoop, K_f: Any, force: float, steps: int) -> np.ndarray:
    """Sensor force ``(*S', steps)`` at ``t_1 … t_steps`` after a step of ``F_d = force`` at ``t = 0`` from rest.

    The controller's PD derivative starts at zero (no previous net force, as after a reset).
    """
    A, b, c = sampled_loop_matrices(p, loop, K_f)
    if not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"steps = {steps!r}: expected an integer >= 1")
    z = np.zeros(A.shape[:-1])
    if loop.structure == "adjusted":
        z[..., 2] = force  # F_net,prev = F_d: no derivative kick in the first cycle
    out = np.empty((*A.shape[:-2], steps))
    with np.errstate(over="ignore", invalid="ignore"):  # unstable loops diverge, reported as they are
        for k in range(steps):
            z = np.einsum("...ij,...j->...i", A, z) + b * force
            out[..., k] = np.einsum("...i,...i->...", c, z)
    return out


def _scan(rho, B: int, lo: float, hi: float, per_decade: int) -> tuple[np.ndarray, np.ndarray]:
    """Crossings of ``ρ = 1`` on a log grid, refined by bisection.

    Returns ``(boundaries (B, m) inf-padded, stable (B, m + 1))``.
    """
    G = max(2, int(math.ceil(per_decade * math.log10(hi / lo))) + 1)
    grid = np.geomspace(lo, hi, G)
    sel = np.repeat(np.arange(B), G)
    r = rho(np.tile(grid, B), sel).reshape(B, G)
    st = r < 1.0
    ch_b, ch_i = np.nonzero(st[:, 1:] != st[:, :-1])
    a, c = grid[ch_i], grid[ch_i + 1]
    sa = st[ch_b, ch_i]
    for _ in range(int(math.ceil(math.log2(math.log(hi / lo) / _RTOL))) + 2):
        if a.size == 0:
            break
        mid = np.sqrt(a * c)
        sm = rho(mid, ch_b) < 1.0
        same = sm == sa
        a, c = np.where(same, mid, a), np.where(same, c, mid)
        if np.all(c / a - 1 < _RTOL):
            break
    cross = np.sqrt(a * c)
    counts = np.bincount(ch_b, minlength=B)
    m = max(1, int(counts.max()) if counts.size else 1)
    bounds = np.full((B, m), np.inf)
    stable = np.zeros((B, m + 1), bool)
    stable[:, 0] = st[:, 0]
    pos = np.zeros(B, int)
    for b_, k_, s_ in sorted(zip(ch_b.tolist(), cross.tolist(), sa.tolist(), strict=True)):
        bounds[b_, pos[b_]] = k_
        stable[b_, pos[b_] + 1] = not s_
        pos[b_] += 1
    return bounds, stable


def sampled_gain_margin(
    p: ContactParams, loop: SampledLoop, k_range: tuple[float, float] = (1e-6, 1e6), per_decade: int = 16
):
    """Stable force gains of the sampled loop, as a :class:`~controllers.GainMargin` (``K_max`` = ``K_f,max``).

    Args:
        p: Parameters, batch shape ``S``.
        loop: The implementation.
        k_range: Gains scanned (log grid); ``K_max`` is ``inf`` if the loop is stable at the top of it, ``0`` if
            unstable at the bottom.
        per_decade: Grid density; stable or unstable pockets narrower than the spacing can be missed.

    Returns:
        :class:`~controllers.GainMargin` with shape ``S'``; ``omega`` is the angle of the critical pole at
        ``K_max`` over the cycle (rad/s, ``π/T`` when it leaves through ``z = −1``).
    """
    from ._stability import GainMargin

    _check_p(p, loop)
    lo, hi = (float(x) for x in k_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"k_range = {k_range!r}: expected 0 < lo < hi < inf")
    shape = _shape(p, loop)
    lift = _Lift(p, loop, shape)
    bounds, stable = _scan(lift.rho, lift.B, lo, hi, per_decade)
    B, m = bounds.shape
    lost = ~stable
    lost[:, 0] = False
    j = np.where(lost.any(1), lost.argmax(1), m + 1)
    run_ok = stable[:, 0]
    last = np.clip(j - 1, 0, m - 1)
    K_max = np.where(run_ok, np.where(j <= m, bounds[np.arange(B), last], np.inf), 0.0)
    omega = np.full(B, np.nan)
    fin = np.isfinite(K_max) & (K_max > 0)
    if fin.any():
        sel = np.nonzero(fin)[0]
        A, _ = lift.closed(K_max[fin] * (1 + 1e-9), sel)
        z = np.linalg.eigvals(A)
        zc = np.take_along_axis(z, np.abs(z).argmax(-1)[:, None], -1)[:, 0]
        omega[fin] = np.abs(np.angle(zc)) / loop.cycle
    after = np.arange(m + 1)[None, :] > j[:, None]
    conditional = run_ok & np.any(stable & after, 1)
    return GainMargin(
        K_max.reshape(shape), omega.reshape(shape), bounds.reshape(*shape, m), stable.reshape(*shape, m + 1),
        conditional.reshape(shape),
    )  # fmt: skip


def ke_max(
    p: ContactParams,
    loop: SampledLoop,
    K_f: Any = 1.0,
    env_zeta: float | None = None,
    k_range: tuple[float, float] = (10.0, 1e10),
    per_decade: int = 8,
) -> np.ndarray:
    """Largest environment stiffness ``K_e,max`` (N/m) for which the sampled loop is stable at gain ``K_f``.

    Scans ``K_e`` on a log grid from ``k_range[0]`` (``p.K_e`` is replaced), refines the first loss of stability
    by bisection (relative ``1e-11``).

    Args:
        p: Parameters, batch shape ``S`` (``K_e`` is the swept quantity).
        loop: The implementation.
        K_f: Force gain, broadcast.
        env_zeta: Keep the environment damping ratio ``b_e = 2 ζ_e sqrt(K_e m_e)`` at every ``K_e``; ``None``
            keeps ``p.b_e``.
        k_range: ``K_e`` range scanned; ``inf`` where stable at its top, ``0`` where unstable at its bottom.
        per_decade: Grid density of the scan.

    Returns:
        ``K_e,max`` of shape ``S'``.
    """
    _check_p(p, loop)
    K = _gain(K_f, "K_f")
    lo, hi = (float(x) for x in k_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"k_range = {k_range!r}: expected 0 < lo < hi < inf")
    if env_zeta is not None and not (_finite(env_zeta) and env_zeta >= 0):
        raise ValueError(f"env_zeta = {env_zeta!r}: expected a finite damping ratio >= 0")
    shape = _shape(p, loop, K.shape)
    B = int(np.prod(shape)) if shape else 1
    fields = {f: np.broadcast_to(getattr(p, f), shape).reshape(B) for f in
              ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")}  # fmt: skip
    Kf = np.broadcast_to(K, shape).reshape(B)
    servo = loop.servo
    kd = np.broadcast_to(loop.kd, shape).reshape(B)

    def rho(ke: np.ndarray, sel: np.ndarray) -> np.ndarray:
        f = {k: v[sel] for k, v in fields.items()}
        f["K_e"] = ke
        if env_zeta is not None:
            f["b_e"] = 2.0 * env_zeta * np.sqrt(ke * f["m_e"])
        s = servo if servo.kind == "ideal" else servo.index(_servo_index(servo, shape, sel))
        lp = loop.replace(servo=s, kd=kd[sel])
        lift = _Lift(ContactParams(**f), lp, (len(sel),))
        return lift.rho(Kf[sel], np.arange(len(sel)))

    bounds, stable = _scan(rho, B, lo, hi, per_decade)
    first = bounds[:, 0]
    out = np.where(stable[:, 0], first, 0.0)
    return out.reshape(shape)


def _servo_index(servo: ServoModel, shape: tuple[int, ...], sel: np.ndarray):
    """Index into the servo parameters broadcast to ``shape`` and flattened."""
    if servo.batch_shape == ():
        return ()
    full = np.broadcast_to(np.arange(int(np.prod(servo.batch_shape))).reshape(servo.batch_shape), shape).reshape(-1)
    return np.unravel_index(full[sel], servo.batch_shape)


class LoopPlant:
    """The plant of a :class:`SampledLoop` stepped in time by any controller: commands in, sensor forces out.

    The same one-cycle map as the stability analysis without its controller rows: the command line (delay and
    interpolation), the servo, the contact (sensor + environment, or the rigid spring), the filter. A 6-DOF
    controller drives it with its command along the contact normal (e.g. the tcp position of ``q_cmd``, relative
    to the surface) and reads back the filtered force: the controller tests and the contact demo use it, so the
    contact they regulate is the model the stability functions analyse. Batched over ``p`` (numpy, float64).

    Args:
        p: Parameters of the contact (``m_r, K_r, b_r, b_1`` are not used: the controller is outside).
        loop: Timing, servo, contact and filter (``structure="adjusted"``).
    """

    def __init__(self, p: ContactParams, loop: SampledLoop):
        _check_p(p, loop)
        if loop.structure != "adjusted":
            raise ValueError("LoopPlant drives the adjusted structure: a position command into the servo")
        self.shape = _shape(p, loop)
        self._lift = _Lift(p, loop, self.shape)
        self.z = np.zeros((self._lift.B, self._lift.N))

    def reset(self) -> None:
        """At rest, touching the surface with zero force."""
        self.z[:] = 0.0

    def step(self, command) -> tuple[np.ndarray, np.ndarray]:
        """One cycle with the new command ``(B,)`` (m, positive into the surface).

        Returns:
            ``(measured, true)`` ``(B,)``: the (filtered) force the controller reads next cycle and the sensor
            spring force at the end of the cycle (N, positive pressing).
        """
        lift = self._lift
        c = np.broadcast_to(np.asarray(command, float), (lift.B,))
        il, L = lift.idx["line"].start, lift.L
        self.z[:, il + 1 : il + L] = self.z[:, il : il + L - 1].copy()
        self.z[:, il] = c
        self.z = np.einsum("bij,bj->bi", lift.P, self.z)
        return self.z[:, lift.idx["y"].start].copy(), np.einsum("bi,bi->b", lift.c_out, self.z)
