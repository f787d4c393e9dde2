"""``cfw plaster run --scale``: the seeded plastering worlds of each mode in shards on Ray actors.

World ``i`` of a run has seed ``seed + i`` and every world of a :class:`envs.PlasterBatch` evolves from its own seed
only, so a shard ``[a, b)`` run as a batch of its own seeds gives the unsharded run's trajectories for those worlds,
bit for bit when the shard keeps each world's position modulo the SIMD width: shards start at multiples of 64
worlds, hold a multiple of 64 (padded with the last seed) and the last one runs unpadded, as in
:class:`envs.ShardedEvaluate` (shards of 5 + 5 worlds of a 10-world run differ from it in the last bit; 8 + 2 do
not).
The driver concatenates the 100 Hz logs (along the world axis), the step positions and the contact-loss and
instability counts, and computes the per-world metrics and the summary from them on its own device, as
:meth:`envs.PlasterBatch.run` does (the metrics' FFT is batched over the worlds: computed per shard, it would differ
in the last bits).

:class:`PlasterWorlds` is one actor's worker object: it keeps one batch per (mode cell, shard size) — its CUDA
graph captured once, re-seeded in place for every shard (:meth:`envs.PlasterBatch.reseed`) — and the estimator
loaded once. The ``cnn`` mode renders from a :class:`knife_net.KnifeStream` seeded per *batch* (its first world's
seed), not per world: a sharded ``cnn`` run draws other scenes than an unsharded one (same distribution, other
numbers), and its batch is built anew for every shard.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

__all__ = ["PlasterWorlds", "plaster_simulate", "sharded_simulate"]


class PlasterWorlds:
    """Warm plastering worlds on one device (the worker object of a ``cfw plaster run --scale`` actor).

    Args:
        device: where the worlds run (``cuda`` in a GPU actor: the card Ray gave it).
        checkpoint: the ``cnn`` mode's estimator (``pretrained`` or a checkpoint path).
        graph: capture the 100 ms pattern as a CUDA graph (CUDA only).
        cache: batches kept warm.
    """

    def __init__(self, device: Any = "cpu", checkpoint: str = "pretrained", graph: bool = True, cache: int = 4) -> None:
        from cfw_learn import resolve_device

        self.device = resolve_device(device)
        self.checkpoint, self.graph, self.cache = checkpoint, graph, cache
        self._est: Any = None
        self._batches: OrderedDict[str, Any] = OrderedDict()
        self.built = 0

    def _estimator(self) -> Any:
        if self._est is None:
            from .experiments.plastering import _estimator

            self._est = _estimator(self.checkpoint, self.device)
        return self._est

    def _batch(self, cell: Any, seeds: np.ndarray, size: int) -> Any:
        import envs

        key = json.dumps([cell.to_dict(), size], sort_keys=True, default=str)
        cnn = cell.estimator == "cnn"
        b = None if cnn else self._batches.pop(key, None)
        if b is None:
            est = self._estimator() if cnn else None
            b = envs.PlasterBatch(cell, size, self.device, seeds=torch.as_tensor(seeds), estimator=est)
            if self.graph and b.device.is_cuda:
                b.capture()
            self.built += 1
        else:
            b.reseed(seeds)
        if not cnn:
            self._batches[key] = b
            while len(self._batches) > self.cache:
                self._batches.popitem(last=False)
        return b

    def run(self, cell: Any, seeds: np.ndarray, size: int) -> dict[str, Any]:
        """The worlds of ``seeds`` (``n <= size``; the batch is padded with the last seed): per world and logs."""
        seeds = np.asarray(seeds, dtype=np.int64)
        n = len(seeds)
        if not 1 <= n <= size:
            raise ValueError(f"shard of {n} worlds in a batch of size {size}: expected 1 <= n <= size")
        padded = np.concatenate([seeds, np.full(size - n, seeds[-1])])
        b = self._batch(cell, padded, size)
        r = b.run()
        host = lambda v: v.detach().to("cpu", copy=True).numpy()  # noqa: E731 - .cpu() aliases on the CPU
        return {
            "counts": {k: host(r["per_world"][k][:n]) for k in ("contact_losses", "unstable")},
            "log": {k: host(v[:, :n]) for k, v in r["log"].items()},
            "step_s": host(r["step_s"][:n]),
            "worlds": n,
            "world_steps": n * int(r["log"]["incl"].shape[0]) * 10,  # 1 kHz plant ticks: 10 per 100 Hz log row
        }


def sharded_simulate(
    map_shards: Callable[..., list[Any]], workers: int, shard_worlds: int = 0, align: int = 64
) -> Callable[..., dict]:
    """A ``simulate(cell, worlds, seed, ...)`` of :mod:`train.experiments.plastering` that runs its worlds in shards.

    Shards hold ``shard_worlds`` worlds (0: ``ceil(worlds / workers)``) rounded up to a multiple of ``align``; the
    device, checkpoint and graph options are the pool's (its worker objects were built with them).
    """

    def simulate(
        cell: Any,
        worlds: int,
        seed: int,
        device: Any = None,
        checkpoint: str = "pretrained",
        graph: bool = True,
        progress: Any = None,
    ) -> dict[str, Any]:
        import envs
        from cfw_learn import resolve_device

        dev = resolve_device(device or "cpu").torch
        S = min(-(-(shard_worlds or math.ceil(worlds / workers)) // align) * align, worlds)
        seeds = np.arange(seed, seed + worlds, dtype=np.int64)
        tasks = [(cell, seeds[a : a + S], min(S, worlds - a)) for a in range(0, worlds, S)]  # the last: unpadded
        res = map_shards("run", tasks)
        log = {k: np.concatenate([r["log"][k] for r in res], axis=1) for k in res[0]["log"]}
        step_s = np.concatenate([r["step_s"] for r in res])
        t = lambda v: torch.from_numpy(v).to(dev)  # noqa: E731
        pw = envs.episode_metrics({k: t(v) for k, v in log.items()}, cell, t(step_s))
        pw.update({k: t(np.concatenate([r["counts"][k] for r in res])) for k in ("contact_losses", "unstable")})
        return {"per_world": {k: v.cpu().numpy() for k, v in pw.items()}, "summary": envs.plaster_summary(pw),
                "log": log, "step_s": step_s}  # fmt: skip

    return simulate


@contextlib.contextmanager
def plaster_simulate(ctx: Any, checkpoint: str, graph: bool, default: Callable[..., dict]) -> Iterator[Callable]:
    """The ``simulate`` of a ``cfw plaster run``: ``default`` (one process) or, with ``--scale``, a sharded one.

    The sharded one is :func:`sharded_simulate` on a pool of :class:`PlasterWorlds` actors (``scale.json`` into
    ``ctx.out``).
    """
    from ._scale import command_pool

    factory = functools.partial(PlasterWorlds, checkpoint=checkpoint, graph=graph)
    with command_pool(getattr(ctx, "options", None) or {}, ctx.device, factory, ctx.out) as (pool, opts):
        if pool is None or opts is None:
            yield default
        else:
            yield sharded_simulate(pool.map, pool.size, opts.shard_worlds)
