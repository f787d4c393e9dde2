"""One robot's compliance step: latency of the fused kernel, the batched torch path and a MuJoCo baseline.

    python benchmarks/controller.py --out bench_out                 # CPU, 2 x 2 variants, n = 1
    python benchmarks/controller.py --device cuda --out bench_out   # the same on a GPU (+ batched rows)

Same process, same robot (KR10 + drill, the default gains), the same target and wrench sequence. For each
mapping (``fd``, ``jacobian``) and integrator (``rk4``, ``semi_implicit_euler``):

* ``kernel``  — ``ComplianceController(n_envs=1)``: ``backend="auto"`` picks the fused Warp kernel;
* ``torch``   — the batched torch path at ``n = 1`` (``backend="torch"``: the step before issue 37);
* ``mujoco``  — the same law in Python/NumPy with MuJoCo doing the kinematics (``mj_kinematics``,
  ``mj_jacSite``) and, for ``fd``, the forward dynamics (``mj_forward`` with ``qfrc_applied = Jᵀ F``) of the
  same virtual model (``controllers.virtual_model``): what a lab would write around MuJoCo.

The three are interleaved in rounds (``--rounds`` × ``--steps`` each) so that load on a shared machine hits
them alike. Per step: wall-clock (``perf_counter_ns``) and the thread's CPU time (``thread_time_ns``: the
cost without preemption); median, p90, p99, max; the load average; the ratios to ``kernel``; and the largest
difference of the commands from ``kernel`` (torch: the same law to rounding; MuJoCo: another FD, ~1e-9).
``--batch N`` adds throughput rows of the kernel and torch backends at ``N`` worlds. Writes
``controller_latency.json`` to ``--out`` and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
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

from cfw_learn import load_kr10, resolve_device, warp_module  # noqa: E402
from cfw_learn._mjcf import to_mjcf  # noqa: E402
from controllers import ComplianceConfig, ComplianceController, virtual_model  # noqa: E402

Q0 = np.array([0.3, -1.3, 1.7, 0.2, 1.0, 0.4])


class MujocoStep:
    """The compliance law of ``ComplianceController`` (tool-frame gains and wrenches) around MuJoCo."""

    def __init__(self, ctrl: ComplianceController):
        self.cfg = cfg = ctrl.config
        g = cfg.gains
        vm = virtual_model(ctrl.model, g.mass, g.inertia_matrix(), cfg.link_mass, cfg.link_inertia)
        self.m = mujoco.MjModel.from_xml_string(to_mjcf(vm, gravity=False, actuators=False, armature=(0.0,) * 6))
        self.d = mujoco.MjData(self.m)
        self.tcp = self.m.site("tcp").id
        self.K, self.b = np.array(g.stiffness), np.array(g.damping)
        self.kp, self.kd = np.array(g.kp), np.array(g.kd)
        self.mass, self.Iinv = g.mass, np.linalg.inv(g.inertia_matrix())
        self.lo, self.hi = ctrl.q_lo.cpu().numpy(), ctrl.q_hi.cpu().numpy()
        self.vmax = ctrl.qd_max.cpu().numpy()
        self.jp, self.jr = np.zeros((3, 6)), np.zeros((3, 6))
        self.quat, self.rv = np.zeros(4), np.zeros(3)

    def reset(self, q0):
        self.q, self.u, self.F_prev, self.has_prev = np.array(q0, float), np.zeros(6), np.zeros(6), False

    def _deriv(self, q, u, X_d, F_s, F_d, first):
        m, d, cfg = self.m, self.d, self.cfg
        d.qpos[:], d.qvel[:] = q, u if cfg.mapping == "fd" else 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self.jp, self.jr, self.tcp)
        J = np.vstack([self.jp, self.jr])
        R, p = d.site_xmat[self.tcp].reshape(3, 3), d.site_xpos[self.tcp]
        twist = J @ u if cfg.mapping == "fd" else u
        mujoco.mju_mat2Quat(self.quat, (R.T @ X_d[:3, :3]).ravel())
        mujoco.mju_quat2Vel(self.rv, self.quat, 1.0)
        dX = np.r_[R.T @ (X_d[:3, 3] - p), self.rv]
        tw = np.r_[R.T @ twist[:3], R.T @ twist[3:]]
        sp = self.K * dX
        if cfg.force_substitution:
            for sl in (slice(0, 3), slice(3, 6)):
                n = np.linalg.norm(F_d[sl])
                if n > 1e-9:
                    nh = F_d[sl] / n
                    sp[sl] = sp[sl] - (sp[sl] @ nh) * nh
        F_net = sp - self.b * tw + F_s + F_d
        if first:
            self.D = self.kd * (F_net - self.F_prev) / cfg.cycle if self.has_prev else np.zeros(6)
            self.F_first = F_net
        Fc = self.kp * F_net + self.D
        Fb = np.r_[R @ Fc[:3], R @ Fc[3:]]
        if cfg.mapping == "fd":
            d.qfrc_applied[:] = J.T @ Fb
            mujoco.mj_forward(m, d)
            return u, d.qacc.copy(), J
        udot = np.r_[Fb[:3] / self.mass, R @ self.Iinv @ R.T @ Fb[3:]]
        ev, V = np.linalg.eigh(J @ J.T)
        s2 = max(ev[0], 0.0)
        th, lam = cfg.dls_threshold, cfg.dls_lambda
        l2 = (1 - s2 / th**2) * lam**2 if s2 < th**2 else 0.0
        Jp = J.T @ (V / (np.maximum(ev, 0.0) + l2)) @ V.T
        return Jp @ u, udot, (J, Jp)

    def step(self, X_d, F_s, F_d):
        cfg, dt = self.cfg, self.cfg.dt
        q0, x, u = self.q, self.q, self.u
        for _ in range(cfg.iterations):
            if cfg.integrator == "semi_implicit_euler":
                _, a, extra = self._deriv(x, u, X_d, F_s, F_d, True)
                u = u + dt * a
                x = x + dt * (u if cfg.mapping == "fd" else extra[1] @ u)
                J0 = extra if cfg.mapping == "fd" else extra[0]
            else:
                v1, a1, e1 = self._deriv(x, u, X_d, F_s, F_d, True)
                v2, a2, _ = self._deriv(x + dt / 2 * v1, u + dt / 2 * a1, X_d, F_s, F_d, False)
                v3, a3, _ = self._deriv(x + dt / 2 * v2, u + dt / 2 * a2, X_d, F_s, F_d, False)
                v4, a4, _ = self._deriv(x + dt * v3, u + dt * a3, X_d, F_s, F_d, False)
                x = x + dt / 6 * (v1 + 2 * v2 + 2 * v3 + v4)
                u = u + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
                J0 = e1 if cfg.mapping == "fd" else e1[0]
        st = self.vmax * cfg.cycle
        q = np.clip(q0 + np.clip(x - q0, -st, st), self.lo, self.hi)
        if cfg.mapping == "fd":
            u = np.clip(u, -self.vmax, self.vmax)
            u[((q >= self.hi) & (u > 0)) | ((q <= self.lo) & (u < 0))] = 0.0
        elif np.any(q != x):
            u = J0 @ ((q - q0) / cfg.cycle)
        self.q, self.u, self.F_prev, self.has_prev = q, u, self.F_first, True
        return q


def _stats(ns: list[int]) -> dict:
    a = np.asarray(ns, float) * 1e-6  # ms
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()), "n": int(a.size)}  # fmt: skip


def bench_single(model, mapping, integrator, device, rounds, steps):
    """Interleaved latency of the three implementations for one variant; returns rows."""
    cfg = ComplianceConfig(mapping=mapping, integrator=integrator)
    tdev = device.torch
    impls = {}
    for name, backend in (("kernel", "auto"), ("torch", "torch")):
        c = ComplianceController(model, dataclasses.replace(cfg, backend=backend), n_envs=1, device=device)
        impls[name] = c
    assert impls["kernel"].backend == "kernel" and impls["torch"].backend == "torch"
    mj = MujocoStep(impls["torch"])
    sync = (lambda: torch.cuda.synchronize(tdev)) if device.is_cuda else (lambda: None)
    q0 = torch.tensor(Q0[None], dtype=torch.float64, device=tdev)
    states = {k: c.reset(q0) for k, c in impls.items()}
    mj.reset(Q0)
    X = states["kernel"].T_base_tcp.clone()
    X[0, :3, 3] += torch.tensor([0.02, -0.01, 0.015], dtype=torch.float64, device=tdev)
    X_np = X[0].cpu().numpy()
    n_total = rounds * steps
    rng = np.random.default_rng(0)
    F = rng.uniform(-5, 5, (n_total, 6)) * np.r_[1, 1, 1, 0.1, 0.1, 0.1]
    F_t = torch.tensor(F[:, None, :], dtype=torch.float64, device=tdev)
    wall = {k: [] for k in ("kernel", "torch", "mujoco")}
    cpu = {k: [] for k in wall}
    qs = {k: [] for k in wall}
    for c, st in ((impls[k], states[k]) for k in ("kernel", "torch")):  # warm-up (kernel compile, caches)
        for _ in range(5):
            c.step(st, X, F_t[0])
        c.reset(q0, state=st)
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            for name in ("kernel", "torch", "mujoco"):
                for k in range(r * steps, (r + 1) * steps):
                    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                    if name == "mujoco":
                        q = mj.step(X_np, F[k], np.zeros(6))
                    else:
                        q = impls[name].step(states[name], X, F_t[k])
                        sync()
                    wall[name].append(time.perf_counter_ns() - t0)
                    cpu[name].append(time.thread_time_ns() - c0)
                    qs[name].append(q if name == "mujoco" else q[0].cpu().numpy())
    finally:
        gc.enable()
    ref = np.array(qs["kernel"])
    rows = []
    for name in wall:
        w, c = _stats(wall[name]), _stats(cpu[name])
        rows.append({"impl": name, "mapping": mapping, "integrator": integrator, "n": 1, "wall": w, "cpu": c,
                     "max_abs_q_diff_vs_kernel": float(np.abs(np.array(qs[name]) - ref).max())})  # fmt: skip
    kw = rows[0]["wall"]["median_ms"]
    for r in rows:
        r["median_ratio_to_kernel"] = r["wall"]["median_ms"] / kw
    return rows


def bench_batched(model, mapping, integrator, device, n, reps):
    """World-steps/s of the kernel and torch backends at ``n`` worlds."""
    tdev = device.torch
    sync = (lambda: torch.cuda.synchronize(tdev)) if device.is_cuda else (lambda: None)
    rows = []
    rng = np.random.default_rng(1)
    q0 = torch.tensor(Q0 + rng.uniform(-0.2, 0.2, (n, 6)), device=tdev)
    for backend in ("kernel", "torch"):
        c = ComplianceController(model, ComplianceConfig(mapping=mapping, integrator=integrator, backend=backend),
                                 n_envs=n, device=device)  # fmt: skip
        st = c.reset(q0)
        X = st.T_base_tcp.clone()
        X[:, 2, 3] += 0.01
        F = torch.zeros(n, 6, dtype=torch.float64, device=tdev)
        c.step(st, X, F)
        sync()
        t = time.perf_counter()
        for _ in range(reps):
            c.step(st, X, F)
        sync()
        dt = (time.perf_counter() - t) / reps
        rows.append({"impl": f"batched_{backend}", "mapping": mapping, "integrator": integrator, "n": n,
                     "s_per_step": dt, "world_steps_per_s": n / dt})  # fmt: skip
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    p.add_argument("--steps", type=int, default=200, help="steps per implementation and round")
    p.add_argument("--batch", type=int, default=0, help="also time N worlds of the kernel and torch backends")
    p.add_argument("--out", default="bench_out", help="output directory for controller_latency.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    device = resolve_device(args.device)
    model = load_kr10("drill")
    rows = []
    load = [os.getloadavg()]
    for mapping in ("fd", "jacobian"):
        for integrator in ("rk4", "semi_implicit_euler"):
            rows += bench_single(model, mapping, integrator, device, args.rounds, args.steps)
            if args.batch:
                rows += bench_batched(model, mapping, integrator, device, args.batch, 20)
            load.append(os.getloadavg())
            print(f"{mapping}/{integrator} done", file=sys.stderr, flush=True)
    info = {
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device.torch) if device.is_cuda else None,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": load,
        "versions": {"warp": warp_module().__version__, "mujoco": mujoco.__version__, "torch": torch.__version__},
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "controller_latency.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"{'impl':<16}{'mapping':<10}{'integrator':<21}{'n':>8}{'median':>10}{'p99':>10}{'cpu p99':>10}{'ratio':>8}")
    for r in rows:
        head = f"{r['impl']:<16}{r['mapping']:<10}{r['integrator']:<21}{r['n']:>8}"
        if "wall" in r:
            w, c = r["wall"], r["cpu"]
            print(
                f"{head}{w['median_ms']:>9.4f}m{w['p99_ms']:>9.4f}m{c['p99_ms']:>9.4f}m{r['median_ratio_to_kernel']:>8.1f}"
            )
        else:
            print(f"{head}  {r['world_steps_per_s']:.3g} /s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
