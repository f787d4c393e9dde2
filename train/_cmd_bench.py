"""``cfw bench envs``: env-steps/s of the batched contact env, side by side with its baselines, in one run.

Rows (one env-step = one 4 ms control cycle of one world):

* ``analytic vector`` — :class:`envs.ContactImpedanceVectorEnv` (controller + analytic plant + sensor +
  reward + autoreset) at several world counts; on CUDA also ``analytic graph`` (one CUDA-graph replay per
  cycle, :meth:`envs.ContactBatch.capture`).
* ``python loop`` — the same env as N single :class:`envs.ContactImpedanceEnv` stepped one after another in
  Python (what a per-env ``SyncVectorEnv`` does).
* ``mujoco vector`` — the MuJoCo Warp plant (the KR10's servo model, plate per world) with the controller.
* ``mujoco C`` — the scene's MJCF in MuJoCo C (``mujoco.rollout``, all host threads), physics only (MuJoCo's
  position actuators hold the arm: rollout cannot prescribe joints), the physics steps of one cycle (16 at the
  default 0.25 ms) counted as one env-step.

Prints a table and writes ``bench_envs.json``. No timing assertions anywhere (tests only run ``--quick``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from cfw_learn import Config, atomic_write_json, atomic_write_text, check
from envs import ContactEnvConfig, ContactImpedanceEnv, ContactImpedanceVectorEnv

from ._command import RunContext, command

log = logging.getLogger(__name__)


@dataclass
class BenchEnvsConfig(Config):
    """``cfw bench envs`` options (world counts: 0 entries skip a row; CUDA defaults apply when empty).

    Attributes:
        quick: Smoke profile: tiny world counts and few steps.
        analytic_worlds: World counts of the analytic vector env (default CPU 1024/8192/32768, CUDA up to 1M).
        mujoco_worlds: World counts of the MuJoCo Warp vector env (default CPU 16, CUDA 4096/16384/65536).
        loop_envs: Single envs of the Python-loop baseline.
        mujoco_c_worlds: Worlds of the MuJoCo C baseline.
        steps: Timed cycles per measurement (after warm-up).
        warmup: Untimed cycles first (compilation, caches).
        cuda_graph: Also time the CUDA-graph replay (CUDA only).
    """

    quick: bool = False
    analytic_worlds: tuple[int, ...] = ()
    mujoco_worlds: tuple[int, ...] = ()
    loop_envs: int = 16
    mujoco_c_worlds: int = 64
    steps: int = 50
    warmup: int = 5
    cuda_graph: bool = True

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        for k in ("analytic_worlds", "mujoco_worlds"):
            check(all(int(n) >= 1 for n in getattr(self, k)), k, getattr(self, k), "world counts >= 1")
        for k in ("loop_envs", "mujoco_c_worlds", "steps"):
            check(getattr(self, k) >= 0, k, getattr(self, k), "an integer >= 0")
        check(self.warmup >= 1, "warmup", self.warmup, "an integer >= 1")


def _args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _sync(dev) -> None:
    if dev.is_cuda:
        torch.cuda.synchronize(dev.torch)


def _time_vector(cfg: ContactEnvConfig, B: int, steps: int, warmup: int, dev, graph: bool) -> dict:
    v = ContactImpedanceVectorEnv(B, cfg, dev, output="torch", torch_threads=None)  # the device path, threads as set
    v.reset(seed=0)
    a = torch.full((B, 5), 0.1, device=dev.torch)
    use_graph = graph and v.batch.capture()
    if use_graph:
        v.reset(seed=0)
    step = (lambda: v.batch.step_graph(a)) if use_graph else (lambda: v.step(a))
    for _ in range(warmup):
        step()
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(dev)
    dt = time.perf_counter() - t0
    v.close()
    return {"worlds": B, "seconds": dt, "env_steps_per_s": B * steps / dt, "cuda_graph": bool(use_graph)}


def _time_loop(cfg: ContactEnvConfig, n: int, steps: int, warmup: int) -> dict:
    envs_ = [ContactImpedanceEnv(cfg, torch_threads=None) for _ in range(n)]
    for i, e in enumerate(envs_):
        e.reset(seed=i)
    a = np.full(5, 0.1, np.float32)
    for _ in range(warmup):
        for e in envs_:
            e.step(a)
    t0 = time.perf_counter()
    for _ in range(steps):
        for e in envs_:
            _, _, te, tr, _ = e.step(a)
            if te or tr:
                e.reset()
    dt = time.perf_counter() - t0
    return {"worlds": n, "seconds": dt, "env_steps_per_s": n * steps / dt, "cuda_graph": False}


def _time_mujoco_c(cfg: ContactEnvConfig, n: int, steps: int) -> dict:
    import mujoco
    from mujoco import rollout

    from cfw_learn import load_kr10
    from controllers import Q_TOOL_DOWN
    from envs._mujoco_plant import build_mjcf

    # physics only: MuJoCo's own position servos hold the arm (rollout cannot prescribe the joints every step)
    cfg = dataclasses.replace(cfg, mujoco=dataclasses.replace(cfg.mujoco, servo="actuators"))
    xml, _ = build_mjcf(cfg, load_kr10(cfg.tool), np.asarray(Q_TOOL_DOWN))
    m = mujoco.MjModel.from_xml_string(xml)
    nthread = max(1, os.cpu_count() or 1)
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d = datas[0]
    d.qpos[:6] = Q_TOOL_DOWN
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, x0, spec)
    n_phys = steps * max(1, round(cfg.cycle / cfg.mujoco.timestep))
    ctrl = np.tile(np.asarray(Q_TOOL_DOWN), (n, n_phys, 1))
    ctrl[..., 2] += 1e-4  # press a little: contacts are active
    x0s = np.tile(x0, (n, 1))
    rollout.rollout(m, datas, x0s[:, :], ctrl[:, :2], persistent_pool=True)  # warm-up
    t0 = time.perf_counter()
    rollout.rollout(m, datas, x0s, ctrl, persistent_pool=True)
    dt = time.perf_counter() - t0
    rollout.shutdown_persistent_pool()
    return {"worlds": n, "seconds": dt, "env_steps_per_s": n * steps / dt, "threads": nthread, "physics_only": True}


@command("bench envs", BenchEnvsConfig, add_arguments=_args)
def bench_envs(cfg: BenchEnvsConfig, ctx: RunContext) -> dict:
    """Run the benchmark rows; returns them with the device description."""
    from tqdm.auto import tqdm

    dev = ctx.device
    cuda = dev.is_cuda
    aw = cfg.analytic_worlds or ((1024, 16384, 131072, 1048576) if cuda else (1024, 8192, 32768))
    mw = cfg.mujoco_worlds or ((4096, 16384, 65536) if cuda else (16,))
    steps, warm, loop_n, mjc_n = cfg.steps, cfg.warmup, cfg.loop_envs, cfg.mujoco_c_worlds
    if cfg.quick:
        aw, mw, steps, warm, loop_n, mjc_n = (64,), (2,), 3, 1, 2, 2
    base = ContactEnvConfig(invalid_action="clip")
    mj = dataclasses.replace(base, plant="mujoco")
    rows: list[dict] = []
    jobs = [("analytic vector", B) for B in aw] + [("python loop", loop_n)] + [("mujoco vector", B) for B in mw]
    jobs += [("mujoco C", mjc_n)]
    for name, n in tqdm(jobs, desc="bench envs", disable=ctx.json, leave=False):
        if n <= 0:
            continue
        try:
            if name == "analytic vector":
                rows.append({"row": name, **_time_vector(base, n, steps, warm, dev, False)})
                if cuda and cfg.cuda_graph:
                    log.info("%s: %s", name, rows[-1])
                    name = "analytic graph"
                    rows.append({"row": name, **_time_vector(base, n, steps, warm, dev, True)})
            elif name == "python loop":
                rows.append({"row": name, **_time_loop(base, n, steps, warm)})
            elif name == "mujoco vector":
                rows.append({"row": name, **_time_vector(mj, n, steps, warm, dev, False)})
            else:
                rows.append({"row": name, **_time_mujoco_c(mj, n, steps)})
        except Exception as e:  # noqa: BLE001 - one failing row must not lose the others' numbers
            log.exception("%s at %d worlds failed", name, n)
            rows.append({"row": name, "worlds": n, "error": f"{type(e).__name__}: {e}"})
        log.info("%s: %s", name, rows[-1])
    lines = ["| row | worlds | env-steps/s | CUDA graph |", "|---|---|---|---|"]
    for r in rows:
        rate = f"{r['env_steps_per_s']:,.0f}" if "env_steps_per_s" in r else f"failed: {r['error']}"
        lines.append(f"| {r['row']} | {r['worlds']} | {rate} | {r.get('cuda_graph', '')} |")
    table = "\n".join(lines) + "\n"
    atomic_write_text(ctx.path("bench_envs.md"), table)
    device_name = torch.cuda.get_device_name(dev.torch) if cuda else f"CPU ({os.cpu_count()} threads)"
    out = {"device_name": device_name, "torch_threads": torch.get_num_threads(), "rows": rows}
    atomic_write_json(ctx.path("bench_envs.json"), out)
    if not ctx.json:
        print(table)  # the CLI's table (train is the application layer)
    return out
