"""The 1-DOF robot–sensor–environment 3-mass contact model of THESIS_MAP §3.3 (Eq 3.18–3.37).

One model, used by the stability analysis, the controller's contact tests and the ``analytic`` plant of
the environments. Everything is batched: every parameter of :class:`ContactParams` may be an array and
they broadcast to one ``batch_shape``; polynomials carry their coefficients in the last axis, highest
power first (the :func:`numpy.polyval` convention), so ``D6`` has shape ``(*batch_shape, 7)``.

Model (Eq 3.18–3.20), positions ``x_r`` (virtual robot), ``x_s`` (sensor), ``x_e`` (environment)::

    m_r ẍ_r = -K_r (x_r - x_s) - b_r (ẋ_r - ẋ_s) - b_1 ẋ_r + F
    m_s ẍ_s = -K_r (x_s - x_r) - K_s (x_s - x_e) - b_r (ẋ_s - ẋ_r) - b_s (ẋ_s - ẋ_e)
    m_e ẍ_e = -K_e x_e - K_s (x_e - x_s) - b_e ẋ_e - b_s (ẋ_e - ẋ_s)

Sensor reading ``F_s = K_s (x_s - x_e)`` (Eq 3.31), P force law ``F = K_f (F_d - F_s)`` (Eq 3.32).

The adjusted model (Eq 3.35–3.37) drives a massless sensor spring/damper with the robot position ``x_r``.
Eq 3.37 as printed has ``m_s`` in its denominator; substituting Eq 3.36 into ``K_s (X_e - X_r)`` gives
``m_e`` there (the adjusted model has no sensor mass), which is what :func:`adjusted_transfer_functions`
implements and what the tests check against a direct integration of Eq 3.35.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

__all__ = [
    "CONTACT_STATES",
    "CONTACT_OUTPUTS",
    "BatchedTF",
    "ContactParams",
    "ContactPolynomials",
    "ContactTrajectory",
    "DiscreteLTI",
    "StateSpace",
    "adjusted_state_space",
    "adjusted_transfer_functions",
    "closed_loop_tf",
    "contact_polynomials",
    "contact_state_space",
    "contact_transfer_functions",
    "environment_simulator",
    "open_loop_tf",
    "poly_roots",
    "simulate_contact",
]

log = logging.getLogger(__name__)

CONTACT_STATES = ("x_r", "x_s", "x_e", "v_r", "v_s", "v_e")
CONTACT_OUTPUTS = ("x_r", "x_s", "x_e", "F_s")
_FIELDS = ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")
_POSITIVE = ("m_r", "m_s", "m_e", "K_s")


# --------------------------------------------------------------------------------------------- helpers
def _polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched polynomial product; coefficients in the last axis, highest power first."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n, m = a.shape[-1], b.shape[-1]
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    out = np.zeros((*shape, n + m - 1))
    for j in range(m):
        out[..., j : j + n] += a * b[..., j : j + 1]
    return out


def _polyadd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched polynomial sum (the shorter one is padded at the high-power end)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(a.shape[-1], b.shape[-1])
    pad = lambda x: np.concatenate([np.zeros((*x.shape[:-1], n - x.shape[-1])), x], -1)  # noqa: E731
    return pad(a) + pad(b)


def _polyval(c: np.ndarray, s: Any) -> np.ndarray:
    """Batched Horner evaluation of ``c`` (..., n) at ``s`` (broadcast against the batch)."""
    c = np.asarray(c)
    out = np.zeros(np.broadcast_shapes(c.shape[:-1], np.shape(s)), dtype=np.result_type(c, s))
    for k in range(c.shape[-1]):
        out = out * s + c[..., k]
    return out


def poly_roots(c: np.ndarray) -> np.ndarray:
    """Roots of batched polynomials by the eigenvalues of a frequency-scaled companion matrix.

    Args:
        c: Coefficients ``(..., n + 1)``, highest power first; the leading coefficient must be non-zero
            for every batch element (the degree is ``n`` for all of them).

    Returns:
        Complex roots ``(..., n)``, ascending by real part.

    Raises:
        ValueError: if ``c`` has fewer than 2 coefficients or a zero / non-finite leading coefficient.
    """
    c = np.asarray(c, float)
    if c.ndim < 1 or c.shape[-1] < 2:
        raise ValueError(f"c has shape {c.shape}: expected (..., n + 1) with n >= 1 coefficients")
    if not np.all(np.isfinite(c)) or np.any(c[..., 0] == 0):
        raise ValueError("c: the leading coefficient must be non-zero and all coefficients finite")
    n = c.shape[-1] - 1
    # Scale s = w0 * sigma so the roots cluster around |sigma| ~ 1 (w0 from the coefficient magnitudes).
    last = np.abs(c[..., -1])
    w0 = np.where(last > 0, (last / np.abs(c[..., 0])) ** (1.0 / n), 1.0)
    w0 = np.where(np.isfinite(w0) & (w0 > 0), w0, 1.0)
    powers = np.arange(n, -1, -1)
    cs = c * w0[..., None] ** powers
    cs = cs / cs[..., :1]
    comp = np.zeros((*c.shape[:-1], n, n))
    comp[..., 0, :] = -cs[..., 1:]
    if n > 1:
        comp[..., np.arange(1, n), np.arange(n - 1)] = 1.0
    r = np.linalg.eigvals(comp) * w0[..., None]
    order = np.argsort(r.real + 1e-300, axis=-1, kind="stable")
    return np.take_along_axis(r, order, -1)


class BatchedTF(NamedTuple):
    """A batch of SISO transfer functions ``num(s) / den(s)`` (coefficients highest power first)."""

    num: np.ndarray
    den: np.ndarray

    def __call__(self, s: Any) -> np.ndarray:
        """Evaluate at complex ``s`` (broadcast against the batch)."""
        return _polyval(self.num, s) / _polyval(self.den, s)

    def item(self, index: int | tuple = ()) -> tuple[np.ndarray, np.ndarray]:
        """The ``(num, den)`` pair of one batch element, leading zeros trimmed (for scipy.signal)."""
        num = np.trim_zeros(np.atleast_1d(self.num[index]), "f")
        den = np.trim_zeros(np.atleast_1d(self.den[index]), "f")
        return (num if num.size else np.zeros(1)), den


class StateSpace(NamedTuple):
    """Batched continuous LTI system ``ẋ = A x + B u``, ``y = C x + D u``.

    Shapes ``A (..., n, n)``, ``B (..., n, m)``, ``C (..., p, n)``, ``D (..., p, m)``.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


class ContactPolynomials(NamedTuple):
    """Eq 3.27–3.30: ``D6 (..., 7)``, ``N4 (..., 5)``, ``N3 (..., 4)``, ``N2 (..., 3)``."""

    D6: np.ndarray
    N4: np.ndarray
    N3: np.ndarray
    N2: np.ndarray


# ------------------------------------------------------------------------------------------ parameters
@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Parameters of the 3-mass model, Table 3.1 (SI units: kg, N/m, N·s/m).

    Every field may be a scalar or an array; they broadcast to one :attr:`batch_shape`.

    Attributes:
        m_r: Virtual mass of the robot.
        K_r: Virtual stiffness of the robot.
        b_r: Virtual damping of the robot.
        m_s: Mass of the force/torque sensor.
        K_s: Stiffness of the force/torque sensor.
        b_s: Damping of the force/torque sensor.
        m_e: Mass of the environment.
        K_e: Stiffness of the environment.
        b_e: Damping of the environment.
        b_1: Robot damping (to ground).
    """

    m_r: Any
    K_r: Any
    b_r: Any
    m_s: Any
    K_s: Any
    b_s: Any
    m_e: Any
    K_e: Any
    b_e: Any
    b_1: Any = 0.0

    def __post_init__(self) -> None:
        vals = {}
        for f in _FIELDS:
            v = getattr(self, f)
            if hasattr(v, "detach"):  # torch tensor
                v = v.detach().cpu().numpy()
            try:
                v = np.asarray(v, dtype=float)
            except (TypeError, ValueError) as e:
                raise ValueError(f"ContactParams.{f} = {v!r}: expected a real number or array") from e
            if not np.all(np.isfinite(v)):
                raise ValueError(f"ContactParams.{f} = {v!r}: expected finite values")
            lo_ok = np.all(v > 0) if f in _POSITIVE else np.all(v >= 0)
            if not lo_ok:
                raise ValueError(f"ContactParams.{f} = {v!r}: expected values {'> 0' if f in _POSITIVE else '>= 0'}")
            vals[f] = v
        try:
            shape = np.broadcast_shapes(*(v.shape for v in vals.values()))
        except ValueError as e:
            shapes = {f: v.shape for f, v in vals.items()}
            raise ValueError(f"ContactParams fields do not broadcast to one batch shape: {shapes}") from e
        for f, v in vals.items():
            object.__setattr__(self, f, np.broadcast_to(v, shape).copy())

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Common broadcast shape of the parameters."""
        return self.m_r.shape

    def __getitem__(self, index) -> ContactParams:
        """A sub-batch (numpy indexing on the batch dims)."""
        return ContactParams(**{f: getattr(self, f)[index] for f in _FIELDS})

    def replace(self, **changes: Any) -> ContactParams:
        """A copy with some fields changed (re-validated, re-broadcast)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (floats for scalar batches, lists otherwise), e.g. for JSON."""
        return {f: (float(getattr(self, f)) if self.batch_shape == () else getattr(self, f).tolist()) for f in _FIELDS}

    @classmethod
    def stack(cls, params: list[ContactParams]) -> ContactParams:
        """Stack scalar or equally shaped parameter sets along a new leading batch axis."""
        if not params:
            raise ValueError("params is empty: expected at least one ContactParams")
        return cls(**{f: np.stack([getattr(p, f) for p in params]) for f in _FIELDS})

    @classmethod
    def from_impedance(
        cls,
        robot_stiffness: Any,
        robot_omega: Any,
        robot_zeta: Any,
        env_mass: Any,
        env_stiffness: Any,
        env_damping: Any,
        sensor_stiffness: Any = 1.0e7,
        sensor_mass: Any = 0.25,
        sensor_zeta: Any = 0.05,
        b_1: Any = 10.0,
    ) -> ContactParams:
        """Robot impedance as a PT2 of stiffness ``K_r`` (Eq 3.34), sensor from stiffness/mass/damping ratio.

        ``m_r = K_r / ω_r²``, ``b_r = 2 ζ_r K_r / ω_r``; ``b_s = 2 ζ_s sqrt(K_s m_s)``. The sensor defaults
        are representative of an industrial 6-axis F/T sensor (~1e7 N/m axially); they are not thesis
        numbers (Table 3.1 lists the symbols only).
        """
        K_r, w, z = (np.asarray(x, float) for x in (robot_stiffness, robot_omega, robot_zeta))
        if np.any(w <= 0):
            raise ValueError(f"robot_omega = {robot_omega!r}: expected values > 0 rad/s")
        K_s, m_s, z_s = (np.asarray(x, float) for x in (sensor_stiffness, sensor_mass, sensor_zeta))
        return cls(
            m_r=K_r / w**2,
            K_r=K_r,
            b_r=2.0 * z * K_r / w,
            m_s=m_s,
            K_s=K_s,
            b_s=2.0 * z_s * np.sqrt(K_s * m_s),
            m_e=env_mass,
            K_e=env_stiffness,
            b_e=env_damping,
            b_1=b_1,
        )


def environment_simulator(
    n_springs: Any, spring_stiffness: float = 2000.0, spring_damping: float = 20.0, plate_mass: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The "environment simulator" tool of Fig 3.13: ``N`` identical springs in parallel under a plate.

    Args:
        n_springs: Number of springs (>= 1; array for a batch).
        spring_stiffness: Stiffness of one spring [N/m] (representative value; the thesis gives none).
        spring_damping: Damping of one spring [N·s/m].
        plate_mass: Moving mass of the tool's plate [kg].

    Returns:
        ``(m_e, K_e, b_e)`` arrays broadcast to the shape of ``n_springs``.
    """
    n = np.asarray(n_springs, float)
    if np.any(n < 1) or np.any(n != np.round(n)):
        raise ValueError(f"n_springs = {n_springs!r}: expected integers >= 1")
    for name, v in (("spring_stiffness", spring_stiffness), ("spring_damping", spring_damping)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name} = {v!r}: expected a finite number >= 0")
    if not np.isfinite(plate_mass) or plate_mass <= 0:
        raise ValueError(f"plate_mass = {plate_mass!r}: expected a finite number > 0")
    return np.full_like(n, plate_mass), n * spring_stiffness, n * spring_damping


# ------------------------------------------------------------------------------------ transfer functions
def contact_polynomials(p: ContactParams) -> ContactPolynomials:
    """The polynomials of Eq 3.27–3.30 (``X_r/F = N4/D6``, ``X_s/F = N3/D6``, ``X_e/F = N2/D6``).

    Args:
        p: Parameters, batch shape ``S``.

    Returns:
        :class:`ContactPolynomials` with coefficient arrays ``(*S, 7)``, ``(*S, 5)``, ``(*S, 4)``, ``(*S, 3)``.
    """
    st = lambda *cs: np.stack(np.broadcast_arrays(*cs), -1)  # noqa: E731
    a = st(p.m_r, p.b_r + p.b_1, p.K_r)  # m_r s² + (b_r + b_1) s + K_r
    b = st(p.m_s, p.b_r + p.b_s, p.K_r + p.K_s)
    c = st(p.m_e, p.b_e + p.b_s, p.K_e + p.K_s)
    r = st(p.b_r, p.K_r)  # b_r s + K_r
    s = st(p.b_s, p.K_s)  # b_s s + K_s
    D6 = _polyadd(_polymul(_polymul(a, b), c), -_polyadd(_polymul(a, _polymul(s, s)), _polymul(c, _polymul(r, r))))
    N4 = _polyadd(_polymul(b, c), -_polymul(s, s))
    N3 = _polymul(r, c)
    N2 = _polymul(s, r)
    return ContactPolynomials(D6, N4, N3, N2)


def contact_transfer_functions(p: ContactParams) -> dict[str, BatchedTF]:
    """Open-loop transfer functions from the robot force ``F`` (Eq 3.24–3.26, 3.31).

    Returns:
        ``{"x_r": N4/D6, "x_s": N3/D6, "x_e": N2/D6, "F_s": K_s (N3 - N2)/D6}``.
    """
    P = contact_polynomials(p)
    return {
        "x_r": BatchedTF(P.N4, P.D6),
        "x_s": BatchedTF(P.N3, P.D6),
        "x_e": BatchedTF(P.N2, P.D6),
        "F_s": BatchedTF(p.K_s[..., None] * _polyadd(P.N3, -P.N2), P.D6),
    }


def open_loop_tf(p: ContactParams) -> BatchedTF:
    """``G_ol(s) = K_s (N3 - N2) / D6`` (Eq 3.33): sensor force per unit robot force."""
    return contact_transfer_functions(p)["F_s"]


def closed_loop_tf(p: ContactParams, K_f: Any, output: str = "F_s") -> BatchedTF:
    """Closed loop of the P force law ``F = K_f (F_d - F_s)`` from ``F_d`` to ``output``.

    Args:
        p: Parameters, batch shape ``S``.
        K_f: Force gain (dimensionless, >= 0), broadcast against ``S``.
        output: One of ``x_r``, ``x_s``, ``x_e``, ``F_s``.

    Returns:
        ``K_f · N_out / (D6 + K_f K_s (N3 - N2))``.
    """
    tfs = contact_transfer_functions(p)
    if output not in tfs:
        raise ValueError(f"output = {output!r}: expected one of {sorted(tfs)}")
    K_f = _check_gain(K_f, "K_f")
    G = tfs["F_s"]
    k = K_f[..., None]
    den = _polyadd(G.den, k * G.num)
    return BatchedTF(np.broadcast_to(k * tfs[output].num, (*den.shape[:-1], tfs[output].num.shape[-1])), den)


def _check_gain(K: Any, name: str) -> np.ndarray:
    K = np.asarray(K, float)
    if not np.all(np.isfinite(K)) or np.any(K < 0):
        raise ValueError(f"{name} = {K!r}: expected finite values >= 0")
    return K


# ----------------------------------------------------------------------------------------- state space
def contact_state_space(p: ContactParams, K_f: Any = None) -> StateSpace:
    """State-space form of Eq 3.18–3.20, built from the mass/damping/stiffness matrices (not from D6).

    States ``[x_r, x_s, x_e, v_r, v_s, v_e]``, outputs ``[x_r, x_s, x_e, F_s]``. With ``K_f=None`` the
    input is the robot force ``F`` (open loop); otherwise it is the force reference ``F_d`` of the loop
    ``F = K_f (F_d - F_s)`` (Eq 3.32).

    Args:
        p: Parameters, batch shape ``S``.
        K_f: ``None`` or the force gain broadcast against ``S``.

    Returns:
        :class:`StateSpace` with ``A (*S', 6, 6)``, ``B (*S', 6, 1)``, ``C (*S', 4, 6)``, ``D (*S', 4, 1)``.
    """
    shape = p.batch_shape if K_f is None else np.broadcast_shapes(p.batch_shape, np.shape(K_f))
    z = np.zeros(shape)
    bc = lambda x: np.broadcast_to(x, shape)  # noqa: E731
    M = np.stack([bc(p.m_r), bc(p.m_s), bc(p.m_e)], -1)
    Km = _sym3(bc(p.K_r), bc(p.K_s), bc(p.K_e), z)
    Bm = _sym3(bc(p.b_r), bc(p.b_s), bc(p.b_e), bc(p.b_1))
    bin_ = np.zeros((*shape, 3, 1))
    bin_[..., 0, 0] = 1.0
    if K_f is not None:
        k = _check_gain(K_f, "K_f") * bc(p.K_s)
        Km = Km.copy()
        Km[..., 0, 1] += k  # F = K_f F_d - K_f K_s (x_s - x_e)
        Km[..., 0, 2] -= k
        bin_ = bin_ * np.broadcast_to(np.asarray(K_f, float), shape)[..., None, None]
    Minv = 1.0 / M[..., :, None]
    A = np.zeros((*shape, 6, 6))
    A[..., :3, 3:] = np.eye(3)
    A[..., 3:, :3] = -Minv * Km
    A[..., 3:, 3:] = -Minv * Bm
    B = np.zeros((*shape, 6, 1))
    B[..., 3:, :] = Minv * bin_
    C = np.zeros((*shape, 4, 6))
    C[..., 0, 0] = C[..., 1, 1] = C[..., 2, 2] = 1.0
    C[..., 3, 1] = bc(p.K_s)
    C[..., 3, 2] = -bc(p.K_s)
    return StateSpace(A, B, C, np.zeros((*shape, 4, 1)))


def _sym3(k_rs: np.ndarray, k_se: np.ndarray, k_e0: np.ndarray, k_r0: np.ndarray) -> np.ndarray:
    """Chain matrix of springs (or dampers) robot–sensor, sensor–environment, environment–ground, robot–ground."""
    out = np.zeros((*k_rs.shape, 3, 3))
    out[..., 0, 0] = k_rs + k_r0
    out[..., 0, 1] = out[..., 1, 0] = -k_rs
    out[..., 1, 1] = k_rs + k_se
    out[..., 1, 2] = out[..., 2, 1] = -k_se
    out[..., 2, 2] = k_se + k_e0
    return out


def adjusted_transfer_functions(p: ContactParams) -> dict[str, BatchedTF]:
    """The adjusted model with the robot position as input (Eq 3.35–3.37).

    Returns:
        ``{"x_e": (b_s s + K_s) / (m_e s² + (b_s + b_e) s + K_s + K_e),
        "F_s": -K_s (m_e s² + b_e s + K_e) / (m_e s² + (b_s + b_e) s + K_s + K_e)}`` per unit ``X_r``
        (``F_s = K_s (X_e - X_r)`` with the sign of Eq 3.37; a pressing robot reads negative).
    """
    st = lambda *cs: np.stack(np.broadcast_arrays(*cs), -1)  # noqa: E731
    den = st(p.m_e, p.b_s + p.b_e, p.K_s + p.K_e)
    return {
        "x_e": BatchedTF(st(np.zeros_like(p.b_s), p.b_s, p.K_s), den),
        "F_s": BatchedTF(-p.K_s[..., None] * st(p.m_e, p.b_e, p.K_e), den),
    }


def adjusted_state_space(p: ContactParams) -> StateSpace:
    """State space of Eq 3.35 with the robot position ``x_r`` as input.

    The realization is the observable canonical form of ``X_e/X_r`` (Eq 3.36; no input derivative is
    needed, although the damper acts on ``ẋ_r``); the first state is ``x_e``. Outputs are ``[x_e, F_s]``
    with ``F_s = K_s (x_e - x_r)`` (Eq 3.37's sign).
    """
    a1 = (p.b_s + p.b_e) / p.m_e
    a0 = (p.K_s + p.K_e) / p.m_e
    b1, b0 = p.b_s / p.m_e, p.K_s / p.m_e
    shape = p.batch_shape
    A = np.zeros((*shape, 2, 2))
    A[..., 0, 0], A[..., 0, 1], A[..., 1, 0] = -a1, 1.0, -a0
    B = np.stack([b1, b0], -1)[..., None]
    C = np.zeros((*shape, 2, 2))
    C[..., 0, 0] = 1.0
    C[..., 1, 0] = p.K_s
    D = np.zeros((*shape, 2, 1))
    D[..., 1, 0] = -p.K_s
    return StateSpace(A, B, C, D)


# ------------------------------------------------------------------------------------------ simulation
class DiscreteLTI:
    """Exact discretization (ZOH or FOH) of a batched :class:`StateSpace`, stepped with numpy or torch.

    ``x_{k+1} = Φ x_k + Γ1 u_k + Γ2 (u_{k+1} - u_k)`` (``Γ2 = 0`` for ZOH), ``y_k = C x_k + D u_k``.

    Args:
        ss: Continuous system, batch shape ``S``.
        dt: Sample time [s] (> 0).
        hold: ``"zoh"`` (piecewise-constant input) or ``"foh"`` (piecewise-linear input).
    """

    def __init__(self, ss: StateSpace, dt: float, hold: str = "zoh") -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a finite number > 0 seconds")
        if hold not in ("zoh", "foh"):
            raise ValueError(f"hold = {hold!r}: expected 'zoh' or 'foh'")
        A, B = np.asarray(ss.A, float), np.asarray(ss.B, float)
        n, m = A.shape[-1], B.shape[-1]
        M = np.zeros((*A.shape[:-2], n + 2 * m, n + 2 * m))
        M[..., :n, :n] = A * dt
        M[..., :n, n : n + m] = B * dt
        M[..., n : n + m, n + m :] = np.eye(m)
        E = scipy.linalg.expm(M)
        self.dt, self.hold = float(dt), hold
        self.Phi = E[..., :n, :n]
        self.G1 = E[..., :n, n : n + m]
        self.G2 = E[..., :n, n + m :] if hold == "foh" else np.zeros_like(self.G1)
        self.C, self.D = np.asarray(ss.C, float), np.asarray(ss.D, float)

    @property
    def n_states(self) -> int:
        """State dimension."""
        return self.Phi.shape[-1]

    def to_torch(self, device: Any = "cpu", dtype: Any = None) -> DiscreteLTI:
        """A copy whose matrices are torch tensors on ``device`` (for GPU environments)."""
        import torch

        out = object.__new__(DiscreteLTI)
        out.dt, out.hold = self.dt, self.hold
        for k in ("Phi", "G1", "G2", "C", "D"):
            setattr(out, k, torch.as_tensor(getattr(self, k), dtype=dtype or torch.float64, device=device))
        return out

    def step(self, x: Any, u: Any, u_next: Any = None) -> tuple[Any, Any]:
        """One sample: returns ``(x_next, y)``; ``x (..., n)``, ``u (..., m)`` (numpy or torch, same backend)."""
        y = _mv(self.C, x) + _mv(self.D, u)
        x_next = _mv(self.Phi, x) + _mv(self.G1, u)
        if self.hold == "foh":
            if u_next is None:
                raise ValueError("u_next is required for a 'foh' system: the input at the next sample")
            x_next = x_next + _mv(self.G2, u_next - u)
        return x_next, y

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Simulate samples ``u (..., N, m)``; returns states ``(..., N, n)`` and outputs ``(..., N, p)``."""
        u = np.asarray(u, float)
        shape = np.broadcast_shapes(self.Phi.shape[:-2], u.shape[:-2])
        N = u.shape[-2]
        x = (
            np.zeros((*shape, self.n_states))
            if x0 is None
            else np.broadcast_to(np.asarray(x0, float), (*shape, self.n_states))
        )
        X = np.empty((*shape, N, self.n_states))
        Y = np.empty((*shape, N, self.C.shape[-2]))
        u = np.broadcast_to(u, (*shape, N, u.shape[-1]))
        for k in range(N):
            X[..., k, :] = x
            x, Y[..., k, :] = self.step(x, u[..., k, :], u[..., min(k + 1, N - 1), :])
        return X, Y


def _mv(M: Any, v: Any) -> Any:
    """Batched matrix-vector product ``M (..., a, b) @ v (..., b)`` for numpy or torch."""
    return (M @ v[..., None])[..., 0]


class ContactTrajectory(NamedTuple):
    """Result of :func:`simulate_contact`: ``t (N,)``, ``state (..., N, 6)``, ``F_s (..., N)``, ``F (..., N)``."""

    t: np.ndarray
    state: np.ndarray
    F_s: np.ndarray
    F: np.ndarray

    @property
    def x_r(self) -> np.ndarray:
        """Robot position ``(..., N)``."""
        return self.state[..., 0]

    @property
    def x_s(self) -> np.ndarray:
        """Sensor position ``(..., N)``."""
        return self.state[..., 1]

    @property
    def x_e(self) -> np.ndarray:
        """Environment position ``(..., N)``."""
        return self.state[..., 2]


def simulate_contact(
    p: ContactParams,
    t: np.ndarray,
    u: Any,
    K_f: Any = None,
    x0: np.ndarray | None = None,
    hold: str = "foh",
) -> ContactTrajectory:
    """Time-domain simulation of the 3-mass model on a uniform grid (exact ZOH/FOH discretization).

    Args:
        p: Parameters, batch shape ``S``.
        t: Uniform sample times ``(N,)`` [s].
        u: Input samples ``(..., N)`` broadcast against ``S`` (a scalar is a step): the robot force ``F``
            when ``K_f`` is ``None``, else the force reference ``F_d``.
        K_f: ``None`` (open loop) or the force gain.
        x0: Initial state ``(..., 6)`` (default rest at the origin).
        hold: Input interpolation between samples, ``"foh"`` (linear) or ``"zoh"``.

    Returns:
        :class:`ContactTrajectory`; ``F`` is the robot force actually applied.
    """
    t = np.asarray(t, float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t has shape {t.shape}: expected (N,) with N >= 2")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * dt.mean():
        raise ValueError("t: expected uniformly spaced, increasing sample times")
    u = np.asarray(u, float)
    if u.ndim == 0 or u.shape[-1] != t.size:
        u = np.broadcast_to(u[..., None], (*u.shape, t.size))
    if not np.all(np.isfinite(u)):
        raise ValueError("u: expected finite input samples")
    ss = contact_state_space(p, K_f)
    sys = DiscreteLTI(ss, float(dt.mean()), hold)
    X, Y = sys.simulate(u[..., None], x0)
    F_s = Y[..., 3]
    F = u if K_f is None else np.asarray(K_f, float)[..., None] * (u - F_s)
    return ContactTrajectory(t, X, F_s, np.broadcast_to(F, F_s.shape))
