"""The experiment registry behind ``cfw reproduce``: every thesis table or figure the project simulates.

An experiment is one module under ``train/experiments/`` that defines

* ``CONFIG`` — a :class:`cfw_learn.Config` subclass with a ``quick: bool = False`` field (the CI-sized profile);
* ``run(cfg, ctx) -> Result`` — runs it with a :class:`train._command.RunContext` (device, ``--out`` folder,
  rerun path), writes its own artifacts (PNGs, CSV) under ``ctx.out`` and returns metrics plus the comparison
  table against the thesis (the thesis numbers live in that module, beside the experiment).

and is declared here by name with :func:`register`. Declaring costs nothing at start-up: the module is imported
only when the experiment runs (``cfw --help`` stays fast). ``cfw reproduce list`` lists them, ``cfw reproduce
NAME`` runs one, ``cfw reproduce all --out DIR`` runs every one and writes ``DIR/report.md``.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from types import ModuleType
from typing import Any

__all__ = ["EXPERIMENTS", "Experiment", "Result", "Row", "load", "register"]


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A declared experiment.

    Attributes:
        name: Registry key and ``cfw reproduce`` subcommand, e.g. ``"table5.2"``.
        title: One line for listings and the report.
        thesis: Where the thesis reports it, e.g. ``"§5.1.3, Table 5.2"``.
        module: Dotted module that defines ``CONFIG`` and ``run``.
    """

    name: str
    title: str
    thesis: str
    module: str


@dataclasses.dataclass
class Row:
    """One line of an experiment's comparison table.

    Attributes:
        quantity: What is compared, e.g. ``"mean stop distance"``.
        ours: The value this run measured.
        thesis: The thesis's value (``None`` where it gives none).
        unit: Unit of both values.
        bar: The acceptance criterion in words, e.g. ``"≥ 25.0"`` (empty if none).
        ok: Whether ``ours`` meets ``bar`` (``None`` where there is no bar).
    """

    quantity: str
    ours: float | int | str | None
    thesis: float | int | str | None = None
    unit: str = ""
    bar: str = ""
    ok: bool | None = None


@dataclasses.dataclass
class Result:
    """What ``run`` returns: JSON metrics, the comparison rows, artifact file names, notes."""

    metrics: dict[str, Any]
    rows: list[Row]
    artifacts: list[str] = dataclasses.field(default_factory=list)
    notes: str = ""

    @property
    def verdict(self) -> str:
        """``"pass"`` when every row with a bar meets it, ``"fail"`` when one does not, ``"n/a"`` without bars."""
        oks = [r.ok for r in self.rows if r.ok is not None]
        return "n/a" if not oks else ("pass" if all(oks) else "fail")

    def table_md(self) -> str:
        """The rows as a markdown table."""
        lines = ["| quantity | ours | thesis | unit | bar | verdict |", "|---|---|---|---|---|---|"]
        for r in self.rows:
            v = "" if r.ok is None else ("ok" if r.ok else "**no**")
            lines.append(f"| {r.quantity} | {_fmt(r.ours)} | {_fmt(r.thesis)} | {r.unit} | {r.bar} | {v} |")
        return "\n".join(lines)


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    return str(v)


EXPERIMENTS: dict[str, Experiment] = {}


def register(name: str, title: str, thesis: str, module: str) -> Experiment:
    """Declare an experiment (module imported only when it runs)."""
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"experiment name {name!r}: expected a non-empty name without spaces")
    if name in EXPERIMENTS or name in ("list", "all"):
        raise ValueError(f"experiment {name!r} registered twice or reserved")
    exp = Experiment(name, title, thesis, module)
    EXPERIMENTS[name] = exp
    return exp


def load(name: str) -> ModuleType:
    """Import an experiment's module and check that it defines ``CONFIG`` (with ``quick``) and ``run``."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {sorted(EXPERIMENTS)}")
    mod = importlib.import_module(EXPERIMENTS[name].module)
    cfg = getattr(mod, "CONFIG", None)
    if cfg is None or not callable(getattr(mod, "run", None)):
        raise TypeError(f"experiment module {mod.__name__} must define CONFIG and run(cfg, ctx)")
    if "quick" not in {f.name for f in dataclasses.fields(cfg)}:
        raise TypeError(f"{mod.__name__}.CONFIG must have a 'quick: bool' field")
    return mod


# ---------------------------------------------------------------------------- the declared experiments
# (one line each; keep them in thesis order)
register("table4.2", "pivot calibration of the point pen (Eq 4.4)", "§4.2.1, Table 4.2", "train.experiments.table4_2")
register("table4.3", "pen orientation, noise-free (Eq 4.5)", "§4.2.1, Table 4.3", "train.experiments.table4_3")
register("table4.4", "pen orientation, mocap noise (Eq 4.5)", "§4.2.1, Table 4.4", "train.experiments.table4_4")
register("table4.5", "two-phase line-pen calibration (Eq 4.6-4.8)", "§4.2.1, Table 4.5", "train.experiments.table4_5")
register("sketch-box", "obstacle boxes from marked points (Eq 4.10-4.15)", "§4.2.3.2", "train.experiments.sketch_box")
register("localization", "objects from pen scribbles", "§4.2.3.3 (1.47 ± 1.74 mm)", "train.experiments.localization")
register("table5.1", "sensor calibration from the robot's cloud", "§5.1.1, Table 5.1", "train.experiments.table5_1")
register("eq6.18", "knife-inclination PI by pole placement: 7 % overshoot, 455 ms settling", "§6.3.1, Eq 6.18",
         "train.experiments.pi_design")  # fmt: skip
register(
    "fig6.20",
    "knife inclination loop on a stepped surface, open vs closed loop",
    "§6.3.3, Fig 6.19/6.20",
    "train.experiments.plastering",
)
register("labels", "point-cloud labeller on dataset depth vs simulator truth: bias, MAE, p95 per label and Δφ bin",
         "§6.3.2, label pipeline", "train.experiments.labels")  # fmt: skip
register("plant-agreement", "MuJoCo plant vs analytic plant in closed loop, same gains, 1e3-1e5 N/m",
         "§3.3 contact model (issue 38)", "train.experiments.plant_agreement")  # fmt: skip
register("fig3.11-sampled", "§3.3 stability with the 4 ms cycle and the joint servos: claims, K_e,max map",
         "§3.3, Fig 3.9–3.11; §6.2.3, Table 6.2", "train.experiments.sampled_stability")  # fmt: skip
register("table5.2", "stop distance vs speed with the cell's noise", "§5.1.3, Table 5.2", "train.experiments.table52")
