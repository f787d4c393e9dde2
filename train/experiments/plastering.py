"""Thesis §6.3 (Fig 6.19/6.20, Eq 6.18): the knife inclination loop on a surface with a step — run, identify, design.

``run`` simulates the cell (:class:`envs.PlasterBatch`) in each requested mode — the estimator in the loop
(``cnn``), truth + noise + latency (``oracle``), the true shape (``truth``) and the open loop — over ``worlds`` seeded
worlds, and compares the closed loop with the open loop at the step as Fig 6.19/6.20 do. ``identify`` steps the
commanded rotation about the tip with the loop open and fits Eq 6.18's form to the tip tangent's response;
``design`` places the PI's poles on the identified plant, with the estimate's mean latency as loop delay
(``identify``, ``design`` and ``bench`` live in :mod:`train.experiments._plaster_design`).

Thesis numbers: ``G_Δα(s) = 1.63 / (0.0043 s² + 0.1036 s + 1)`` (ω_n 15.25 rad/s, ζ 0.79), the PI's 7 % overshoot
and 455 ms settling, the reference 45°, the step at ≈ 12 s.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cfw_learn import Config, atomic_write_json, check, save_figure

from . import Result, Row

log = logging.getLogger(__name__)

THESIS_PLANT = {"gain": 1.63, "omega_n": 15.25, "zeta": 0.79}
THESIS_PI = {"overshoot_pct": 7.0, "settling_s": 0.455}
MODES = ("cnn", "oracle", "truth", "open_loop")
BARS = {"overshoot_pct": 10.0, "settling_s": 0.8, "rms_err_deg": 1.0, "recovery_s": 1.0, "cnn_vs_truth_deg": 0.5}


def _cell() -> Any:
    import envs

    return envs.PlasterConfig()


@dataclasses.dataclass
class PlasterRunConfig(Config):
    """``cfw plaster run`` / ``cfw reproduce fig6.20``.

    Attributes:
        cell: the plastering cell and its loops (``envs.PlasterConfig``).
        modes: modes to run (``cnn``, ``oracle``, ``truth``, ``open_loop``).
        worlds: seeded worlds per mode (world ``i`` has seed ``seed + i``).
        seed: first world's seed.
        checkpoint: the estimator for ``cnn`` (``pretrained`` = the shipped one, or a checkpoint path).
        graph: capture the 100 ms pattern as a CUDA graph (CUDA only).
        quick: a 2 s smoke run of 2 worlds.
    """

    cell: Any = None
    modes: tuple[str, ...] = MODES
    worlds: int = 16
    seed: int = 0
    checkpoint: str = "pretrained"
    graph: bool = True
    quick: bool = False

    def __post_init__(self) -> None:
        import envs

        if self.cell is None or isinstance(self.cell, dict):
            self.cell = envs.PlasterConfig.from_dict(self.cell or {})

    def validate(self) -> None:
        """Check the modes and sizes."""
        super().validate()
        check(bool(self.modes) and all(m in MODES for m in self.modes), "modes", self.modes, f"modes among {MODES}")
        check(isinstance(self.worlds, int) and self.worlds >= 1, "worlds", self.worlds, "an int >= 1")
        check(isinstance(self.seed, int) and self.seed >= 0, "seed", self.seed, "an int >= 0")


CONFIG = PlasterRunConfig


def _mode_cell(cell: Any, mode: str) -> Any:
    if mode == "open_loop":  # the open loop cannot remove a start error: it starts on the reference (Fig 6.19)
        return dataclasses.replace(cell, estimator="truth", open_loop=True, initial_error_deg=0.0)
    return dataclasses.replace(cell, estimator=mode, open_loop=False)


def _estimator(checkpoint: str, device: Any) -> Any:
    import knife_net as kn

    if checkpoint == "pretrained":
        return kn.KnifeEstimator.pretrained(device=device)
    return kn.KnifeEstimator.from_checkpoint(checkpoint, device=device)


def runnable_modes(modes: tuple[str, ...], checkpoint: str) -> tuple[list[str], str]:
    """The modes to run and a note.

    ``cnn`` with ``checkpoint="pretrained"`` is left out while no checkpoint ships, unless it is the only mode (then
    its ``FileNotFoundError`` names the training command).
    """
    import knife_net as kn

    modes_ = list(modes)
    if "cnn" not in modes_ or checkpoint != "pretrained" or len(modes_) == 1:
        return modes_, ""
    try:
        kn.pretrained_checkpoint()
    except FileNotFoundError as e:
        log.warning("plaster: mode cnn not run (%s); pass --set checkpoint=PATH to run it", e)
        return [m for m in modes_ if m != "cnn"], f"Mode `cnn` not run: {e}; `--set checkpoint=PATH` runs it."
    return modes_, ""


def simulate(
    cell: Any,
    worlds: int,
    seed: int,
    device: Any,
    checkpoint: str = "pretrained",
    graph: bool = True,
    progress: Any = None,
) -> dict[str, Any]:
    """One mode's run (the mode is in ``cell``): per-world metrics, summary, the 100 Hz log on the host."""
    import envs

    seeds = torch.arange(seed, seed + worlds)
    est = _estimator(checkpoint, device) if cell.estimator == "cnn" else None
    b = envs.PlasterBatch(cell, worlds, device, seeds=seeds, estimator=est)
    if graph and b.device.is_cuda:
        b.capture()
    r = b.run(progress=progress)
    return {"per_world": {k: v.cpu().numpy() for k, v in r["per_world"].items()}, "summary": r["summary"],
            "log": {k: v.cpu().numpy() for k, v in r["log"].items()}, "step_s": r["step_s"].cpu().numpy()}  # fmt: skip


def run(cfg: PlasterRunConfig, ctx: Any) -> Result:
    """Every mode, the Fig 6.19/6.20-style PNGs, the comparison rows (see the module docstring)."""
    from tqdm.auto import tqdm

    cell, worlds = cfg.cell, cfg.worlds
    if cfg.quick:
        cell = dataclasses.replace(cell, duration_s=2.0, step_time_s=(1.2, 1.2))
        worlds = min(worlds, 2)
    out: dict[str, Any] = {}
    modes, notes = runnable_modes(cfg.modes, cfg.checkpoint)
    from .._shard_plaster import plaster_simulate  # --scale: the worlds in shards on Ray actors (same numbers)

    with plaster_simulate(ctx, cfg.checkpoint, cfg.graph, simulate) as sim:
        for mode in modes:
            bar = lambda it, m=mode: tqdm(it, desc=f"plaster {m}", disable=ctx.json)  # noqa: E731
            out[mode] = sim(_mode_cell(cell, mode), worlds, cfg.seed, ctx.device, cfg.checkpoint, cfg.graph, bar)
    metrics: dict[str, Any] = {m: out[m]["summary"] for m in out}
    rows: list[Row] = []
    closed = next((m for m in ("cnn", "oracle", "truth") if m in out), None)
    if closed is not None:
        s = out[closed]["summary"]
        rows += [
            Row(f"overshoot after a {cell.initial_error_deg:g}° start error ({closed})", s["overshoot_pct"]["mean"],
                THESIS_PI["overshoot_pct"], "%", f"≤ {BARS['overshoot_pct']}", s["overshoot_pct"]["p95"] <= 10.0),
            Row(f"settling into ±1° ({closed})", s["settling_s"]["mean"], THESIS_PI["settling_s"], "s",
                f"≤ {BARS['settling_s']}", s["settling_s"]["p95"] <= BARS["settling_s"]),
            Row(f"RMS inclination error, flat segments ({closed})", s["rms_err_deg"]["mean"], None, "°",
                f"≤ {BARS['rms_err_deg']}", s["rms_err_deg"]["p95"] <= BARS["rms_err_deg"]),
            Row(f"back inside ±1° after the step ({closed})", s["recovery_s"]["mean"], None, "s",
                f"≤ {BARS['recovery_s']}", s["recovery_s"]["p95"] <= BARS["recovery_s"]),
        ]  # fmt: skip
        if "open_loop" in out:  # not judged with --quick: its step comes before the start transient has settled
            judged, note = not cfg.quick, "" if not cfg.quick else " (not judged with --quick)"
            po, pc = out["open_loop"]["summary"]["peak_err_deg"]["mean"], s["peak_err_deg"]["mean"]
            rows.append(Row(f"peak error at the step, {closed} / open loop", pc / po, None, "", "≤ 0.5" + note,
                            pc <= 0.5 * po if judged else None))  # fmt: skip
            held = out["open_loop"]["summary"]["rms_err_deg"]["mean"]
            rows.append(Row("open-loop RMS error after the step (fails to hold)", held, None, "°", "> 1" + note,
                            held > 1.0 if judged else None))  # fmt: skip
        ok_frac = 1.0 - float(
            np.mean(out[closed]["per_world"]["unstable"] + (out[closed]["per_world"]["contact_losses"] > 0) > 0)
        )
        rows.append(Row(f"worlds without instability or contact loss ({closed})", 100 * ok_frac, None, "%", "≥ 99",
                        ok_frac >= 0.99))  # fmt: skip
        metrics["ok_fraction"] = ok_frac
    if "cnn" in out and "truth" in out:
        d = out["cnn"]["log"]["incl"] - out["truth"]["log"]["incl"]
        v = float(np.sqrt(np.mean(d[200:] ** 2)))  # after the first 2 s
        rows.append(Row("CNN in the loop vs truth feedback (RMS of the true inclination difference)", v, None, "°",
                        f"≤ {BARS['cnn_vs_truth_deg']}", v <= BARS["cnn_vs_truth_deg"]))  # fmt: skip
        metrics["cnn_vs_truth_deg"] = v
    arts = [_plot(out, cell, ctx.out / "fig6_20_inclination.png"), _plot_tip(out, ctx.out / "fig6_20_tip.png")]
    np.savez_compressed(ctx.out / "logs.npz", **{f"{m}_{k}": v for m in out for k, v in out[m]["log"].items()})
    atomic_write_json(ctx.out / "per_world.json", {m: {k: v.tolist() for k, v in out[m]["per_world"].items()}
                                                   for m in out})  # fmt: skip
    if ctx.rerun is not None:
        _rerun(out, ctx.rerun)
    metrics["worlds"], metrics["modes"] = worlds, modes
    return Result(metrics, rows, [a.name for a in arts] + ["logs.npz", "per_world.json"], notes)


def _plot(out: dict, cell: Any, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 4))
    ax = fig.subplots()
    for mode, r in out.items():
        lg = r["log"]["incl"]
        t = np.arange(len(lg)) * 0.01
        ax.plot(t, lg[:, 0], label=f"{mode} (world 0)", lw=1.2)
    st = float(next(iter(out.values()))["step_s"][0])
    ax.axvline(st, color="k", ls=":", lw=1, label="step reached")
    ax.axhline(cell.inclination_deg, color="grey", lw=0.8)
    ax.fill_between([0, t[-1]], cell.inclination_deg - 1, cell.inclination_deg + 1, color="grey", alpha=0.15)
    ax.set(xlabel="time (s)", ylabel="true tip inclination (°)", title="knife inclination, open vs closed loop")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def _plot_tip(out: dict, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5))
    axes = fig.subplots(2, 1, sharex=True)
    for mode, r in out.items():
        t = np.arange(len(r["log"]["tip_s"])) * 0.01
        axes[0].plot(t, 1e3 * r["log"]["tip_n"][:, 0], label=mode, lw=1)
        axes[1].plot(t, r["log"]["normal_n"][:, 0], label=mode, lw=1)
    axes[0].set(ylabel="tip height over the surface plane (mm)")
    axes[1].set(xlabel="time (s)", ylabel="normal force (N)")
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def _rerun(out: dict, path: Path) -> None:
    from cfw_learn import viz

    rec = viz.recording("cfw_plaster", path)
    try:
        for mode, r in out.items():
            lg = r["log"]
            for i in range(len(lg["incl"])):
                viz.set_time(rec, "t", seconds=i * 0.01)
                viz.log_scalars(rec, f"{mode}/inclination/true", float(lg["incl"][i, 0]))
                viz.log_scalars(rec, f"{mode}/inclination/estimate", float(lg["incl_est"][i, 0]))
                viz.log_scalars(rec, f"{mode}/force", float(lg["normal_n"][i, 0]))
    finally:
        viz.close(rec)
