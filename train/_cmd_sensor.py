"""``cfw safety calibrate-sensor`` (THESIS_MAP §5.1.1): a recorded cloud, or the registered ``table5.1`` experiment."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

import safety_gpu as sg
from cfw_learn import atomic_write_json, atomic_write_text, check, load_kr10

from ._cmd_reproduce import _metrics, _run_one, _section
from ._command import RunContext, command
from .experiments._pbd import METHODS
from .experiments.table5_1 import Table51Config


@dataclasses.dataclass
class SensorConfig(Table51Config):
    """``cfw safety calibrate-sensor``: the ``table5.1`` experiment's settings, or a cloud.

    Attributes:
        cloud: ``.npy`` (N, 3) sensor-frame cloud of the robot at ``q0`` to calibrate (the first of ``methods``).
    """

    cloud: str = ""

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(self.cloud == "" or Path(self.cloud).is_file(), "cloud", self.cloud, "an existing .npy (N, 3) file")


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


@command("safety calibrate-sensor", SensorConfig, add_arguments=_args)
def calibrate_sensor(cfg: SensorConfig, ctx: RunContext) -> dict:
    """Calibrate a recorded cloud, or run Table 5.1 on simulated depth cameras; writes ``tables.md``."""
    if cfg.cloud:
        g, r = METHODS[cfg.methods[0]]
        cal = sg.calibrate_sensor(
            np.load(cfg.cloud),
            load_kr10(),
            np.asarray(cfg.q0, float),
            cfg.voxel,
            global_method=g,
            refine=r,
            device=ctx.device,
        )
        reg = cal.registration
        out = {
            "T_base_sensor": cal.T_base_sensor,
            "timings_s": cal.timings,
            "fitness": reg.fitness,
            "penetration": reg.penetration,
            "accepted": reg.accepted,
            "path": reg.path,
        }
        atomic_write_json(ctx.path("sensor_extrinsics.json"), out)
        text = f"`{reg.path}`: fitness {reg.fitness:.3f}, penetration {reg.penetration:.3f}, accepted {reg.accepted}"
    else:
        sub = Table51Config(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(Table51Config)})
        res, seconds = _run_one("table5.1", sub, ctx)
        out, text = _metrics(res), _section("table5.1", res, seconds)
        atomic_write_json(ctx.path("sensor_extrinsics.json"), {k: v for k, v in res.metrics.items() if "/" in k})
    atomic_write_text(ctx.path("tables.md"), f"# Sensor calibration (§5.1.1, Table 5.1)\n\n{text.rstrip()}\n")
    return {**out, "tables_md": str(ctx.path("tables.md"))}
