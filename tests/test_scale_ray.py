"""Sharded sweeps on a real local Ray instance (raylet and worker processes, not local mode), one per module.

References: the tuner run in this process without Ray (``envs.evaluate_params``) for the sharded tuner; wall-clock
arithmetic (N workers, latency-bound shards) for the orchestration scaling.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is the [scale] extra: pip install 'cfw-learn[scale]'")

import envs  # noqa: E402
from train._scale import ShardPool  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module", autouse=True)
def ray_instance():
    """One local instance for the module: 11 logical CPUs (the 8-worker curve beside the 3 actors of the warm tuner
    pool, which lives for the module) and 4 logical GPUs."""
    if ray.is_initialized():
        ray.shutdown()
    path = f"{ROOT}{os.pathsep}{ROOT / 'tests'}"  # the workers unpickle this module's Probe by reference
    ray.init(address="local", num_cpus=11, num_gpus=4, include_dashboard=False, log_to_driver=False,
             object_store_memory=256 * 1024**2, runtime_env={"env_vars": {"PYTHONPATH": path}})  # fmt: skip
    yield
    ray.shutdown()


class Probe:
    """A light worker object (no torch import): reports where it runs, sleeps like a latency-bound shard."""

    def where(self) -> dict:
        return {"pid": os.getpid(), "cvd": os.environ.get("CUDA_VISIBLE_DEVICES"), "gpus": ray.get_gpu_ids()}

    def sleep(self, seconds: float, i: int) -> dict:
        time.sleep(seconds)
        return {"i": i, "worlds": 1}

    def check(self, x: int) -> dict:
        if x > 5:
            raise ValueError(f"shard value {x} out of range")
        return {"x": x}


def _tune_cfg() -> envs.TuneConfig:
    return dataclasses.replace(envs.TuneConfig(quick=True).resolved(), cem_iterations=1, map_points=6)


@pytest.fixture(scope="module")
def unsharded():
    cfg = _tune_cfg()
    return envs.tune_impedance(cfg, "cpu", progress=False), envs.stability_map(cfg, "cpu", progress=False)


@pytest.mark.parametrize("shards", [2, 3])
def test_sharded_tuner_equals_unsharded_bit_for_bit(unsharded, shards, tuner_pool):
    import functools

    cfg = _tune_cfg()
    run = functools.partial(tuner_pool.map, workers=shards)  # the first `shards` actors of one warm pool
    ev = envs.ShardedEvaluate(run, workers=shards, align=1)  # exactly `shards` shards per call (odd sizes)
    calls = len(tuner_pool.calls)
    res = envs.tune_impedance(cfg, "cpu", progress=False, evaluate=ev)
    smap = envs.stability_map(cfg, "cpu", progress=False, evaluate=ev)
    assert json.dumps(res) == json.dumps(unsharded[0]), "tuning results differ from the unsharded run"
    assert json.dumps(smap) == json.dumps(unsharded[1]), "stability map differs from the unsharded run"
    mine = tuner_pool.calls[calls:]
    assert [c.tasks for c in mine if c.worlds >= shards] == [shards] * sum(c.worlds >= shards for c in mine)
    assert {s["worker"] for s in tuner_pool.shards[-sum(c.tasks for c in mine) :]} == set(range(shards))


@pytest.fixture(scope="module")
def tuner_pool():
    with ShardPool(envs.PinnedWorlds, workers=3, cpus_per_worker=1.0, threads=1) as pool:
        yield pool
        warm = pool.broadcast("warm")
        # warm across shards: a handful of batches per actor however many shards it ran
        assert all(w["built"] <= 8 for w in warm), warm


def test_logical_gpus_get_one_actor_each():
    with ShardPool(Probe, gpus_per_worker=1.0, cpus_per_worker=0.0, threads=None) as pool:
        assert pool.size == 4, "one actor per logical GPU of the instance"
        gpus = sorted(str(i["gpu_ids"][0]) for i in pool.info)
        assert gpus == ["0", "1", "2", "3"] and all(len(i["gpu_ids"]) == 1 for i in pool.info)
        assert sorted(i["cuda_visible_devices"] for i in pool.info) == gpus, "each actor sees its own card only"
        pool.map("sleep", [(0.3, i) for i in range(8)])
        assert {s["worker"] for s in pool.shards} == {0, 1, 2, 3}
        assert pool.report()["workers"] == 4


def test_shard_errors_keep_their_type():
    with ShardPool(Probe, workers=2, threads=None) as pool, pytest.raises(ValueError, match="shard value 7"):
        pool.map("check", [(1,), (7,), (2,)])


def test_orchestration_scales_with_workers():
    """Latency-bound shards (sleep 0.3 s, 16 shards) on 1, 2, 4, 8 workers of one pool: speed-up >= 0.9 N."""
    with ShardPool(Probe, workers=8, threads=None) as pool:
        t = {}
        for n in (1, 2, 4, 8):
            t0 = time.perf_counter()
            pool.map("sleep", [(0.3, i) for i in range(16)], workers=n)
            t[n] = time.perf_counter() - t0
    speedup = {n: t[1] / t[n] for n in t}
    assert all(speedup[n] >= 0.9 * n for n in t), f"speed-up {speedup} (wall {t})"


def test_a_pool_the_cluster_cannot_place_raises_instead_of_waiting():
    with pytest.raises(RuntimeError, match="did not start within start_timeout_s"):
        ShardPool(Probe, workers=1, cpus_per_worker=64.0, threads=None, start_timeout_s=3.0).start()
