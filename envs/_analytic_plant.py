"""The ``analytic`` plant: the §3.3 contact model along the contact normal, driven by the commanded tcp.

A thin layer on the one contact model of :mod:`controllers` (``ContactParams``, ``DiscreteLTI``, the
adjusted model of Eq 3.35–3.37). The position-controlled arm moves its tcp ``x_r`` (along the contact
normal, positive into the surface) after the commanded position ``x_cmd`` through the joint-servo lag;
the tcp drives the sensor spring–damper ``K_s, b_s`` onto the environment mass ``m_e`` on its spring–damper
``K_e, b_e`` (Eq 3.35). States ``[x_r, v_r, x_e, v_e]``::

    ẍ_r = ω² (x_cmd − x_r) − 2 ζ ω ẋ_r                                   (servo, PT2)
    m_e ẍ_e = −K_e x_e − b_e ẋ_e + K_s (x_r − x_e) + b_s (ẋ_r − ẋ_e)      (Eq 3.35)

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
from controllers import ContactParams, DiscreteLTI, StateSpace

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


def plant_state_space(p: ContactParams, servo_omega: float, servo_zeta: float, contact: bool = True) -> StateSpace:
    """Continuous state space of servo + sensor + environment, input ``x_cmd``.

    Args:
        p: Sensor/environment parameters (batch shape ``S``); the robot fields are ignored.
        servo_omega: Servo bandwidth ``ω`` (rad/s).
        servo_zeta: Servo damping ratio ``ζ``.
        contact: In contact (``c = 1``) or free (``c = 0``).

    Returns:
        :class:`controllers.StateSpace` with states ``[x_r, v_r, x_e, v_e]``, outputs ``[x_r, x_e, F_s]``
        (``F_s = c K_s (x_r − x_e)``), ``A (*S, 4, 4)``, ``B (*S, 4, 1)``, ``C (*S, 3, 4)``.
    """
    shape = p.batch_shape
    c = 1.0 if contact else 0.0
    A = np.zeros((*shape, 4, 4))
    B = np.zeros((*shape, 4, 1))
    A[..., 0, 1] = 1.0
    A[..., 1, 0] = -(servo_omega**2)
    A[..., 1, 1] = -2.0 * servo_zeta * servo_omega
    B[..., 1, 0] = servo_omega**2
    A[..., 2, 3] = 1.0
    A[..., 3, 0] = c * p.K_s / p.m_e
    A[..., 3, 1] = c * p.b_s / p.m_e
    A[..., 3, 2] = -(p.K_e + c * p.K_s) / p.m_e
    A[..., 3, 3] = -(p.b_e + c * p.b_s) / p.m_e
    C = np.zeros((*shape, 3, 4))
    C[..., 0, 0] = 1.0
    C[..., 1, 2] = 1.0
    C[..., 2, 0] = c * p.K_s
    C[..., 2, 2] = -c * p.K_s
    return StateSpace(A, B, C, np.zeros((*shape, 3, 1)))


N_LEVELS = 2048
"""Stiffness levels of the per-episode draw: log-uniform over the configured range (0.2 % apart over 1e3–1e7)."""


@lru_cache(maxsize=16)
def _table(key: tuple, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretizations at the stiffness levels of a config (cached: envs are built often)."""
    cfg = ContactEnvConfig.from_dict({k: dict(v) for k, v in key})
    lo, hi = cfg.environment.stiffness
    K = np.geomspace(lo, hi, N_LEVELS) if hi > lo else np.array([lo])
    sv = cfg.servo
    lti = DiscreteLTI(plant_state_space(contact_params(cfg, K), sv.omega, sv.zeta), h, "foh")
    return K, lti.Phi, np.stack([lti.G1[..., 0], lti.G2[..., 0]], -2)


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
        self.Phi = torch.zeros(n_envs, 4, 4, **tk)
        self.G = torch.zeros(n_envs, 2, 4, **tk)  # FOH: [Γ1, Γ2]
        self.x = torch.zeros(n_envs, 4, **tk)
        self.u_prev = torch.zeros(n_envs, **tk)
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
        sv = self.cfg.servo
        lti = DiscreteLTI(plant_state_space(contact_params(self.cfg, Ke), sv.omega, sv.zeta), self.h, "foh")
        self.Phi[ids] = torch.as_tensor(lti.Phi, dtype=self.dtype).to(self.device)
        G = np.stack([lti.G1[..., 0], lti.G2[..., 0]], -2)
        self.G[ids] = torch.as_tensor(G, dtype=self.dtype).to(self.device)
        self.K_e[ids] = env_stiffness.to(self.dtype)

    def reset(self, mask: torch.Tensor) -> None:
        """Worlds in ``mask`` start at rest, touching the surface with zero force."""
        self.x.masked_fill_(mask[:, None], 0.0)
        self.u_prev.masked_fill_(mask, 0.0)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Named views of the state (metres, m/s)."""
        return {"x_r": self.x[:, 0], "v_r": self.x[:, 1], "x_e": self.x[:, 2], "v_e": self.x[:, 3]}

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

        The servo input moves linearly from the previous command to ``x_cmd`` over the cycle (the RSI fine
        interpolation; exact first-order hold at the sensor samples).

        Args:
            x_cmd: Commanded tcp position along the normal, relative to the initial surface (m) ``(B,)``.
            out: Sensor-spring force ``F_s`` at the end of each sample (N).
            ctrl_state: Unused (the 6-DOF plant reads the joint command from it).
        """
        x, n = self.x, self.n_sub
        du = ((x_cmd - self.u_prev) / n)[:, None]
        G1, G2 = self.G[:, 0], self.G[:, 1]
        for j in range(n):
            u = self.u_prev[:, None] + j * du
            x = mv(self.Phi, x) + G1 * u + G2 * du
            out[:, j, 0] = self.K_s * (x[:, 0] - x[:, 2])
        self.x.copy_(x)
        self.u_prev.copy_(x_cmd)


def _freeze(d):
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in d.items())
