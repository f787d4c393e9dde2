"""Sharded evaluation without Ray: shards of any size give the unsharded per-world numbers bit for bit.

References: :func:`envs.evaluate_params` (chunked, early stop of all-unstable chunks) for the tuner's shards; the
one-batch ``simulate`` of ``cfw plaster run`` for the plastering shards. Ray itself is tested in test_scale_ray.py.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
from envs._tuning import TuneConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def worlds():
    """80 candidate worlds: 40 draws unstable early at 1e7 N/m, then 40 draws (stable and not) at 1e3 N/m."""
    tc = TuneConfig(quick=True).resolved()
    env = dataclasses.replace(tc.env, target_force=(20.0, 20.0), episode_seconds=0.4, profile="step")
    lo, hi = _bounds(env)
    # near the soft, light, high-gain corner: unstable within the first check at 1e7 N/m
    corner = lo + (hi - lo) * np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    fast = np.clip(corner + (hi - lo) * np.random.default_rng(0).uniform(-0.05, 0.05, (40, 5)), lo, hi)
    m = envs.evaluate_params(env, fast, np.full(40, 1e7), "cpu", 0)
    assert m["unstable"].all() and (m["steps"] < env.max_steps).all(), "the corner sets should stop early"
    lp = np.concatenate([fast, param_draws(env, 40, seed=0)])
    K = np.repeat([1e7, 1e3], 40)
    return env, lp, K


def _bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` of the env's log10 parameters, in ``envs.PARAM_NAMES`` order."""
    space = envs.ImpedanceSpace(env.bounds)
    return space.lo.numpy(), space.hi.numpy()


def param_draws(env, n: int, seed: int) -> np.ndarray:
    """``(n, 5)`` log10 parameter sets drawn uniformly within the env's bounds (stable and unstable ones)."""
    lo, hi = _bounds(env)
    return np.random.default_rng(seed).uniform(lo, hi, (n, len(lo)))


def _assert_same(ref: dict, got: dict, what: str) -> None:
    assert set(ref) == set(got), what
    for k in ref:
        assert ref[k].dtype == got[k].dtype, f"{what}: {k} dtype"
        np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{what}: {k} differs (expected bit for bit)")


def test_evaluate_params_chunks_do_not_alias(worlds):
    env, lp, K = worlds
    whole = envs.evaluate_params(env, lp[36:48], K[36:48], "cpu", 5, max_batch=4)
    parts = [envs.evaluate_params(env, lp[a : a + 4], K[a : a + 4], "cpu", 5 + a - 36) for a in (36, 40, 44)]
    _assert_same({k: np.concatenate([p[k] for p in parts]) for k in whole}, whole, "3 chunks vs 3 calls")
    assert whole["env_stiffness"][0] == 1e7 and whole["env_stiffness"][-1] == 1e3


@pytest.mark.parametrize("max_batch, shard", [(16, 7), (0, 30)])
def test_shards_reproduce_the_chunked_run_with_its_early_stops(worlds, max_batch, shard):
    env, lp, K = worlds
    ref = envs.evaluate_params(env, lp, K, "cpu", 11, max_batch=max_batch, record=True)
    if max_batch:  # the case this reproduces: whole chunks stopped early, their unstable worlds' metrics frozen there
        assert (ref["steps"] < env.max_steps).any(), "no chunk stopped early: the test lost its point"
        assert np.isnan(ref["force"][ref["steps"] < env.max_steps, -1]).all()
    w = envs.PinnedWorlds("cpu")
    run = envs.ShardedEvaluate(envs.local_map(w), workers=3, shard_worlds=shard, align=1)  # odd sizes on purpose
    got = run(env, lp, K, "cpu", 11, max_batch, True)
    _assert_same(ref, got, f"max_batch={max_batch}, shards of {shard}")
    assert w.warm()["built"] <= 2, "one warm batch for the shards of a call (and one for an unpadded last shard)"


def test_sharded_evaluate_rejects_bad_sizes():
    with pytest.raises(ValueError, match="workers = 0"):
        envs.ShardedEvaluate(envs.local_map(envs.PinnedWorlds()), workers=0)
    with pytest.raises(ValueError, match="shard_worlds = -1"):
        envs.ShardedEvaluate(envs.local_map(envs.PinnedWorlds()), shard_worlds=-1)


def test_scale_options_name_the_bad_value():
    from train._scale import ScaleOptions, scale_options

    assert scale_options({"scale": None}) is None
    assert scale_options({"scale": "auto", "scale_workers": 4}) == ScaleOptions("auto", 4, 0, 1)
    for opts, msg in [
        ({"scale": " "}, "--scale ' '"),
        ({"scale": "local", "scale_workers": -2}, "--scale-workers -2"),
        ({"scale": "local", "scale_shard": -1}, "--scale-shard -1"),
    ]:
        with pytest.raises(ValueError, match=msg):
            scale_options(opts)


def test_scale_without_ray_says_how_to_install(monkeypatch):
    import train._scale as sc

    monkeypatch.setattr(sc, "ray_available", lambda: False)
    with pytest.raises(ValueError, match=r"cfw-learn\[scale\]"), sc.command_pool({"scale": "local"}, None, object):
        pass


def test_commands_do_not_import_ray_without_scale():
    code = ("import sys, train._cmd_tune, train._cmd_plaster, train._shard_plaster, train._scale, envs; "
            "sys.exit(1 if 'ray' in sys.modules else 0)")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"importing the commands imported Ray:\n{r.stderr[-2000:]}"


@pytest.mark.slow
def test_plaster_shards_equal_one_batch():
    from train._shard_plaster import PlasterWorlds, sharded_simulate
    from train.experiments.plastering import _mode_cell, simulate

    cell = dataclasses.replace(envs.PlasterConfig(), duration_s=0.3, step_time_s=(0.2, 0.2))
    cell = _mode_cell(cell, "oracle")
    ref = simulate(cell, 10, 40, "cpu", graph=False)
    w = PlasterWorlds("cpu", graph=False)
    # shards of 8 (aligned to 8, the AVX2/AVX-512 double width × unroll the CPU kernels use) and the last 2 unpadded
    got = sharded_simulate(envs.local_map(w), workers=2, align=8)(cell, 10, 40, "cpu")
    assert w.built == 2
    for part in ("log", "per_world"):
        for k in ref[part]:
            np.testing.assert_array_equal(got[part][k], ref[part][k], err_msg=f"{part}[{k}]")
    np.testing.assert_array_equal(got["step_s"], ref["step_s"])
    assert got["summary"] == ref["summary"]
