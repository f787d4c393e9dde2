"""The quick tuning step of ``cfw demo``: a small ``tune impedance`` sweep with its stability-map PNG."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from cfw_learn import Device, atomic_write_json, resolve_device

from ._plots import plot_responses, plot_stability_map
from ._tuning import TuneConfig, stability_map, tune_impedance

__all__ = ["demo_step"]

log = logging.getLogger(__name__)


def demo_step(device: str | Device | None = "cpu", out_dir: str | Path = ".") -> dict:
    """Tune the impedance for 1e3 / 1e5 / 1e7 N/m (quick profile) and draw the stability map.

    Writes ``tune_stability_map.png``, ``tune_responses.png`` and ``tune_demo.json`` into ``out_dir``
    (about half a minute on a 2-core CPU).

    Args:
        device: Where the worlds run.
        out_dir: Output folder (created).

    Returns:
        JSON-ready summary: per stiffness whether the spec is met and the worst-case metrics, the map's
        agreement with the loop model, the file paths and the wall time.
    """
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tc = dataclasses.replace(TuneConfig(quick=True), cem_iterations=2, cem_population=32)
    res = tune_impedance(tc, dev, progress=False)
    smap = stability_map(tc, dev, progress=False)
    png = plot_stability_map(smap, out / "tune_stability_map.png")
    resp = plot_responses(res, out / "tune_responses.png")
    summary = {
        "device": str(dev),
        "per_stiffness": [
            {"env_stiffness": r["env_stiffness"], "meets_spec": r["meets_spec"], **r["metrics_worst_of_seeds"]}
            for r in res["per_stiffness"]
        ],
        "map_agreement": smap["agreement"],
        "stability_map": str(png),
        "responses": str(resp),
        "wall_s": time.perf_counter() - t0,
    }
    atomic_write_json(out / "tune_demo.json", summary)
    log.info("tuning demo: %s in %.1f s", [r["meets_spec"] for r in summary["per_stiffness"]], summary["wall_s"])
    return summary
