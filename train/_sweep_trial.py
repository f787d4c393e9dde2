"""One trial of a ``cfw sweep run`` (see :mod:`train._sweep`): the command per seed in its own process, its metric."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cfw_learn import atomic_write_text

log = logging.getLogger(__name__)


_AGG = {"mean": statistics.fmean, "median": statistics.median, "max": max, "min": min}
_CODE_ROOT = str(Path(__file__).resolve().parents[1])


def dig(metrics: Any, path: str) -> float:
    """The number at dotted ``path`` of a metrics dict (``a.0.b``: list index 0).

    Raises:
        ValueError: the path is missing or does not end in a finite number.
    """
    node = metrics
    for part in path.split("."):
        if isinstance(node, list) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, dict) and part in node:
            node = node[part]
        else:
            have = (
                sorted(node) if isinstance(node, dict) else f"a list of {len(node)}" if isinstance(node, list) else node
            )
            raise ValueError(f"metric {path!r}: no {part!r} in metrics.json (found {have})")
    if isinstance(node, bool) or not isinstance(node, int | float) or not math.isfinite(node):
        raise ValueError(f"metric {path!r} = {node!r}: expected a finite number")
    return float(node)


def _safe(key: str) -> str:
    return key.replace(".", "__")


def config_id(overrides: dict[str, Any]) -> str:
    """A short stable id of a configuration (its run folder name)."""
    return hashlib.sha256(json.dumps(overrides, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _run_one(spec: dict[str, Any], overrides: dict[str, Any], seed: int, out: Path, device: str) -> dict[str, Any]:
    """One seed run of a configuration (skipped when its metrics.json exists: the resume path)."""
    done = out / "metrics.json"
    if not done.is_file():
        sets = {**spec["fixed"], **overrides, **({spec["seed_key"]: seed} if spec["seed_key"] else {})}
        cmd = [sys.executable, "-m", "train.cli", *spec["command"].split(), *spec["args"], "--out", str(out),
               "--device", device, "--json"]  # fmt: skip
        for k, v in sets.items():
            cmd += ["--set", f"{k}={json.dumps(v)}"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (_CODE_ROOT, os.environ.get("PYTHONPATH")) if p)}
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=spec["run_timeout_s"] or None)
        atomic_write_text(out.parent / f"{out.name}.log", r.stderr[-200_000:])
        if r.returncode != 0 or not done.is_file():
            raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-3000:]}")
        log.info("sweep run %s seed %d: %.1f s", out.parent.name, seed, time.perf_counter() - t0)
    return json.loads(done.read_text())


def _trial(params: dict[str, Any], spec: dict[str, Any], root: str, device: str) -> None:
    """The Tune trainable: one configuration over every seed; reports the aggregate."""
    from ray import tune

    overrides = {k: params[_safe(k)] for k in spec["space"]}
    overrides = {k: (int(v) if "int" in spec["space"][k] else v) for k, v in overrides.items()}
    cid = config_id(overrides)
    values = []
    for seed in spec["seeds"]:
        m = _run_one(spec, overrides, seed, Path(root) / "runs" / cid / f"seed_{seed}", device)
        values.append(dig(m, spec["metric"]))
    tune.report({"objective": _AGG[spec["aggregate"]](values), "values": values, "config_id": cid,
                 "overrides": json.dumps(overrides, sort_keys=True)})  # fmt: skip
