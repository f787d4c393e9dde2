"""The quick safety step of ``cfw demo``: a short Table 5.2 run at two speeds with its rerun recording."""

from __future__ import annotations

import logging
from pathlib import Path

from cfw_learn import Device, atomic_write_json

from ._table52 import Table52Config, reproduce_table52

log = logging.getLogger(__name__)


def safety_demo_step(
    device: str | Device = "cpu", out_dir: str | Path = ".", rerun_path: str | Path | None = None
) -> dict:
    """Run Table 5.2 at ``q̇0 × 1.0`` and ``× 3.0`` (160×120 camera) and write ``safety_demo.json``.

    Args:
        device: Where the kernels run.
        out_dir: Folder for ``safety_demo.json``.
        rerun_path: Optional ``.rrd`` recording (obstacle, robot, sensed voxels, swept window, hits).

    Returns:
        ``{"stop_distance_cm", "mean_cm", "min_cm", "never_below_separation", "separation_cm", …}``.
    """
    cfg = Table52Config(speed_scales=(1.0, 3.0), camera_width=160, camera_height=120)
    m = reproduce_table52(cfg, device, rerun_path)
    out = Path(out_dir)
    atomic_write_json(out / "safety_demo.json", {k: v for k, v in m.items() if k != "table"})
    log.info("safety demo: stop distances %s cm (S_d = %.0f cm)", [round(x, 2) for x in m["stop_distance_cm"]],
             m["separation_cm"])  # fmt: skip
    return {
        "stop_distance_cm": m["stop_distance_cm"],
        "mean_cm": m["mean_cm"],
        "min_cm": m["min_cm"],
        "separation_cm": m["separation_cm"],
        "never_below_separation": m["never_below_separation"],
        "speed_scales": m["speed_scales"],
        "workspace_utilization_dynamic_over_static": m["workspace_utilization_dynamic_over_static"],
        "rerun": str(rerun_path) if rerun_path is not None else None,
    }
