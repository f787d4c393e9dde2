"""Forward dynamics and compliance-controller throughput: Warp kernel vs MuJoCo C vs batched torch.

    python benchmarks/forward_dynamics.py --device cpu --out bench_out
    python benchmarks/forward_dynamics.py --device cuda --out bench_out           # 1, 1k, 64k, 1M

Same process, same virtual model (``controllers.virtual_model`` of the KR10 with the drill), same random
states. Rows:

* ``warp_fd``       — the FD kernel on prepared link frames (CUDA: launches replayed from a CUDA graph);
* ``warp_fk_fd``    — the public ``ForwardDynamics(q, q̇, F)`` path: input checks + one fused FK+FD kernel;
* ``warp_fk_fd_novalidate`` — the same with ``validate=False`` (shape checks only, no host sync);
* ``warp_fd_mixed`` — float32 tensors, float64 compute (the default ``compute_dtype`` for float32), public path;
  the float32 rows of ``warp_fd``/``warp_fk_fd``/``torch_fd`` are pure float32 (``compute_dtype=float32``);
* ``torch_fd``      — the same algorithm as batched torch ops on the same frames (``torch.linalg.cholesky``);
* ``mujoco``        — a Python loop over ``mj_forward`` (qpos/qvel/xfrc_applied set per state, one core);
* ``mujoco_c_only`` — ``mj_forward`` on one fixed state: the C cost without the Python binding overhead;
* ``ctrl_*``        — full ``ComplianceController.step`` (fd mapping, RK4: 4 FK+FD per step): the fused kernel
  (``backend="kernel"``, one launch per cycle), the batched torch path with the Warp FD (``ctrl_warp``) and with
  the torch FD swapped in, and a per-world MuJoCo loop doing the same RK4 step.

Writes ``forward_dynamics.json`` to ``--out`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cfw_learn import load_kr10, pose_error, resolve_device, warp_module  # noqa: E402
from cfw_learn._mjcf import to_mjcf  # noqa: E402
from controllers import ComplianceConfig, ComplianceController, ForwardDynamics, virtual_model  # noqa: E402

Q_HOME = np.array([0.0, -np.pi / 2, np.pi / 2, 0.0, np.pi / 2, 0.0])


# ------------------------------------------------------------------------------------------------- torch
def torch_fd(fd: ForwardDynamics, frames, qd, F, ee_mass, ee_I):
    """The kernel's algorithm (composite CRBA about CoMs + Newton–Euler + Cholesky) as batched torch ops."""
    dt, dev = frames.dtype, frames.device
    key = (dt, str(dev))
    cache = fd.__dict__.setdefault("_torch_consts", {})
    if key not in cache:
        m = fd.model
        links = [m.inertials[n] for n in list(m.inertials)[1:7]]
        com_tcp = np.linalg.inv(m.tool.T_ft_tcp) @ np.r_[np.asarray(m.tool.inertial.com, float), 1.0]
        arrays = (
            [i.mass for i in links],
            np.array([i.com for i in links]),
            np.stack([i.I for i in links]),
            np.array([j.axis for j in m.joints]),
            com_tcp[:3],
        )
        cache[key] = tuple(torch.tensor(np.asarray(a, float), dtype=dt, device=dev) for a in arrays)
    lm, lc, lI, ax, ee_com = cache[key]
    R, P = frames[:, 1:7, :3, :3], frames[:, 1:7, :3, 3]
    Z = (R @ ax[..., None])[..., 0]
    C = (R @ lc[..., None])[..., 0] + P
    Iw = R @ lI @ R.mT
    M = lm.expand(len(frames), 6).clone()
    Re, pe = frames[:, 10, :3, :3], frames[:, 10, :3, 3]
    ce = Re @ ee_com + pe
    Ie = Re @ ee_I @ Re.mT
    eye = torch.eye(3, dtype=dt, device=dev)

    def pa(mass, r):
        return mass[:, None, None] * ((r * r).sum(-1)[:, None, None] * eye - r[:, :, None] * r[:, None, :])

    def merge(m1, c1, I1, m2, c2, I2):
        mm = m1 + m2
        g = (m1[:, None] * c1 + m2[:, None] * c2) / mm[:, None]
        return mm, g, I1 + pa(m1, c1 - g) + I2 + pa(m2, c2 - g)

    m5, c5, I5 = merge(M[:, 5], C[:, 5], Iw[:, 5], ee_mass, ce, Ie)
    bodies = [(M[:, j], C[:, j], Iw[:, j]) for j in range(5)] + [(m5, c5, I5)]
    B = len(frames)
    D = torch.zeros(B, 6, 6, dtype=dt, device=dev)
    Mc = gc = Ic = None
    for j in range(5, -1, -1):
        mj, cj, Ij = bodies[j]
        Mc, gc, Ic = (mj, cj, Ij) if j == 5 else merge(mj, cj, Ij, Mc, gc, Ic)
        lin = Mc[:, None] * torch.linalg.cross(Z[:, j], gc - P[:, j])
        ang = (Ic @ Z[:, j, :, None])[..., 0]
        h = ang[:, None] + torch.linalg.cross(gc[:, None] - P[:, : j + 1], lin[:, None].expand(-1, j + 1, -1))
        col = (Z[:, : j + 1] * h).sum(-1)
        D[:, : j + 1, j] = col
        D[:, j, : j + 1] = col
    om = torch.zeros(B, 3, dtype=dt, device=dev)
    omd, ap = om.clone(), om.clone()
    fs, ns = [], []
    for j in range(6):
        zq = Z[:, j] * qd[:, j : j + 1]
        if j > 0:
            r = P[:, j] - P[:, j - 1]
            ap = ap + torch.linalg.cross(omd, r) + torch.linalg.cross(om, torch.linalg.cross(om, r))
        omd = omd + torch.linalg.cross(om, zq)
        om = om + zq
        mj, cj, Ij = bodies[j]
        rc = cj - P[:, j]
        ac = ap + torch.linalg.cross(omd, rc) + torch.linalg.cross(om, torch.linalg.cross(om, rc))
        fs.append(mj[:, None] * ac)
        ns.append((Ij @ omd[..., None])[..., 0] + torch.linalg.cross(om, (Ij @ om[..., None])[..., 0]))
    f_tcp, t_tcp, p_tcp = F[:, :3], F[:, 3:], frames[:, 10, :3, 3]
    rhs = torch.zeros(B, 6, dtype=dt, device=dev)
    Fs, Ns = torch.zeros_like(om), torch.zeros_like(om)
    for j in range(5, -1, -1):
        if j < 5:
            Ns = Ns + torch.linalg.cross(P[:, j + 1] - P[:, j], Fs)
        Ns = Ns + ns[j] + torch.linalg.cross(bodies[j][1] - P[:, j], fs[j])
        Fs = Fs + fs[j]
        tau = (Z[:, j] * (t_tcp + torch.linalg.cross(p_tcp - P[:, j], f_tcp))).sum(-1)
        rhs[:, j] = tau - (Z[:, j] * Ns).sum(-1)
    L = torch.linalg.cholesky(D)
    return torch.cholesky_solve(rhs[..., None], L)[..., 0]


# ------------------------------------------------------------------------------------------------- timing
def timeit(fn, sync, min_time: float, max_reps: int = 10_000) -> float:
    """Median seconds per call after two warm-up calls (repeats until ``min_time`` or ``max_reps``)."""
    fn()
    fn()
    sync()
    times, total = [], 0.0
    while total < min_time and len(times) < max_reps:
        t0 = time.perf_counter()
        fn()
        sync()
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
    return float(np.median(times))


def states(model, n: int, rng: np.random.Generator):
    q = model.random_q(n, rng)
    qd = rng.uniform(-2.0, 2.0, (n, 6))
    F = rng.uniform(-1, 1, (n, 6)) * np.r_[50, 50, 50, 5, 5, 5]
    return q, qd, F


def bench_fd(fd_by_dtype, mj, n, rng, device, min_time, mujoco_max, rows):
    wp = warp_module()
    model = fd_by_dtype[torch.float64].model
    q, qd, F = states(model, n, rng)
    tdev = device.torch
    sync = (lambda: torch.cuda.synchronize(tdev)) if device.is_cuda else (lambda: None)
    for dtype, fd in fd_by_dtype.items():
        name = "float32" if dtype == torch.float32 else "float64"
        qt, qdt, Ft = (torch.tensor(a, dtype=dtype, device=tdev) for a in (q, qd, F))
        frames = fd.kinematics.fk(qt).contiguous()
        m, I = fd.ee_tensors(n)  # noqa: E741
        out = torch.empty(n, 6, dtype=dtype, device=tdev)
        if device.is_cuda:
            fd.from_frames(frames, qdt, Ft, m, I, out=out)
            sync()
            reps = 20
            with wp.ScopedCapture(device=device.warp) as cap:
                for _ in range(reps):
                    fd.from_frames(frames, qdt, Ft, m, I, out=out)
            graph = cap.graph
            t = (
                timeit(lambda g=graph: wp.capture_launch(g), lambda: wp.synchronize_device(device.warp), min_time)
                / reps
            )
        else:
            t = timeit(lambda f=fd, a=(frames, qdt, Ft, m, I), o=out: f.from_frames(*a, out=o), sync, min_time)
        rows.append({"impl": "warp_fd", "dtype": name, "n": n, "s_per_call": t, "evals_per_s": n / t})
        t = timeit(lambda fd=fd, a=(qt, qdt, Ft): fd(*a), sync, min_time, max_reps=200)
        rows.append({"impl": "warp_fk_fd", "dtype": name, "n": n, "s_per_call": t, "evals_per_s": n / t})
        t = timeit(lambda fd=fd, a=(qt, qdt, Ft): fd(*a, validate=False), sync, min_time, max_reps=200)
        rows.append({"impl": "warp_fk_fd_novalidate", "dtype": name, "n": n, "s_per_call": t, "evals_per_s": n / t})
        t = timeit(lambda a=(fd, frames, qdt, Ft, m, I): torch_fd(*a), sync, min_time, max_reps=200)
        rows.append({"impl": "torch_fd", "dtype": name, "n": n, "s_per_call": t, "evals_per_s": n / t})
        if dtype == torch.float64:
            ref = fd.from_frames(frames, qdt, Ft, m, I)[0]
            diff = (torch_fd(fd, frames, qdt, Ft, m, I) - ref).norm(dim=-1) / ref.norm(dim=-1)
            rows[-1]["max_rel_diff_vs_warp"] = float(diff.max())
    mixed = ForwardDynamics(model, device, torch.float32)  # the default for float32: float64 compute
    a32 = tuple(torch.tensor(a, dtype=torch.float32, device=tdev) for a in (q, qd, F))
    t = timeit(lambda: mixed(*a32), sync, min_time, max_reps=200)
    rows.append({"impl": "warp_fd_mixed", "dtype": "float32/64", "n": n, "s_per_call": t, "evals_per_s": n / t})
    # MuJoCo: Python loop over mj_forward with the wrench on the end-effector body (CoM = tcp).
    m_mj, d_mj = mj
    tool = m_mj.body("tool").id
    k = min(n, mujoco_max)

    def loop():
        for i in range(k):
            d_mj.qpos[:] = q[i]
            d_mj.qvel[:] = qd[i]
            d_mj.xfrc_applied[tool] = F[i]
            mujoco.mj_forward(m_mj, d_mj)

    t = timeit(loop, lambda: None, min_time, max_reps=50) / k
    rows.append({"impl": "mujoco", "dtype": "float64", "n": n, "s_per_call": t * n, "evals_per_s": 1 / t})
    if n == 1:
        t = timeit(lambda: mujoco.mj_forward(m_mj, d_mj), lambda: None, min_time, max_reps=200_000)
        rows.append({"impl": "mujoco_c_only", "dtype": "float64", "n": 1, "s_per_call": t, "evals_per_s": 1 / t})


def mujoco_controller_step(m_mj, d_mj, q, u, X_d, gains, dt):
    """The controller's RK4 step (tool-frame gains, F_sens = F_d = 0) per world with mj_forward as FD."""
    tcp, tool = m_mj.site("tcp").id, m_mj.body("tool").id
    K, b, mass, kp = gains
    jp, jr = np.zeros((3, 6)), np.zeros((3, 6))

    def deriv(qq, uu, Xd):
        d_mj.qpos[:], d_mj.qvel[:] = qq, uu
        mujoco.mj_kinematics(m_mj, d_mj)
        mujoco.mj_comPos(m_mj, d_mj)
        mujoco.mj_jacSite(m_mj, d_mj, jp, jr, tcp)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = d_mj.site_xmat[tcp].reshape(3, 3), d_mj.site_xpos[tcp]
        R = T[:3, :3]
        dX = pose_error(T, Xd, frame="e")
        tw = np.r_[R.T @ (jp @ uu), R.T @ (jr @ uu)]
        Fc = kp * (K * dX - b * tw)
        d_mj.xfrc_applied[tool] = np.r_[R @ Fc[:3], R @ Fc[3:]]
        mujoco.mj_forward(m_mj, d_mj)
        return uu.copy(), d_mj.qacc.copy()

    for w in range(len(q)):
        x, v = q[w], u[w]
        v1, a1 = deriv(x, v, X_d[w])
        v2, a2 = deriv(x + dt / 2 * v1, v + dt / 2 * a1, X_d[w])
        v3, a3 = deriv(x + dt / 2 * v2, v + dt / 2 * a2, X_d[w])
        v4, a4 = deriv(x + dt * v3, v + dt * a3, X_d[w])
        q[w] = x + dt / 6 * (v1 + 2 * v2 + 2 * v3 + v4)
        u[w] = v + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)


def bench_controller(model, mj, n, device, dtype, min_time, mujoco_max, rows):
    tdev = device.torch
    sync = (lambda: torch.cuda.synchronize(tdev)) if device.is_cuda else (lambda: None)
    name = "float32" if dtype == torch.float32 else "float64"
    rng = np.random.default_rng(7)
    q0 = Q_HOME + rng.uniform(-0.2, 0.2, (n, 6))
    for impl in ("ctrl_kernel", "ctrl_warp", "ctrl_torch_fd"):
        backend = "kernel" if impl == "ctrl_kernel" else "torch"
        ctrl = ComplianceController(model, ComplianceConfig(backend=backend), n_envs=n, device=device, dtype=dtype)
        if impl == "ctrl_torch_fd":
            fd = ctrl.fd
            fd.from_frames = lambda frames, qd, F, m, I, fd=fd, **kw: (torch_fd(fd, frames, qd, F, m, I), None, None)
        st = ctrl.reset(torch.tensor(q0, dtype=dtype, device=tdev))
        X_d = st.T_base_tcp.clone()
        X_d[:, 2, 3] += 0.01
        Fs = torch.zeros(n, 6, dtype=dtype, device=tdev)
        t = timeit(lambda c=ctrl, s=st, X=X_d, F=Fs: c.step(s, X, F), sync, min_time, max_reps=100)
        rows.append({"impl": impl, "dtype": name, "n": n, "s_per_call": t, "env_steps_per_s": n / t})
    if dtype == torch.float64:
        m_mj, d_mj = mj
        k = min(n, mujoco_max)
        ctrl = ComplianceController(model, ComplianceConfig(), n_envs=1)
        g = ctrl.config.gains
        gains = (np.array(g.stiffness), np.array(g.damping), g.mass, np.array(g.kp))
        q, u = q0[:k].copy(), np.zeros((k, 6))
        X_d = ctrl.tcp_pose(torch.tensor(q0[:k])).numpy().copy()
        X_d[:, 2, 3] += 0.01
        t = timeit(lambda: mujoco_controller_step(m_mj, d_mj, q, u, X_d, gains, 0.004), lambda: None, min_time, 20)
        rows.append(
            {"impl": "ctrl_mujoco_loop", "dtype": name, "n": n, "s_per_call": t * n / k, "env_steps_per_s": k / t}
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--sizes", default=None, help="comma-separated n for FD (default cpu 1,1000,65536; cuda +1048576)")
    p.add_argument(
        "--ctrl-sizes", default=None, help="n for controller steps (default cpu 1,1000; cuda 1,1000,65536,1048576)"
    )
    p.add_argument("--out", default="bench_out", help="output directory for forward_dynamics.json")
    p.add_argument("--min-time", type=float, default=0.3, help="seconds of timed repeats per row")
    p.add_argument("--mujoco-max", type=int, default=20000, help="states per MuJoCo loop (rate is per state)")
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    cuda = device.is_cuda
    sizes = [int(s) for s in (args.sizes or ("1,1000,65536,1048576" if cuda else "1,1000,65536")).split(",")]
    csizes = [int(s) for s in (args.ctrl_sizes or ("1,1000,65536,1048576" if cuda else "1,1000")).split(",")]
    torch.set_num_threads(1)  # one core: the goal is "per core" against the single-threaded MuJoCo loop
    model = virtual_model(load_kr10("drill"))
    fds = {dt: ForwardDynamics(model, device, dt, compute_dtype=dt) for dt in (torch.float32, torch.float64)}
    m_mj = mujoco.MjModel.from_xml_string(to_mjcf(model, gravity=False, actuators=False, armature=(0.0,) * 6))
    mj = (m_mj, mujoco.MjData(m_mj))
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    for n in sizes:
        bench_fd(fds, mj, n, rng, device, args.min_time, args.mujoco_max, rows)
        print(f"fd n={n} done", file=sys.stderr, flush=True)
    ctrl_model = load_kr10("drill")
    for n in csizes:
        for dt in (torch.float32, torch.float64):
            bench_controller(ctrl_model, mj, n, device, dt, args.min_time, min(args.mujoco_max, 1000), rows)
        print(f"controller n={n} done", file=sys.stderr, flush=True)
    info = {
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device.torch) if cuda else None,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "versions": {"warp": warp_module().__version__, "mujoco": mujoco.__version__, "torch": torch.__version__},
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "forward_dynamics.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"{'impl':<24}{'dtype':<12}{'n':>9}{'s/call':>12}{'rate/s':>14}")
    for r in rows:
        rate = r.get("evals_per_s", r.get("env_steps_per_s"))
        print(f"{r['impl']:<24}{r['dtype']:<12}{r['n']:>9}{r['s_per_call']:>12.3e}{rate:>14.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
