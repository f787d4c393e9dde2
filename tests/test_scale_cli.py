"""``cfw tune impedance --quick --scale local`` writes the same results file as the run without ``--scale``.

The scaled run starts its own local Ray instance (real raylet and workers) and shuts it down; the reference is the
same command without ``--scale`` in this process.
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip("ray", reason="Ray is the [scale] extra: pip install 'cfw-learn[scale]'")

from train.cli import main  # noqa: E402

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]


def test_tune_quick_scale_local_gives_the_same_results_file(tmp_path):
    import ray

    assert not ray.is_initialized()
    base = ["tune", "impedance", "--quick", "--device", "cpu", "--json"]
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    assert main([*base, "--out", str(tmp_path / "scaled"), "--scale", "local", "--scale-workers", "2"]) == 0
    assert not ray.is_initialized(), "the command shut down the instance it started"
    for f in ("results.json", "results.md"):
        assert (tmp_path / "scaled" / f).read_bytes() == (tmp_path / "plain" / f).read_bytes(), f
    assert not (tmp_path / "plain" / "scale.json").exists()
    s = json.loads((tmp_path / "scaled" / "scale.json").read_text())
    assert s["address"] == "local" and s["workers"] == 2 and s["nodes"] == 1
    worlds = json.loads((tmp_path / "plain" / "metrics.json").read_text())["worlds_evaluated"] + 8 * 8  # + the map
    assert s["throughput"]["worlds"] == worlds and s["per_shard_s"]["n"] == len(s["shards"]) >= 6
    assert s["throughput"]["world_steps_per_s"] > 0
