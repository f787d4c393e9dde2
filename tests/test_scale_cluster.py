"""A two-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: two raylets) runs shards on both nodes.

Reference: the same worlds evaluated in this process without Ray (``envs.evaluate_params``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is the [scale] extra: pip install 'cfw-learn[scale]'")
from ray.cluster_utils import Cluster  # noqa: E402
from test_scale_shard import param_draws  # noqa: E402

import envs  # noqa: E402
from envs._tuning import TuneConfig  # noqa: E402
from train._scale import ShardPool  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def two_nodes():
    if ray.is_initialized():
        ray.shutdown()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": 128 * 1024**2})
    cluster.add_node(num_cpus=1, object_store_memory=128 * 1024**2)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    yield cluster
    ray.shutdown()
    cluster.shutdown()


def test_shards_run_on_both_nodes_with_the_unsharded_numbers(two_nodes):
    tc = TuneConfig(quick=True).resolved()
    env = dataclasses.replace(tc.env, target_force=(20.0, 20.0), episode_seconds=0.2, profile="step")
    lp = param_draws(env, 24, seed=1)
    K = np.full(len(lp), 1e4)
    ref = envs.evaluate_params(env, lp, K, "cpu", 3)
    with ShardPool(envs.PinnedWorlds, workers=2, cpus_per_worker=1.0) as pool:
        got = envs.ShardedEvaluate(pool.map, workers=2, shard_worlds=4, align=1)(env, lp, K, "cpu", 3)
        rep = pool.report()
    assert rep["nodes"] == 2 and len({n["node_id"] for n in rep["node_list"]}) == 2, rep["node_list"]
    assert {s["node_id"] for s in rep["shards"]} == {n["node_id"] for n in rep["node_list"]}, "shards on both nodes"
    assert len(rep["shards"]) == 6
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k}: two-node shards vs one process")
