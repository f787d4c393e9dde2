""":class:`ShardPool`: warm Ray actors, one worker object each, that run shards of worlds (see :mod:`train._scale`).

Ray is imported only when a pool starts. The workers get this checkout on their ``PYTHONPATH``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._shard_worker import _Call, _Worker

log = logging.getLogger(__name__)


_CODE_ROOT = str(Path(__file__).resolve().parents[1])  # the folder holding train/, envs/, ... of this checkout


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
