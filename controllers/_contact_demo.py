"""The quick compliance step of ``cfw demo``: force control on spring environments, with the joint servos in.

The KR10 with the drill touches an environment along the tool approach axis and presses with ``F_d`` through the
one :class:`~controllers.ComplianceController` (6-DOF, the fused kernel for one world, torch for several). The
contact is the one model of :mod:`controllers._sampled_loop` stepped in time (:class:`~controllers.LoopPlant`):
the commanded tcp along the normal, interpolated over the next 4 ms cycle, through the joint servos (default:
the thesis's model function, ``t_1%`` 120 ms, 5 %), onto a 1e7 N/m F/T sensor on a 2 kg plate on the
environment spring; the sensor signal low-passed at 90 Hz, read every cycle. The gains of each world come
from :func:`contact_gains`, designed on that same loop: the predicted force step and the simulated one agree
(the demo reports both).

One fixed gain set cannot serve 1e3–1e5 N/m once the servos lag: the stable range of the damping ``b`` starts at
about ``K_e × (servo lag)`` (``K_e,max`` of the former 400 N·s/m set falls from 2.1e5 N/m lag-free to 1.9e4 N/m,
``cfw reproduce fig3.11-sampled``), while ``b / K_e`` is the settling time constant on a soft one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from cfw_learn import Device, atomic_write_json, load_kr10, resolve_device

from ._compliance import ComplianceConfig, ComplianceController, ComplianceGains
from ._contact_model import ContactParams
from ._sampled_loop import LoopPlant, SampledLoop, sampled_step_response
from ._servo import ServoModel
from ._stability import step_info

__all__ = ["Q_TOOL_DOWN", "contact_gains", "contact_loop", "contact_params", "run_contact_demo"]

log = logging.getLogger(__name__)

Q_TOOL_DOWN = (0.0, -math.pi / 2, math.pi / 2, 0.0, math.pi / 2, 0.0)
"""A2 = −90°, A3 = +90°, A5 = +90°: upper arm vertical, tool pointing straight down (``z_tool = −z_base``)."""

_KP, _LATERAL_MASS = 1.0, 5.0
_MASS_GRID = np.array([5.0, 10.0, 20.0, 40.0, 80.0])
_DAMPING_GRID = np.geomspace(20.0, 1e5, 50)


def contact_loop(servo: ServoModel | None = None, cycle: float = 0.004) -> SampledLoop:
    """The demo's loop.

    RK4 controller with substitution, command interpolated over the next cycle, the servo, the sensor on the
    plate, 90 Hz low-pass at 1 kHz (default servo: :meth:`ServoModel.from_spec` 120 ms, 5 %).
    """
    return SampledLoop(
        cycle=cycle, delay=1, hold="linear", substeps=max(1, round(cycle / 0.001)), integrator="rk4",
        force_substitution=True, servo=servo or ServoModel.from_spec(0.120, 0.05), lowpass_cutoff=90.0,
    )  # fmt: skip


def contact_params(env_stiffness, damping: float = 400.0) -> ContactParams:
    """Sensor (1e7 N/m, 0.25 kg, ζ 0.05) on a 2 kg plate on the environment (ζ 0.1); the robot's normal axis."""
    K_e = np.asarray(env_stiffness, float)
    return ContactParams(
        m_r=5.0, K_r=1000.0, b_r=damping, m_s=0.25, K_s=1e7, b_s=2 * 0.05 * math.sqrt(1e7 * 0.25), m_e=2.0,
        K_e=K_e, b_e=2 * 0.1 * np.sqrt(K_e * 2.0),
    )  # fmt: skip


@lru_cache(maxsize=64)
def _design(env_stiffness: float, servo_key: tuple, cycle: float, overshoot: float) -> tuple[float, float]:
    kind, label, params = servo_key
    servo = ServoModel(kind, **dict(params), label=label)
    loop = contact_loop(servo, cycle)
    n = max(100, round(4.0 / cycle))
    m, b = (x.ravel() for x in np.meshgrid(_MASS_GRID, _DAMPING_GRID, indexing="ij"))
    p = contact_params(np.full(m.size, env_stiffness), b).replace(m_r=m)
    y = sampled_step_response(p, loop, _KP, 1.0, n)
    ok = np.all(np.isfinite(y), -1) & (np.abs(y[:, -n // 10 :] - 1.0).max(-1) < 0.01)
    os_ = np.where(ok, y.max(-1) - 1.0, np.inf)
    good = np.nonzero(os_ <= overshoot)[0]
    if good.size == 0:
        raise ValueError(
            f"env_stiffness = {env_stiffness}: no virtual mass in {_MASS_GRID.tolist()} kg with damping in "
            f"[20, 1e5] N·s/m meets {overshoot:.0%} overshoot with {label}"
        )
    t = (np.arange(n) + 1) * cycle
    ts = step_info(t, y[good], final=1.0, band=0.02).settling_time
    i = good[np.argmin(ts)]
    return float(m[i]), float(b[i])


def _servo_key(servo: ServoModel) -> tuple:
    params = tuple(
        (f, float(getattr(servo, f))) for f in ("omega", "zeta", "gain", "kp", "td") if getattr(servo, f) is not None
    )
    return servo.kind, servo.label, params + (("integrator", servo.integrator),) if servo.kind == "rsi" else params


def contact_gains(
    env_stiffness: float = 1e4, servo: ServoModel | None = None, overshoot: float = 0.05, cycle: float = 0.004
) -> ComplianceGains:
    """Gains that regulate force on one environment, designed on the sampled loop with the servo in it.

    The normal axis (tool z, ``k_p = 1``, its spring substituted away) takes the virtual mass ``m`` (5–80 kg) and
    damping ``b`` (log grid 20–1e5 N·s/m) whose predicted force step (:func:`contact_loop`, 4 s) settles into 1 %,
    overshoots at most ``overshoot`` and settles (2 %) fastest — a stiff environment behind lagging servos needs
    a large ``b``, and the explicit virtual mass a large ``m`` to integrate it. The lateral axes keep 1000 N/m,
    400 N·s/m and an effective 5 kg (``k_p = m / 5``); rotation 50 N·m/rad, 5 N·m·s/rad, 0.05 kg·m².

    Args:
        env_stiffness: ``K_e`` (N/m).
        servo: Joint servos (default: the thesis's model function, 120 ms, 5 %).
        overshoot: Largest predicted overshoot (fraction).
        cycle: Control cycle (s).

    Raises:
        ValueError: non-positive stiffness, or no damping on the grid meets the overshoot.
    """
    if not (math.isfinite(env_stiffness) and env_stiffness > 0):
        raise ValueError(f"env_stiffness must be finite and > 0 N/m, got {env_stiffness!r}")
    if not (0 <= overshoot < 1):
        raise ValueError(f"overshoot must be a fraction in [0, 1), got {overshoot!r}")
    servo = servo or ServoModel.from_spec(0.120, 0.05)
    if servo.batch_shape != ():
        raise ValueError("contact_gains designs for one servo: pass a scalar ServoModel")
    m, b = _design(float(env_stiffness), _servo_key(servo), float(cycle), float(overshoot))
    lat = m / _LATERAL_MASS
    return ComplianceGains(
        stiffness=(1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0),
        damping=(400.0, 400.0, b, 5.0, 5.0, 5.0),
        mass=m,
        inertia=(0.05, 0.05, 0.05),
        kp=(lat, lat, _KP, 1.0, 1.0, 1.0),
    )


def run_contact_demo(
    device: str | Device | None = "cpu",
    out_dir: str | Path = ".",
    seconds: float = 3.0,
    env_stiffness: tuple[float, ...] = (1e3, 1e4, 1e5),
    target_force: float = 20.0,
    servo: ServoModel | None = None,
    config: ComplianceConfig | None = None,
) -> dict:
    """Run the contact demo, write ``contact_force.png`` and ``contact_demo.json`` into ``out_dir``.

    Args:
        device: Where the controller runs.
        out_dir: Output directory (created).
        seconds: Simulated time (s).
        env_stiffness: One world per spring stiffness ``K_e`` (N/m), each with its :func:`contact_gains`.
        target_force: ``F_d`` along the tool approach axis (N), a step at ``t = 0`` from touching.
        servo: Joint servos of the plant and of the gain design (default: 120 ms, 5 %).
        config: Controller numerics (default :class:`ComplianceConfig`; its gains are replaced per world).

    Returns:
        JSON-ready metrics: per world the gains' normal damping, final force and its error, overshoot, 2 %
        settling time, and the same predicted by the sampled loop with the largest difference between the two.

    Raises:
        ValueError: non-positive ``seconds``/``env_stiffness``/``target_force``.
    """
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be finite and > 0, got {seconds}")
    if not env_stiffness or any(not (math.isfinite(k) and k > 0) for k in env_stiffness):
        raise ValueError(f"env_stiffness must be finite stiffnesses > 0 N/m, got {env_stiffness}")
    if not (math.isfinite(target_force) and target_force > 0):
        raise ValueError(f"target_force must be finite and > 0 N, got {target_force}")
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    servo = servo or ServoModel.from_spec(0.120, 0.05)
    base = config or ComplianceConfig()
    gains = [contact_gains(k, servo, cycle=base.cycle) for k in env_stiffness]
    B = len(env_stiffness)
    ctrl = ComplianceController(load_kr10("drill"), dataclasses.replace(base, gains=gains[0]), n_envs=B, device=dev)
    for i, g in enumerate(gains):
        ctrl.set_gains(g, [i])
    loop = contact_loop(servo, base.cycle)
    b = np.array([g.damping[2] for g in gains])
    p = contact_params(env_stiffness, b).replace(m_r=np.array([g.mass for g in gains]))
    plant = LoopPlant(p, loop)
    tk = {"dtype": ctrl.dtype, "device": dev.torch}
    state = ctrl.reset(torch.tensor(Q_TOOL_DOWN, **tk))
    T0 = state.T_base_tcp.clone()
    normal, p_surface = T0[:, :3, 2], T0[:, :3, 3]  # into the surface; touching at the start
    F_d = torch.tensor([0.0, 0.0, target_force, 0.0, 0.0, 0.0], **tk)
    F_sens = torch.zeros(B, 6, **tk)
    n = max(1, round(seconds / base.cycle))
    forces = np.zeros((n, B))
    log.info("contact demo: %d worlds (K_e = %s N/m), %d cycles on %s", B, list(env_stiffness), n, dev)
    for k in range(n):
        q = ctrl.step(state, T0, F_sens, F_d)
        x_cmd = ((ctrl.tcp_pose(q, validate=False)[:, :3, 3] - p_surface) * normal).sum(-1)
        meas, true = plant.step(x_cmd.cpu().numpy())
        F_sens = torch.zeros(B, 6, **tk)
        F_sens[:, 2] = -torch.as_tensor(meas, **tk)  # the environment pushes the tool back along −z_tool
        forces[k] = true
    pred = sampled_step_response(p, loop, _KP, target_force, n)
    t = (np.arange(n) + 1) * base.cycle
    tail = max(1, n // 10)
    sim = step_info(t, forces.T, final=target_force, band=0.02)
    want = step_info(t, pred, final=target_force, band=0.02)
    worlds = []
    for i, k_e in enumerate(env_stiffness):
        worlds.append(
            {
                "env_stiffness": float(k_e),
                "normal_mass": float(gains[i].mass),
                "normal_damping": float(b[i]),
                "final_force": float(forces[-1, i]),
                "final_force_error": float(abs(forces[-1, i] - target_force)),
                "mean_force_error_last_10pct": float(abs(forces[-tail:, i].mean() - target_force)),
                "overshoot": float(sim.overshoot[i]),
                "settling_time_2pct": float(sim.settling_time[i]),
                "predicted_overshoot": float(want.overshoot[i]),
                "predicted_settling_time_2pct": float(want.settling_time[i]),
                "max_abs_difference_to_prediction": float(np.abs(forces[:, i] - pred[i]).max()),
            }
        )
    png = out / "contact_force.png"
    _plot(png, t, forces, env_stiffness, target_force, pred)
    metrics = {
        "device": str(dev),
        "cycle_s": base.cycle,
        "seconds": float(n * base.cycle),
        "target_force_N": target_force,
        "servo": servo.label,
        "gains": [g.to_dict() for g in gains],
        "worlds": worlds,
        "max_final_force_error": max(w["final_force_error"] for w in worlds),
        "plot": str(png),
        "faults": int(state.fault.sum()),
    }
    atomic_write_json(out / "contact_demo.json", metrics)
    return metrics


def _plot(path: Path, t: np.ndarray, f: np.ndarray, stiffness, target: float, pred: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for i, k in enumerate(stiffness):
        ax.plot(t, f[:, i], color=f"C{i}", label=f"K_e = {k:.0e} N/m")
        ax.plot(t, pred[i], color=f"C{i}", ls=":", lw=1)
    ax.axhline(target, color="k", ls="--", lw=1, label=f"F_d = {target:g} N")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("contact force (N)")
    ax.set_title("Compliance control with servo lag: simulated (solid) and sampled-loop prediction (dotted)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
