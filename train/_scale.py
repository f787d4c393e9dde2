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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._shard_pool import ShardPool

__all__ = ["ScaleOptions", "ShardPool", "add_scale_arguments", "ray_available", "scale_options"]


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
