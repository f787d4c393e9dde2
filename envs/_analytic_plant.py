"""The ``analytic`` plant: the §3.3 contact model along the contact normal, driven by the commanded tcp.

A thin layer on the one contact model of :mod:`controllers` (``ContactParams``, ``DiscreteLTI``, the
adjusted model of Eq 3.35–3.37). The position-controlled arm moves its tcp ``x_r`` (along the contact
normal, positive into the surface) after the commanded position ``x_cmd`` through the joint-servo model
(``cfg.servo.model()``, a :class:`controllers.ServoModel`); the tcp drives the sensor spring–damper ``K_s, b_s``
onto the environment mass ``m_e`` on its spring–damper ``K_e, b_e`` (Eq 3.35). States
``[servo states (x_r, v_r, …), x_e, v_e]``::

    ẍ_r = ω² (x_cmd − x_r) − 2 ζ ω ẋ_r                                   (servo, PT2 preset)
    m_e ẍ_e = −K_e x_e − b_e ẋ_e + K_s (x_r − x_e) + b_s (ẋ_r − ẋ_e)      (Eq 3.35)

With a Table 6.2 preset (``"rsi"`` servo) the servo states are the joint model of Eq 6.7 ``[x_r, v_r, v̇_r]``,
driven by the RSI PD of Eq 6.14: at the start of each cycle it samples the reference (the start of the
interpolation, the command of two cycles ago), and its output is held over the cycle (exact ZOH).

The sensor reads its spring, ``F_s = K_s (x_r − x_e)`` (Eq 3.31; the contact force reported everywhere), so
``F_s / x_cmd`` is exactly the adjusted model's ``−F_s/X_r`` of :func:`controllers.adjusted_transfer_functions`
times the servo (a test checks it).

The plant is the linear (bilateral) contact model: a tensile sensor force ``F_s < 0`` means that the real
tool would lift off; the env counts and penalizes it as a *contact loss* instead of switching to a free
flight. (Switching a stiff contact — a ~3 krad/s sensor/plate mode — at the 1 ms sensor samples would pump
energy into spurious bounces; tuned parameters have no contact loss, and there the plant is exact. The
``mujoco`` plant models real separation.)

The plant is discretized exactly by :class:`controllers.DiscreteLTI` with a first-order hold (the RSI fine
interpolator moves the servo input linearly from one command to the next over a cycle). The per-episode
stiffness draw picks one of :data:`N_LEVELS` log-spaced levels whose matrices are precomputed (a device
gather at reset, no host work); pinned stiffnesses (tuning) are discretized on the host once. Stepping is
batched torch on the device.
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np
import torch

from cfw_learn import mv
from controllers import ContactParams, DiscreteLTI, ServoModel, StateSpace

from ._config import ContactEnvConfig

__all__ = ["AnalyticPlant", "contact_params", "plant_state_space"]

log = logging.getLogger(__name__)


def contact_params(cfg: ContactEnvConfig, env_stiffness) -> ContactParams:
    """The sensor and environment of the config as :class:`controllers.ContactParams` (batched over ``K_e``).

    The robot fields (``m_r, K_r, b_r``) are placeholders: the robot here is the position-driven tcp.
    """
    K_e = np.asarray(env_stiffness, float)
    s, e = cfg.sensor, cfg.environment
    return ContactParams(
        m_r=1.0,
        K_r=0.0,
        b_r=0.0,
        m_s=s.mass,
        K_s=s.stiffness,
        b_s=2.0 * s.damping_ratio * np.sqrt(s.stiffness * s.mass),
        m_e=e.mass,
        K_e=K_e,
        b_e=2.0 * e.damping_ratio * np.sqrt(K_e * e.mass),
    )


def plant_state_space(p: ContactParams, servo: ServoModel, contact: bool = True) -> StateSpace:
    """Continuous state space of servo + sensor + environment.

    Args:
        p: Sensor/environment parameters (batch shape ``S``); the robot fields are ignored.
        servo: The joint-servo model (``pt2``: input ``x_cmd``; ``rsi``: input the held PD output).
        contact: In contact (``c = 1``) or free (``c = 0``).

    Returns:
        :class:`controllers.StateSpace` with states ``[servo states, x_e, v_e]`` (the servo's first two are
        ``x_r, v_r``), outputs ``[x_r, x_e, F_s]`` (``F_s = c K_s (x_r − x_e)``); ``n = servo.n_states + 2``.
    """
    if servo.kind not in ("pt2", "rsi") or servo.batch_shape != ():
        raise ValueError(f"servo = {servo.label!r}: expected one unbatched 'pt2' or 'rsi' ServoModel")
    shape = p.batch_shape
    c = 1.0 if contact else 0.0
    As, Bs, _ = servo.state_space()
    ns = As.shape[-1]
    n = ns + 2
    ie, iv = ns, ns + 1
    A = np.zeros((*shape, n, n))
    B = np.zeros((*shape, n, 1))
    A[..., :ns, :ns] = As
    B[..., :ns, :] = Bs
    A[..., ie, iv] = 1.0
    A[..., iv, 0] = c * p.K_s / p.m_e
    A[..., iv, 1] = c * p.b_s / p.m_e
    A[..., iv, ie] = -(p.K_e + c * p.K_s) / p.m_e
    A[..., iv, iv] = -(p.b_e + c * p.b_s) / p.m_e
    C = np.zeros((*shape, 3, n))
    C[..., 0, 0] = 1.0
    C[..., 1, ie] = 1.0
    C[..., 2, 0] = c * p.K_s
    C[..., 2, ie] = -c * p.K_s
    return StateSpace(A, B, C, np.zeros((*shape, 3, 1)))


def _discretize(cfg: ContactEnvConfig, K: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Φ (S, n, n), [Γ1, Γ2] (S, 2, n))`` of the plant at the sample time ``h``.

    FOH for a PT2 (the interpolated command), ZOH for an RSI servo (its PD output is held; ``Γ2 = 0``).
    """
    servo = cfg.servo.model()
    hold = "zoh" if servo.kind == "rsi" else "foh"
    lti = DiscreteLTI(plant_state_space(contact_params(cfg, K), servo), h, hold)
    return lti.Phi, np.stack([lti.G1[..., 0], lti.G2[..., 0]], -2)


N_LEVELS = 2048
"""Stiffness levels of the per-episode draw: log-uniform over the configured range (0.2 % apart over 1e3–1e7)."""


@lru_cache(maxsize=16)
def _table(key: tuple, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretizations at the stiffness levels of a config (cached: envs are built often)."""
    cfg = ContactEnvConfig.from_dict({k: dict(v) for k, v in key})
    lo, hi = cfg.environment.stiffness
    K = np.geomspace(lo, hi, N_LEVELS) if hi > lo else np.array([lo])
    Phi, G = _discretize(cfg, K, h)
    return K, Phi, G


class AnalyticPlant:
    """Batched analytic plant on the device (see the module docstring).

    Args:
        cfg: Environment config (sensor, servo, environment mass/damping, cycle, sensor rate).
        n_envs: Number of worlds ``B``.
        device: torch device.
        dtype: torch dtype (float64: 20 N on 1e7 N/m is a 2 µm deflection).
    """

    channels = 1
    """Force channels per sample: the normal force only."""

    def __init__(self, cfg: ContactEnvConfig, n_envs: int, device: torch.device, dtype=torch.float64):
        self.cfg, self.n_envs, self.device, self.dtype = cfg, n_envs, device, dtype
        self.n_sub = cfg.substeps
        self.h = cfg.cycle / self.n_sub
        tk = {"dtype": dtype, "device": device}
        servo = cfg.servo.model()
        self.ns = servo.n_states  # the servo states come first; then x_e, v_e
        n = self.ns + 2
        self.rsi = servo.kind == "rsi"
        a0, a1 = servo.pd_coefficients(cfg.cycle) if self.rsi else (0.0, 0.0)
        self._pd = (float(a0), float(a1))
        self.Phi = torch.zeros(n_envs, n, n, **tk)
        self.G = torch.zeros(n_envs, 2, n, **tk)  # [Γ1, Γ2] (Γ2 = 0 for the held RSI output)
        self.x = torch.zeros(n_envs, n, **tk)
        self.u_prev = torch.zeros(n_envs, **tk)
        self.e_prev = torch.zeros(n_envs, **tk)  # RSI PD: the error of the previous cycle
        self.x0 = torch.zeros(n_envs, **tk)  # the environment's rest position (moves at material changes)
        self.K_s = float(cfg.sensor.stiffness)
        self.K_e = torch.zeros(n_envs, **tk)
        key = (
            ("sensor", cfg.sensor.to_dict()),
            ("servo", cfg.servo.to_dict()),
            ("environment", cfg.environment.to_dict()),
        )
        K, Phi, G = _table(tuple((k, _freeze(v)) for k, v in key), self.h)
        self.levels = torch.as_tensor(K, **tk)
        self._Phi_levels = torch.as_tensor(Phi, **tk)
        self._G_levels = torch.as_tensor(G, **tk)

    def configure_levels(self, index: torch.Tensor, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` take stiffness level ``index (B,)`` (a device gather: no host work)."""
        self.Phi.copy_(torch.where(mask[:, None, None], self._Phi_levels[index], self.Phi))
        self.G.copy_(torch.where(mask[:, None, None], self._G_levels[index], self.G))
        self.K_e.copy_(torch.where(mask, self.levels[index], self.K_e))

    def configure(self, env_stiffness: torch.Tensor, ids: torch.Tensor) -> None:
        """Rebuild the discrete matrices of worlds ``ids`` for stiffnesses ``env_stiffness`` ``(len(ids),)``.

        Host work (one exact discretization per world, batched): done at reset only, and skipped for worlds
        whose stiffness did not change.
        """
        if ids.numel() == 0:
            return
        new = self.K_e[ids] != env_stiffness
        if not bool(new.any()):
            return
        ids, env_stiffness = ids[new], env_stiffness[new]
        Ke = env_stiffness.detach().cpu().numpy().astype(float)
        Phi, G = _discretize(self.cfg, Ke, self.h)
        self.Phi[ids] = torch.as_tensor(Phi, dtype=self.dtype).to(self.device)
        self.G[ids] = torch.as_tensor(G, dtype=self.dtype).to(self.device)
        self.K_e[ids] = env_stiffness.to(self.dtype)

    def reset(self, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` start at rest, touching the surface with zero force."""
        self.x.masked_fill_(mask[:, None], 0.0)
        self.u_prev.masked_fill_(mask, 0.0)
        self.e_prev.masked_fill_(mask, 0.0)
        self.x0.masked_fill_(mask, 0.0)

    def switch(self, index: torch.Tensor, mask: torch.Tensor) -> None:
        """A material change in the worlds of ``mask``: stiffness level ``index (B,)``, the force continuous.

        The states are kept relative to the environment's rest position ``x0`` (servo, sensor and environment are
        shift-invariant), so the change moves ``x0`` by ``δ = x_e (1 − K_old / K_new)`` — the new material carries
        ``K_new (x_e − δ) = K_old x_e`` — and swaps in the new level's matrices (a device gather, no host work).
        """
        ie = self.ns
        K_new = self.levels[index]
        d = torch.where(mask, self.x[:, ie] * (1.0 - self.K_e / K_new), 0.0)
        self.x[:, 0] -= d
        self.x[:, ie] -= d
        self.u_prev -= d
        self.x0 += d
        self.configure_levels(index, mask)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Named views of the state (metres, m/s; positions from the initial surface)."""
        ie, x0 = self.ns, self.x0
        return {"x_r": self.x[:, 0] + x0, "v_r": self.x[:, 1], "x_e": self.x[:, ie] + x0, "v_e": self.x[:, ie + 1]}

    @staticmethod
    def normal_force(samples: torch.Tensor) -> torch.Tensor:
        """Contact force along the normal ``(B, n)`` of force samples ``(B, n, 1)``."""
        return samples[..., 0]

    @staticmethod
    def normal_measurement(measured: torch.Tensor) -> torch.Tensor:
        """Measured contact force ``(B,)`` of the sensor output ``(B, 1)``."""
        return measured[:, 0]

    def step(self, x_cmd: torch.Tensor, out: torch.Tensor, ctrl_state=None) -> None:
        """Advance one control cycle; write the force samples into ``out (B, n_sub, 1)``.

        PT2: the servo input moves linearly from the previous command to ``x_cmd`` over the cycle (the RSI fine
        interpolation; exact first-order hold at the sensor samples). RSI servo: its PD samples the reference at
        the start of the cycle (the previous command) and its output is held over the cycle.

        Args:
            x_cmd: Commanded tcp position along the normal, relative to the initial surface (m) ``(B,)``.
            out: Sensor-spring force ``F_s`` at the end of each sample (N).
            ctrl_state: Unused (the 6-DOF plant reads the joint command from it).
        """
        x, n = self.x, self.n_sub
        x_cmd = x_cmd - self.x0  # relative to the environment's rest position (0 without material changes)
        G1, G2 = self.G[:, 0], self.G[:, 1]
        if self.rsi:  # u_k = a0 e_k + a1 e_{k−1}, e_k = r(t_k) − x_r(t_k), held over the cycle
            e = self.u_prev - x[:, 0]
            u_hold = (self._pd[0] * e + self._pd[1] * self.e_prev)[:, None]
            self.e_prev.copy_(e)
        du = ((x_cmd - self.u_prev) / n)[:, None]
        ie = self.ns
        for j in range(n):
            if self.rsi:
                x = mv(self.Phi, x) + G1 * u_hold
            else:
                u = self.u_prev[:, None] + j * du
                x = mv(self.Phi, x) + G1 * u + G2 * du
            out[:, j, 0] = self.K_s * (x[:, 0] - x[:, ie])
        self.x.copy_(x)
        self.u_prev.copy_(x_cmd)


def _freeze(d):
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items())
