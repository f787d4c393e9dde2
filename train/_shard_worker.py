"""The body of one :class:`~train._shard_pool.ShardPool` actor and the record of one pool call."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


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
