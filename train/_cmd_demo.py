"""``cfw demo``: the main job on CPU defaults.

Load the KR10, run batched FK/Jacobian on the device and record it; then a quick compliance step (force
control against spring environments, force plot PNG).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from cfw_learn import FRAMES, TOOLS, Config, Kinematics, atomic_write_text, check, load_kr10

from ._command import RunContext, command

log = logging.getLogger(__name__)


@dataclasses.dataclass
class DemoConfig(Config):
    """``cfw demo`` options.

    Attributes:
        batch: Number of random in-limit configurations for the batched FK/Jacobian.
        tool: Tool preset mounted on the F/T sensor.
        seed: RNG seed.
        trajectory_steps: Samples of the recorded joint-space motion.
        mujoco_checks: Configurations cross-checked against MuJoCo.
        contact_seconds: Simulated time of the compliance step (force control against springs); 0 skips it.
        contact_stiffness: One world per environment stiffness (N/m) in the compliance step.
        target_force: Desired contact force of the compliance step (N).
        safety: Run the quick safety step (Table 5.2 at two speeds, own rerun recording).
        tuning: Run the quick impedance-tuning step (small ``cfw tune impedance`` sweep, stability-map PNG).
        knife: Run the knife step (the shipped estimator on freshly rendered frames, predicted-vs-true PNG).
    """

    batch: int = 4096
    tool: str = "knife_mount"
    seed: int = 0
    trajectory_steps: int = 100
    mujoco_checks: int = 64
    contact_seconds: float = 3.0
    contact_stiffness: tuple[float, ...] = (1e3, 1e4, 1e5)
    target_force: float = 20.0
    safety: bool = True
    tuning: bool = True
    knife: bool = True

    def validate(self) -> None:
        """Check ranges."""
        check(self.batch >= 1, "batch", self.batch, "an integer >= 1")
        check(self.tool in TOOLS, "tool", self.tool, f"one of {sorted(TOOLS)}")
        check(self.trajectory_steps >= 2, "trajectory_steps", self.trajectory_steps, "an integer >= 2")
        check(0 <= self.mujoco_checks <= self.batch, "mujoco_checks", self.mujoco_checks, "0..batch")
        check(self.contact_seconds >= 0, "contact_seconds", self.contact_seconds, "seconds >= 0")
        check(all(k > 0 for k in self.contact_stiffness), "contact_stiffness", self.contact_stiffness, "values > 0")
        check(self.target_force > 0, "target_force", self.target_force, "> 0 N")


def _timed(fn, *args, repeat: int = 3):
    fn(*args)  # warm-up (kernel compile / cache load)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*args)
        if isinstance(out, tuple) and out and out[0].is_cuda:
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return out, best


def _mujoco_check(model, q: np.ndarray, frames: np.ndarray, jac: np.ndarray) -> dict:
    import mujoco

    m = mujoco.MjModel.from_xml_string(model.to_mjcf())
    d = mujoco.MjData(m)
    sid = m.site("tcp").id
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    dp = dj = 0.0
    for i in range(len(q)):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        dp = max(dp, float(np.abs(d.site_xpos[sid] - frames[i, -1, :3, 3]).max()))
        dj = max(dj, float(np.abs(np.vstack([jp, jr]) - jac[i]).max()))
    return {"tcp_pos_max_abs_m": dp, "jacobian_max_abs": dj}


@command(
    "demo",
    DemoConfig,
    default_rerun="demo.rrd",
)
def demo(cfg: DemoConfig, ctx: RunContext) -> dict:
    """Run the demo; returns its metrics."""
    model = load_kr10(cfg.tool)
    atomic_write_text(ctx.path("kr10.xml"), model.to_mjcf())
    atomic_write_text(ctx.path("kr10.urdf"), model.to_urdf())
    q = model.random_q(cfg.batch, cfg.seed)
    q_dev = torch.as_tensor(q, device=ctx.device.torch)

    kin_warp = Kinematics(model, ctx.device, backend="warp")
    kin_torch = Kinematics(model, ctx.device, backend="torch")
    (F_w, J_w), t_warp = _timed(kin_warp.fk_jacobian, q_dev)
    (F_t, J_t), t_torch = _timed(kin_torch.fk_jacobian, q_dev)
    F_w, J_w, F_t, J_t = (x.cpu().numpy() for x in (F_w, J_w, F_t, J_t))
    sv = np.linalg.svd(J_w, compute_uv=False)
    manip = np.prod(sv, axis=-1)
    n = cfg.mujoco_checks
    mj = _mujoco_check(model, q[:n], F_w[:n], J_w[:n]) if n else {}

    # A joint-space motion from the home pose, recorded with the robot, its tcp path and manipulability.
    t = np.linspace(0.0, 4.0, cfg.trajectory_steps)
    q_home = np.array([0.0, -np.pi / 2, np.pi / 2, 0.0, np.pi / 2, 0.0])
    amp = np.array([0.8, 0.3, 0.3, 0.6, 0.5, 1.0])
    traj = q_home + amp * np.sin(2 * np.pi * t[:, None] / 4.0 * np.array([1, 1, 2, 1, 2, 1]))
    F_traj, J_traj = (x.cpu().numpy() for x in kin_warp.fk_jacobian(torch.as_tensor(traj, device=ctx.device.torch)))
    recorded = False
    if ctx.rerun is not None:
        recorded = _record(ctx, model, t, F_traj, J_traj)

    contact = None
    if cfg.contact_seconds > 0:
        from controllers import run_contact_demo

        log.info("compliance step: %.1f s of force control against %s N/m", cfg.contact_seconds, cfg.contact_stiffness)
        contact = run_contact_demo(
            ctx.device, ctx.out, cfg.contact_seconds, tuple(cfg.contact_stiffness), cfg.target_force
        )

    safety = None
    if cfg.safety:
        import safety_gpu

        log.info("safety step: Table 5.2 at two speeds (dynamic swept volume, simulated depth camera)")
        safety = safety_gpu.safety_demo_step(ctx.device, ctx.out, ctx.out / "safety_demo.rrd")

    tuning = None
    if cfg.tuning:
        import envs

        log.info("tuning step: a small impedance sweep over environment stiffnesses (analytic plant)")
        tuning = envs.demo_step(ctx.device, ctx.out)

    knife = None
    if cfg.knife:
        import knife_net

        log.info("knife step: the shipped estimator on freshly rendered frames of the target knife")
        knife = knife_net.knife_demo_step(ctx.device, ctx.out)

    return {
        "tool": cfg.tool,
        "batch": cfg.batch,
        "warp_vs_torch": {
            "frames_max_abs": float(np.abs(F_w - F_t).max()),
            "jacobian_max_abs": float(np.abs(J_w - J_t).max()),
        },
        "warp_vs_mujoco": {"configs": n, **mj},
        "time_s": {"warp_fk_jacobian": t_warp, "torch_fk_jacobian": t_torch},
        "throughput_per_s": {"warp": cfg.batch / t_warp, "torch": cfg.batch / t_torch},
        "tcp_at_home_m": F_traj[0, FRAMES.index("tcp"), :3, 3],
        "manipulability": {
            "min": float(manip.min()),
            "median": float(np.median(manip)),
            "max": float(manip.max()),
        },
        "trajectory_tcp_path_length_m": float(np.linalg.norm(np.diff(F_traj[:, -1, :3, 3], axis=0), axis=1).sum()),
        "rerun_written": recorded,
        "compliance": contact,
        "safety": safety,
        "tuning": tuning,
        "knife": knife,
    }


def _record(ctx: RunContext, model, t, F_traj, J_traj) -> bool:
    try:
        from cfw_learn import viz
    except ImportError as e:  # pragma: no cover - rerun-sdk is a dependency
        log.warning("rerun recording skipped: %s", e)
        return False
    rec = viz.recording("cfw_demo", ctx.rerun)
    tcp = F_traj[:, FRAMES.index("tcp"), :3, 3]
    viz.log_points(rec, "world/tcp_path", tcp, radii=0.004)
    for k in range(len(t)):
        viz.set_time(rec, "sim_time", seconds=float(t[k]))
        viz.log_robot(rec, "world/kr10", model, F_traj[k])
        viz.log_scalars(rec, "metrics/manipulability", float(np.prod(np.linalg.svd(J_traj[k], compute_uv=False))))
    viz.close(rec)
    return True
