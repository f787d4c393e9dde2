"""Sharded evaluation of pinned worlds: the same per-world metrics as :func:`envs.evaluate_params`, in pieces.

:func:`~envs.evaluate_params` runs ``N`` worlds in chunks of ``B = min(N, max_batch)`` (the last chunk padded with
copies of its last world), world ``i`` with noise seed ``seed + i``, and stops a chunk early at a check step (every
25th cycle) where *all* of its worlds have gone unstable. A world's trajectory depends only on its own seed and
parameters (the batch computes every world independently), but that early stop depends on the chunk: an unstable
world's metrics (peak, return, steps, …) are those at the step where its whole chunk was unstable.

:class:`ShardedEvaluate` cuts the worlds into *shards* of any size, and reproduces the chunked run bit for bit:

* shard ``[a, b)`` runs in its own batch with seeds ``seed + a …`` (seeds are global). Shards start at multiples
  of ``align`` (64) worlds and their batches hold a multiple of it — padded like a chunk — except a last shard
  that ends where the unsharded batch ends, which runs unpadded: then every world sits at the same position modulo
  the SIMD width as in the unsharded batch, and in a vectorized loop's remainder exactly when it is there too (the
  CPU kernels round the remainder differently in the last bit);
* inside a shard, the worlds of one unsharded chunk form a *group*; the shard reports, per group, the first check
  step at which the whole group is unstable, and the group's metrics at that step and every later check step
  (only for groups that are all unstable, so a normal run carries no extra data);
* the driver takes, per unsharded chunk, the latest of its groups' first all-unstable steps — the step where the
  unsharded run stopped that chunk — and uses the groups' metrics from that step (force traces end there: NaN).

:class:`PinnedWorlds` is the worker object of one Ray actor (:class:`train._scale.ShardPool`): it keeps a few
:class:`~envs.ContactBatch` objects warm (keyed by config and batch size), so shards after the first pay no set-up.
Nothing here imports Ray: the driver gets the pool's ``map`` function.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from cfw_learn import Device, resolve_device

from ._config import ContactEnvConfig
from ._core import ContactBatch

__all__ = ["ALIGN", "PinnedWorlds", "ShardedEvaluate", "chunk_worlds", "local_map"]

_CHECK = 25  # evaluate_params tests "all unstable" after every 25th cycle (k % 25 == 24)
ALIGN = 64  # shard starts and batch sizes: a multiple of every SIMD width × unroll of the CPU kernels


def _host(v: torch.Tensor) -> np.ndarray:
    """A host copy (on the CPU ``.cpu()`` returns the batch's own tensor, which later steps change in place)."""
    return v.detach().to("cpu", copy=True).numpy()


def chunk_worlds(n: int, max_batch: int, cuda: bool) -> int:
    """The chunk size of :func:`envs.evaluate_params` for ``n`` worlds (0: 4096 on the CPU, 65536 on CUDA)."""
    return min(n, max_batch or (65536 if cuda else 4096))


class PinnedWorlds:
    """Warm evaluator of pinned worlds on one device (the object a :class:`train._scale.ShardPool` actor holds).

    Args:
        device: where the worlds run (``cuda`` in a GPU actor is the card Ray gave it).
        cache: batches kept warm (least recently used dropped first).
    """

    def __init__(self, device: str | Device | None = "cpu", cache: int = 8) -> None:
        self.device = resolve_device(device)
        self.cache = cache
        self._batches: OrderedDict[str, ContactBatch] = OrderedDict()
        self.built = 0  # batches built (a warm pool builds one per distinct (config, size))

    def _batch(self, env_cfg: ContactEnvConfig, size: int) -> ContactBatch:
        key = json.dumps([env_cfg.to_dict(), size], sort_keys=True, default=str)
        b = self._batches.pop(key, None)
        if b is None:
            b = ContactBatch(env_cfg, size, self.device)
            self.built += 1
        self._batches[key] = b
        while len(self._batches) > self.cache:
            self._batches.popitem(last=False)
        return b

    def warm(self) -> dict[str, int]:
        """``{"built": batches built so far, "cached": batches kept}``."""
        return {"built": self.built, "cached": len(self._batches)}

    def run(
        self,
        env_cfg: ContactEnvConfig,
        log_params: np.ndarray,
        stiffness: np.ndarray,
        seed: int,
        size: int,
        groups: Sequence[tuple[int, int, bool]],
        record: bool = False,
    ) -> dict[str, Any]:
        """One shard: ``n`` worlds in a batch of ``size`` (padded with the last world), world ``j`` seeded ``seed + j``.

        Args:
            env_cfg: the episode's env config.
            log_params: ``(n, 5)`` log10 parameters.
            stiffness: ``(n,)`` environment stiffnesses (N/m).
            seed: seed of the shard's first world (the global ``seed + a``).
            size: batch size (``>= n``; one size for every shard of a call keeps one batch warm).
            groups: ``(lo, hi, whole)`` shard-local ranges of the unsharded chunks; ``whole``: the range is a whole
                chunk (then its early stop is decided here).
            record: also return the true contact force ``(n, steps)`` after every cycle.

        Returns:
            ``{"metrics": {name: (n,)}, "force": (n, steps) when recording, "groups": [{"first": step or -1,
            "snapshots": {step: {name: (hi - lo,)}}}], "worlds": n, "world_steps": n · steps run}``.
        """
        lp = np.atleast_2d(np.asarray(log_params, float))
        n = lp.shape[0]
        K = np.broadcast_to(np.asarray(stiffness, float), (n,))
        if not 1 <= n <= size:
            raise ValueError(f"shard of {n} worlds in a batch of size {size}: expected 1 <= n <= size")
        cover = sorted((int(lo), int(hi)) for lo, hi, _ in groups)
        tiled = all(a[1] == b[0] for a, b in zip(cover, cover[1:], strict=False))
        if not cover or cover[0][0] != 0 or cover[-1][1] != n or not tiled:
            raise ValueError(f"groups {list(groups)} do not tile the shard's {n} worlds")
        batch = self._batch(env_cfg, size)
        dev = self.device.torch
        pad = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
        batch.seed(torch.as_tensor(seed + pad))
        batch.pin(env_stiffness=K[pad], log_params=lp[pad])
        batch.reset()
        steps = env_cfg.max_steps
        trace = torch.full((steps, size), math.nan, dtype=torch.float64, device=dev) if record else None
        dummy = torch.zeros(size, 5, dtype=torch.float64, device=dev)
        first = [-1] * len(groups)
        snaps: list[dict[int, dict[str, np.ndarray]]] = [{} for _ in groups]
        done = 0
        for k in range(steps):
            batch._advance(batch.space.to_log(dummy))
            done = k + 1
            if trace is not None:
                trace[k] = batch.F_true
            if k % _CHECK != _CHECK - 1:
                continue
            unst = batch.unstable
            flags = [bool(unst[lo:hi].all()) for lo, hi, _ in groups]
            if not any(flags):
                continue
            m = batch.metrics()
            for g, (lo, hi, whole) in enumerate(groups):
                if not flags[g] or (whole and first[g] >= 0):
                    continue  # a whole chunk needs its metrics at its first all-unstable step only
                if first[g] < 0:
                    first[g] = k
                snaps[g][k] = {name: _host(v[lo:hi]) for name, v in m.items()}
            if all(flags) and all(w for _, _, w in groups):
                break  # every chunk here is whole and stopped: the unsharded run stops here too
        out: dict[str, Any] = {
            "metrics": {name: _host(v[:n]) for name, v in batch.metrics().items()},
            "groups": [{"first": f, "snapshots": s} for f, s in zip(first, snaps, strict=True)],
            "worlds": n,
            "world_steps": n * done,
        }
        if trace is not None:
            out["force"] = _host(trace.T[:n])
        return out


class ShardedEvaluate:
    """:func:`envs.evaluate_params` with its worlds cut into shards run by ``map_shards`` (same numbers).

    Args:
        map_shards: ``map_shards("run", tasks, on_done) -> results`` in task order, each task the arguments of
            :meth:`PinnedWorlds.run` (:meth:`train._scale.ShardPool.map`; or a local loop over one
            :class:`PinnedWorlds`).
        workers: shards are cut so that each of this many workers gets at least one (when ``shard_worlds`` is 0).
        shard_worlds: worlds per shard (0: ``ceil(N / workers)``), rounded up to a multiple of ``align``, at most
            the chunk size.
        align: shard starts and batch sizes are multiples of this (module docstring; 1 turns that off).
    """

    def __init__(
        self, map_shards: Callable[..., list[Any]], workers: int = 1, shard_worlds: int = 0, align: int = ALIGN
    ) -> None:
        if not isinstance(align, int) or align < 1:
            raise ValueError(f"align = {align!r}: expected an integer >= 1")
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers = {workers!r}: expected an integer >= 1")
        if not isinstance(shard_worlds, int) or shard_worlds < 0:
            raise ValueError(f"shard_worlds = {shard_worlds!r}: expected an integer >= 0 (0 = auto)")
        self.map_shards, self.workers, self.shard_worlds, self.align = map_shards, workers, shard_worlds, align

    def shard_size(self, n: int, chunk: int) -> int:
        """Worlds per shard for ``n`` worlds whose unsharded chunks hold ``chunk`` worlds."""
        s = self.shard_worlds or -(-n // self.workers)
        s = -(-s // self.align) * self.align
        return max(1, min(s, chunk, n))

    def __call__(
        self,
        env_cfg: ContactEnvConfig,
        log_params: np.ndarray,
        stiffness: np.ndarray,
        device: str | Device | None = "cpu",
        seed: int = 0,
        max_batch: int = 0,
        record: bool = False,
        progress: Any = None,
    ) -> dict[str, np.ndarray]:
        """Per-world metrics of :func:`envs.evaluate_params`, with its arguments.

        ``device`` only sets the unsharded chunk size here: the workers run on their own devices.
        """
        dev = resolve_device(device)
        lp = np.atleast_2d(np.asarray(log_params, float))
        N = lp.shape[0]
        K = np.broadcast_to(np.asarray(stiffness, float), (N,)).copy()
        if N < 1:
            raise ValueError("log_params: expected one or more worlds")
        B = chunk_worlds(N, max_batch, dev.is_cuda)
        S = self.shard_size(N, B)
        bounds = [(a, min(a + S, N)) for a in range(0, N, S)]
        tasks, layout = [], []
        for a, b in bounds:
            groups, cs = [], []
            for c in range(a // B, (b - 1) // B + 1):
                lo, hi = max(a, c * B), min(b, (c + 1) * B)
                groups.append((lo - a, hi - a, lo == c * B and hi == min((c + 1) * B, N)))
                cs.append(c)
            size = b - a if b == N and B == N else S  # the unsharded batch ends here unpadded: so does this one
            tasks.append((env_cfg, lp[a:b], K[a:b], seed + a, size, groups, record))
            layout.append(cs)

        def on_done(i: int, r: dict) -> None:
            if progress is not None:
                progress.update(int(r["worlds"]))

        results = self.map_shards("run", tasks, on_done)
        out = {name: np.concatenate([r["metrics"][name] for r in results]) for name in results[0]["metrics"]}
        if record:
            out["force"] = np.concatenate([r["force"] for r in results])
        # the chunk's stop step: the latest first-all-unstable step of its groups (none if one group never was)
        firsts: dict[int, list[int]] = {}
        for r, cs in zip(results, layout, strict=True):
            for g, c in zip(r["groups"], cs, strict=True):
                firsts.setdefault(c, []).append(int(g["first"]))
        stop = {c: max(f) if min(f) >= 0 else None for c, f in firsts.items()}
        for (a, _), r, cs, (_, _, _, _, _, groups, _) in zip(bounds, results, layout, tasks, strict=True):
            for g, c, (lo, hi, _) in zip(r["groups"], cs, groups, strict=True):
                k = stop[c]
                if k is None:
                    continue
                for name, v in g["snapshots"][k].items():
                    out[name][a + lo : a + hi] = v
                if record:
                    out["force"][a + lo : a + hi, k + 1 :] = math.nan
        return out


def local_map(worker: PinnedWorlds) -> Callable[..., list[Any]]:
    """A ``map_shards`` that runs every shard in this process on ``worker`` (the reference of the sharded path)."""

    def run(method: str, tasks: Sequence[tuple], on_done: Callable | None = None) -> list[Any]:
        out = []
        for i, t in enumerate(tasks):
            out.append(getattr(worker, method)(*t))
            if on_done is not None:
                on_done(i, out[-1])
        return out

    return run
