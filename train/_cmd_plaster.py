"""``cfw plaster run | identify | design | bench`` — the knife inclination loop (thesis §6.3.1, Fig 6.19/6.20).

The experiment and its analysis live in :mod:`train.experiments.plastering` (also ``cfw reproduce fig6.20``);
these commands parse, call and write.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from cfw_learn import Config, atomic_write_json, check

from ._command import RunContext, command


def _design():
    from .experiments import _plaster_design

    return _plaster_design


def _x():
    from .experiments import plastering

    return plastering


def _cell(v: Any) -> Any:
    import envs

    return v if isinstance(v, envs.PlasterConfig) else envs.PlasterConfig.from_dict(v or {})


def _quick(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None, help="smoke run")


def _run_config():
    return _x().PlasterRunConfig


def _run_args(p) -> None:
    from ._scale import add_scale_arguments

    _quick(p)
    add_scale_arguments(p)


@command("plaster run", _run_config, add_arguments=_run_args)
def run(cfg: Any, ctx: RunContext) -> dict:
    """Run the modes; print the comparison table."""
    res = _x().run(cfg, ctx)
    (sys.stderr if ctx.json else sys.stdout).write(res.table_md() + "\n")
    return {**res.metrics, "verdict": res.verdict, "rows": [dataclasses.asdict(r) for r in res.rows]}


@dataclasses.dataclass
class IdentifyConfig(Config):
    """``cfw plaster identify``: a rotation step about the tip with the loop open, fitted to Eq 6.18's form.

    Attributes:
        cell: the cell (``envs.PlasterConfig``; its impedance preset sets the inner loop).
        step_deg: size of the commanded rotation.
        seconds: simulated time (the step at 0.5 s).
    """

    cell: Any = None
    step_deg: float = 2.0
    seconds: float = 2.5

    def __post_init__(self) -> None:
        self.cell = _cell(self.cell)

    def validate(self) -> None:
        """Check the step and the duration."""
        super().validate()
        check(0.1 <= self.step_deg <= 10.0, "step_deg", self.step_deg, "in [0.1, 10] deg")
        check(1.5 <= self.seconds <= 30.0, "seconds", self.seconds, "in [1.5, 30] s")


@command("plaster identify", IdentifyConfig)
def identify(cfg: IdentifyConfig, ctx: RunContext) -> dict:
    """Fit and report next to the thesis's 1.63 / 15.25 rad/s / 0.79."""
    r = _design().identify(cfg.cell, ctx.device, cfg.step_deg, cfg.seconds)
    atomic_write_json(ctx.path("identify.json"), r)
    _plot_identify(r, ctx.path("identify.png"))
    t = r["thesis"]
    (sys.stderr if ctx.json else sys.stdout).write(
        f"gain {r['gain']:.3f} (thesis {t['gain']}), omega_n {r['omega_n']:.2f} rad/s ({t['omega_n']}), "
        f"zeta {r['zeta']:.3f} ({t['zeta']}), dead time {1e3 * r['dead_time_s']:.1f} ms\n"
    )
    return {k: r[k] for k in ("gain", "omega_n", "zeta", "dead_time_s", "rms", "thesis")}


def _plot_identify(r: dict, path) -> None:
    import numpy as np

    from controllers import SecondOrderPlant, pi_step_response  # noqa: F401
    from knife_net._train import _plt, _save_fig

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    t, y, u = (np.asarray(r[k]) for k in ("t", "y", "u"))
    ax.plot(t, np.degrees(y), label="tip tangent rotation (simulated)")
    ax.plot(t, np.degrees(u), "k--", lw=0.8, label="commanded rotation about the tip")
    ax.set(xlabel="time (s)", ylabel="deg", title=f"inner loop: K {r['gain']:.2f}, ω_n {r['omega_n']:.1f}, "
           f"ζ {r['zeta']:.2f}")  # fmt: skip
    ax.legend(fontsize=8)
    _save_fig(fig, path)


@dataclasses.dataclass
class DesignConfig(Config):
    """``cfw plaster design``: the PI by pole placement on an identified plant, with the estimate's latency.

    Attributes:
        cell: the cell (its latency sets the loop delay).
        plant: ``{gain, omega_n, zeta, dead_time_s}``; empty = run ``identify`` first.
        overshoot: target overshoot (fraction).
        settling: target settling time (s) into ``band``.
        band: settling band as a fraction of the step (0.1: ±0.5° of the 5° start error; the runs are judged
            on ±1°).
    """

    cell: Any = None
    plant: dict = dataclasses.field(default_factory=dict)
    overshoot: float = 0.05
    settling: float = 0.455
    band: float = 0.1

    def __post_init__(self) -> None:
        self.cell = _cell(self.cell)


@command("plaster design", DesignConfig)
def design(cfg: DesignConfig, ctx: RunContext) -> dict:
    """Design; prints the gains to put into ``cell.kp`` / ``cell.ki``."""
    plant = cfg.plant or _design().identify(cfg.cell, ctx.device)
    d = _design().design(plant, cfg.cell, cfg.overshoot, cfg.settling, cfg.band)
    (sys.stderr if ctx.json else sys.stdout).write(f"kp {d['kp']:.4f}, ki {d['ki']:.4f} 1/s\n")
    return {"plant": {k: plant[k] for k in ("gain", "omega_n", "zeta") if k in plant}, **d}


@dataclasses.dataclass
class PlasterBenchConfig(Config):
    """``cfw plaster bench``: world-seconds per second per (mode, worlds), side by side in one process.

    Attributes:
        modes: modes to time.
        worlds: batch sizes.
        seconds: simulated seconds per row (after a warm-up pattern).
        checkpoint: the estimator of ``cnn``.
        graph: CUDA graph of the 100 ms pattern (CUDA).
    """

    modes: tuple[str, ...] = ("oracle", "cnn")
    worlds: tuple[int, ...] = (1, 256)
    seconds: float = 1.0
    checkpoint: str = "pretrained"
    graph: bool = True


@command("plaster bench", PlasterBenchConfig)
def bench(cfg: PlasterBenchConfig, ctx: RunContext) -> dict:
    """Time the rows; write ``plaster_bench.json``."""
    rows = _design().bench(ctx.device, cfg.modes, cfg.worlds, cfg.seconds, cfg.checkpoint, cfg.graph)
    atomic_write_json(ctx.path("plaster_bench.json"), {"rows": rows})
    for r in rows:
        (sys.stderr if ctx.json else sys.stdout).write(
            f"{r['mode']:7s} {r['worlds']:6d} worlds: {r['world_s_per_s']:10.1f} world-s/s "
            f"(real-time factor {r['real_time_factor']:.3f}, graph {r['graph']})\n"
        )
    return {"rows": rows}
