"""Sharded sweeps on Ray: a pool of warm actors, one per GPU (or CPU worker), that evaluate shards of worlds.

A command that evaluates many independent worlds (``cfw tune impedance``, its stability map, ``cfw plaster run``)
hands them to :class:`ShardPool` with ``--scale local|auto|ADDRESS``:

* ``local`` starts a new Ray instance on this machine (real raylet and worker processes, not Ray's local mode);
  ``auto`` joins the cluster this machine belongs to (``ray start --head`` / ``ray start --address``); anything else
  is a Ray address (``HOST:PORT`` or ``ray://HOST:10001``). Where Ray is already initialized in this process (a
  test, a sweep trial), the pool uses that instance and leaves it running.
* One actor per worker holds one *worker object* built by a picklable factory on its node (e.g. an evaluator that
  keeps its batch, its CUDA graph and the process's Warp kernel cache). On CUDA each actor asks for one GPU (Ray
  sets its ``CUDA_VISIBLE_DEVICES``, so ``cuda`` in the actor is its own card); on the CPU each asks for one CPU and
  runs torch on ``threads`` threads. Actors are spread over the nodes (Ray's ``SPREAD`` strategy).
* :meth:`ShardPool.map` sends one task per shard to the next idle actor (one in flight per actor: a slow node takes
  fewer shards) and returns the results in task order, so the gathered output never depends on which worker ran
  which shard. Every shard's compute seconds, worker and node are kept for ``scale.json`` (:meth:`ShardPool.report`).

Ray is imported only here and only when a pool starts: without ``--scale`` a command never imports it. The code must
be importable on every node: on this machine the workers get this checkout on their ``PYTHONPATH``; on a cluster,
install the same version on every node or share the checkout at the same path (docs/SCALE.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["ScaleOptions", "ShardPool", "add_scale_arguments", "ray_available", "scale_options"]

_CODE_ROOT = str(Path(__file__).resolve().parents[1])  # the folder holding train/, envs/, ... of this checkout


def ray_available() -> bool:
    """Whether Ray can be imported (the ``[scale]`` extra)."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


@dataclass
class ScaleOptions:
    """Where and how wide a sharded run goes (the ``--scale*`` flags; not part of any config).

    Attributes:
        address: ``local`` (a new instance on this machine), ``auto`` (the cluster this machine is in) or a Ray
            address (``HOST:PORT``, ``ray://HOST:PORT``).
        workers: actors (0: one per GPU of the cluster on CUDA, one per CPU on the CPU).
        shard_worlds: worlds per shard (0: the device's batch, or fewer so that every worker gets a shard).
        threads: torch threads in each CPU actor.
    """

    address: str = "local"
    workers: int = 0
    shard_worlds: int = 0
    threads: int = 1

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad option."""
        if not isinstance(self.address, str) or not self.address.strip():
            raise ValueError(f"--scale {self.address!r}: expected local, auto or a Ray address (HOST:PORT)")
        for name, flag in (("workers", "--scale-workers"), ("shard_worlds", "--scale-shard")):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{flag} {v!r}: expected an integer >= 0 (0 = auto)")
        if not isinstance(self.threads, int) or self.threads < 1:
            raise ValueError(f"--scale-threads {self.threads!r}: expected an integer >= 1")


def add_scale_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--scale`` flags of a command that shards its worlds (run options: ``ctx.options``, never the config)."""
    g = p.add_argument_group("scale-out (Ray; the [scale] extra)")
    g.add_argument("--scale", dest="opt_scale", default=None, metavar="local|auto|ADDRESS",
                   help="shard the worlds over Ray actors: a new local instance, this cluster, an address")  # fmt: skip
    g.add_argument("--scale-workers", dest="opt_scale_workers", type=int, default=0, metavar="N",
                   help="actors (default: one per GPU on CUDA, one per CPU on the CPU)")  # fmt: skip
    g.add_argument("--scale-shard", dest="opt_scale_shard", type=int, default=0, metavar="WORLDS",
                   help="worlds per shard (default: the device batch, split so each worker gets one)")  # fmt: skip
    g.add_argument("--scale-threads", dest="opt_scale_threads", type=int, default=1, metavar="N",
                   help="torch threads per CPU actor (default 1)")  # fmt: skip


def scale_options(options: dict[str, Any]) -> ScaleOptions | None:
    """The :class:`ScaleOptions` of a command's run options, or ``None`` without ``--scale``."""
    if options.get("scale") is None:
        return None
    s = ScaleOptions(
        address=str(options["scale"]),
        workers=int(options.get("scale_workers") or 0),
        shard_worlds=int(options.get("scale_shard") or 0),
        threads=int(1 if options.get("scale_threads") is None else options["scale_threads"]),
    )
    s.validate()
    return s


class _Worker:
    """The actor body: one worker object, built on the node, called by method name."""

    def __init__(self, factory: Callable[[], Any], threads: int | None) -> None:
        if threads is not None:
            import torch

            torch.set_num_threads(threads)
        self.obj = factory()

    def info(self) -> dict[str, Any]:
        import ray

        ctx = ray.get_runtime_context()
        return {
            "node_id": ctx.get_node_id(),
            "ip": ray.util.get_node_ip_address(),
            "pid": os.getpid(),
            "gpu_ids": [str(g) for g in ray.get_gpu_ids()],
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        }

    def call(self, method: str, *args: Any) -> tuple[Any, float]:
        t0 = time.perf_counter()
        out = getattr(self.obj, method)(*args)
        return out, time.perf_counter() - t0


@dataclass
class _Call:
    name: str
    tasks: int
    workers: int
    wall_s: float
    worlds: int
    world_steps: int


@dataclass
class ShardPool:
    """Warm Ray actors, one worker object each (see the module docstring).

    Args:
        factory: picklable zero-argument callable that builds the worker object on the actor's node.
        address: ``local`` | ``auto`` | a Ray address (ignored when Ray is already initialized here).
        workers: actors (0: one per GPU with ``gpus_per_worker > 0``, else one per ``cpus_per_worker`` CPUs).
        gpus_per_worker: GPUs each actor asks for (logical on a machine started with ``num_gpus``).
        cpus_per_worker: CPUs each actor asks for (fractions allowed).
        threads: torch threads in each actor (``None``: leave them; the actor then need not import torch).
        local_cpus: CPUs of a new ``local`` instance (0: ``max(workers, os.cpu_count())``).
        local_gpus: GPUs of a new ``local`` instance (``None``: Ray's detection).
        start_timeout_s: how long :meth:`start` waits for every actor to come up (their factories included) before
            it raises ``RuntimeError`` naming the resources asked for and free.
    """

    factory: Callable[[], Any]
    address: str = "local"
    workers: int = 0
    gpus_per_worker: float = 0.0
    cpus_per_worker: float = 1.0
    threads: int | None = 1
    local_cpus: int = 0
    local_gpus: int | None = None
    start_timeout_s: float = 600.0
    actors: list[Any] = field(default_factory=list, init=False)
    info: list[dict[str, Any]] = field(default_factory=list, init=False)
    shards: list[dict[str, Any]] = field(default_factory=list, init=False)
    calls: list[_Call] = field(default_factory=list, init=False)
    start_s: float = field(default=0.0, init=False)
    _owns_ray: bool = field(default=False, init=False)

    # ------------------------------------------------------------------------------------------ life cycle
    def __enter__(self) -> ShardPool:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def start(self) -> ShardPool:
        """Connect to (or start) Ray and start the actors; returns ``self``."""
        import ray

        if self.gpus_per_worker < 0 or self.cpus_per_worker < 0 or self.gpus_per_worker + self.cpus_per_worker <= 0:
            raise ValueError(
                f"gpus_per_worker={self.gpus_per_worker}, cpus_per_worker={self.cpus_per_worker}: "
                "expected >= 0 each and an actor that asks for something"
            )
        t0 = time.perf_counter()
        if not ray.is_initialized():
            self._init_ray(ray)
        res = ray.cluster_resources()
        n = self.workers
        if n <= 0:
            if self.gpus_per_worker > 0:
                n = int(res.get("GPU", 0) // self.gpus_per_worker)
                if n < 1:
                    raise ValueError(f"--scale on CUDA: the Ray cluster has no GPUs ({res.get('GPU', 0)})")
            else:
                n = max(1, int(res.get("CPU", 1) // self.cpus_per_worker))
        remote = ray.remote(_Worker).options(
            num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker, scheduling_strategy="SPREAD"
        )
        self.actors = [remote.remote(self.factory, self.threads) for _ in range(n)]
        try:  # waits for every actor (and its factory); an actor the cluster cannot place would wait forever
            self.info = ray.get([a.info.remote() for a in self.actors], timeout=self.start_timeout_s)
        except ray.exceptions.GetTimeoutError as e:
            self.close()
            raise RuntimeError(
                f"scale: {n} workers of {self.cpus_per_worker} CPU / {self.gpus_per_worker} GPU each did not start "
                f"within start_timeout_s = {self.start_timeout_s} s; the cluster has {ray.available_resources()} "
                f"free of {res} (fewer workers, or free the resources other actors hold)"
            ) from e
        self.start_s = time.perf_counter() - t0
        nodes = {i["node_id"] for i in self.info}
        log.info("scale: %d workers on %d node(s), started in %.1f s", n, len(nodes), self.start_s)
        return self

    def _init_ray(self, ray: Any) -> None:
        env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (_CODE_ROOT, os.environ.get("PYTHONPATH")) if p)}}
        kw: dict[str, Any] = {"runtime_env": env, "include_dashboard": False, "log_to_driver": False}
        if self.address == "local":
            need = max(1, self.workers) * self.cpus_per_worker
            kw["num_cpus"] = self.local_cpus or max(int(need + 0.999), os.cpu_count() or 1)
            if self.local_gpus is not None:
                kw["num_gpus"] = self.local_gpus
            kw["object_store_memory"] = 256 * 1024**2
        ray.init(address=self.address, **kw)
        self._owns_ray = True

    def close(self) -> None:
        """Stop the actors; shut Ray down if this pool started it."""
        import ray

        for a in self.actors:
            with contextlib.suppress(Exception):
                ray.kill(a)
        self.actors = []
        if self._owns_ray:
            ray.shutdown()
            self._owns_ray = False

    # ------------------------------------------------------------------------------------------ work
    @property
    def size(self) -> int:
        """Number of actors."""
        return len(self.actors)

    def broadcast(self, method: str, *args: Any) -> list[Any]:
        """``worker_object.method(*args)`` on every actor (in actor order); not counted as shards."""
        import ray

        return [v for v, _ in ray.get([a.call.remote(method, *args) for a in self.actors])]

    def map(
        self,
        method: str,
        tasks: Sequence[tuple[Any, ...]],
        on_done: Callable[[int, Any], None] | None = None,
        name: str | None = None,
        workers: int | None = None,
    ) -> list[Any]:
        """Call ``worker_object.method(*task)`` for every task on the next idle actor; results in task order.

        A result that is a dict with ``"worlds"`` / ``"world_steps"`` entries is counted in the throughput. An
        exception in a shard is raised here (Ray keeps its type: a ``ValueError`` stays a ``ValueError``).
        ``workers`` uses only the first that many actors (a scaling curve on one pool).
        """
        import ray

        if not self.actors:
            raise ValueError("ShardPool.map: the pool is not started (use it as a context manager or call start())")
        n = len(self.actors) if workers is None else workers
        if not isinstance(n, int) or not 1 <= n <= len(self.actors):
            raise ValueError(f"workers = {workers!r}: expected an integer in [1, {len(self.actors)}]")
        t0 = time.perf_counter()
        results: list[Any] = [None] * len(tasks)
        todo: deque[int] = deque(range(len(tasks)))
        idle: deque[int] = deque(range(n))
        pending: dict[Any, tuple[int, int]] = {}
        call = len(self.calls)
        worlds = steps = 0
        while todo or pending:
            while todo and idle:
                w, i = idle.popleft(), todo.popleft()
                pending[self.actors[w].call.remote(method, *tasks[i])] = (i, w)
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i, w = pending.pop(ref)
                value, secs = ray.get(ref)
                results[i] = value
                idle.append(w)
                nw = int(value.get("worlds", 0)) if isinstance(value, dict) else 0
                ns = int(value.get("world_steps", 0)) if isinstance(value, dict) else 0
                worlds, steps = worlds + nw, steps + ns
                self.shards.append({"call": call, "task": i, "worker": w, "node_id": self.info[w]["node_id"],
                                    "seconds": secs, "worlds": nw, "world_steps": ns})  # fmt: skip
                if on_done is not None:
                    on_done(i, value)
        self.calls.append(_Call(name or method, len(tasks), n, time.perf_counter() - t0, worlds, steps))
        return results

    # ------------------------------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        """The ``scale.json`` record: workers, nodes, per-shard seconds, throughput."""
        nodes: dict[str, dict[str, Any]] = {}
        for w, i in enumerate(self.info):
            nodes.setdefault(i["node_id"], {"node_id": i["node_id"], "ip": i["ip"], "workers": []})["workers"].append(w)
        secs = [s["seconds"] for s in self.shards]
        wall = sum(c.wall_s for c in self.calls)
        worlds = sum(c.worlds for c in self.calls)
        steps = sum(c.world_steps for c in self.calls)
        busy = [sum(s["seconds"] for s in self.shards if s["worker"] == w) for w in range(len(self.info))]
        return {
            "workers": len(self.info),
            "nodes": len(nodes),
            "gpus_per_worker": self.gpus_per_worker,
            "cpus_per_worker": self.cpus_per_worker,
            "threads_per_worker": self.threads,
            "start_s": self.start_s,
            "node_list": list(nodes.values()),
            "worker_list": [{"worker": w, **i} for w, i in enumerate(self.info)],
            "calls": [c.__dict__ for c in self.calls],
            "shards": self.shards,
            "per_shard_s": {
                "n": len(secs),
                "mean": sum(secs) / len(secs) if secs else 0.0,
                "min": min(secs, default=0.0),
                "max": max(secs, default=0.0),
            },
            "busy_s_per_worker": busy,
            "throughput": {
                "wall_s": wall,
                "worlds": worlds,
                "world_steps": steps,
                "worlds_per_s": worlds / wall if wall > 0 else 0.0,
                "world_steps_per_s": steps / wall if wall > 0 else 0.0,
                "utilization": sum(busy) / (wall * len(busy)) if wall > 0 and busy else 0.0,
            },
        }


@contextlib.contextmanager
def command_pool(
    options: dict[str, Any], device: Any, factory: Callable[[Any], Any], out: Path | None = None
) -> Iterator[tuple[ShardPool | None, ScaleOptions | None]]:
    """A started :class:`ShardPool` for a command's ``--scale`` options (``(None, None)`` without ``--scale``).

    ``factory(device_spec)`` builds the worker object on the actor's node: ``"cuda"`` (the actor's own card) when
    the command runs on CUDA, else ``"cpu"``. On exit the pool's :meth:`~ShardPool.report` is written to
    ``out/scale.json`` (atomically) and the pool is closed.
    """
    opts = scale_options(options)
    if opts is None:
        yield None, None
        return
    if not ray_available():
        raise ValueError(f"--scale {opts.address}: Ray is not installed (pip install 'cfw-learn[scale]')")
    import functools

    cuda = bool(getattr(device, "is_cuda", False))
    pool = ShardPool(  # on CUDA an actor asks for its GPU only (its Python process needs no CPU slot of its own)
        functools.partial(factory, "cuda" if cuda else "cpu"),
        address=opts.address,
        workers=opts.workers,
        gpus_per_worker=1.0 if cuda else 0.0,
        cpus_per_worker=0.0 if cuda else float(opts.threads),
        threads=opts.threads,
    )
    with pool:
        try:
            yield pool, opts
        finally:
            if out is not None:
                from cfw_learn import atomic_write_json

                atomic_write_json(Path(out) / "scale.json", {"address": opts.address, **pool.report()})


@contextlib.contextmanager
def sharded_evaluate(ctx: Any) -> Iterator[Callable[..., Any]]:
    """The ``evaluate`` of :func:`envs.tune_impedance` / :func:`envs.stability_map` for a command's run context.

    Without ``--scale``: :func:`envs.evaluate_params`. With it: :class:`envs.ShardedEvaluate` over a pool of
    :class:`envs.PinnedWorlds` actors (same per-world numbers); ``scale.json`` goes to ``ctx.out``.
    """
    import envs

    with command_pool(ctx.options, ctx.device, envs.PinnedWorlds, ctx.out) as (pool, opts):
        if pool is None or opts is None:
            yield envs.evaluate_params
        else:
            yield envs.ShardedEvaluate(pool.map, pool.size, opts.shard_worlds)
