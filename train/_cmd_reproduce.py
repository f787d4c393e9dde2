"""``cfw reproduce list | all | NAME``: the thesis experiments of :mod:`train.experiments`."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from typing import Any

from cfw_learn import Config, atomic_write_text

from ._command import RunContext, command
from .experiments import EXPERIMENTS, Result, load

log = logging.getLogger(__name__)


def _say(ctx: RunContext, text: str) -> None:
    (sys.stderr if ctx.json else sys.stdout).write(text + "\n")


def _section(name: str, res: Result, seconds: float) -> str:
    e = EXPERIMENTS[name]
    out = [f"## {name} — {e.title}", "", f"Thesis: {e.thesis}. Verdict: **{res.verdict}** ({seconds:.1f} s).", ""]
    out.append(res.table_md())
    if res.notes:
        out += ["", res.notes.strip()]
    out += [f"\n![{a}]({name}/{a})" for a in res.artifacts if a.endswith(".png")]
    return "\n".join(out) + "\n"


def _metrics(res: Result) -> dict[str, Any]:
    return {**res.metrics, "verdict": res.verdict, "rows": [dataclasses.asdict(r) for r in res.rows]}


def _run_one(name: str, cfg: Config, ctx: RunContext) -> tuple[Result, float]:
    mod = load(name)
    t0 = time.perf_counter()
    res = mod.run(cfg, ctx)
    if not isinstance(res, Result):
        raise TypeError(f"{mod.__name__}.run must return train.experiments.Result, got {type(res).__name__}")
    return res, time.perf_counter() - t0


@dataclasses.dataclass
class ListConfig(Config):
    """``cfw reproduce list`` takes no settings."""


@command("reproduce list", ListConfig)
def list_cmd(cfg: ListConfig, ctx: RunContext) -> dict:
    """Print the registry."""
    rows = [{"name": e.name, "thesis": e.thesis, "title": e.title} for e in EXPERIMENTS.values()]
    w = max([len(r["name"]) for r in rows] + [4])
    for r in rows:
        _say(ctx, f"{r['name']:<{w}}  {r['thesis']:<28}  {r['title']}")
    return {"experiments": rows}


@dataclasses.dataclass
class AllConfig(Config):
    """``cfw reproduce all``.

    Attributes:
        quick: Run every experiment in its CI-sized profile.
        only: Names to run (empty: all).
        skip: Names to leave out.
    """

    quick: bool = False
    only: list[str] = dataclasses.field(default_factory=list)
    skip: list[str] = dataclasses.field(default_factory=list)

    def validate(self) -> None:
        super().validate()
        for n in [*self.only, *self.skip]:
            if n not in EXPERIMENTS:
                raise ValueError(f"AllConfig: unknown experiment {n!r}; known: {sorted(EXPERIMENTS)}")


def _all_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="CI-sized profile of every experiment")  # fmt: skip


@command("reproduce all", AllConfig, add_arguments=_all_args)
def all_cmd(cfg: AllConfig, ctx: RunContext) -> dict:
    """Run the experiments one after another, each into ``out/<name>/``, and write ``out/report.md``."""
    names = [n for n in (cfg.only or list(EXPERIMENTS)) if n not in cfg.skip]
    parts = ["# Thesis experiments reproduced", "", f"`cfw reproduce all{' --quick' if cfg.quick else ''}` "
             f"on {ctx.device}.", ""]  # fmt: skip
    summary: dict[str, Any] = {}
    for name in names:
        mod = load(name)
        sub = dataclasses.replace(ctx, out=ctx.out / name, rerun=None, name=f"reproduce {name}")
        sub.out.mkdir(parents=True, exist_ok=True)
        ecfg = mod.CONFIG().override([f"quick={str(cfg.quick).lower()}"])
        ecfg.validate()
        ecfg.save(sub.out / "config.yaml")
        log.info("reproduce %s (%d of %d)", name, names.index(name) + 1, len(names))
        res, sec = _run_one(name, ecfg, sub)
        from cfw_learn import atomic_write_json

        atomic_write_json(sub.out / "metrics.json", _metrics(res))
        parts.append(_section(name, res, sec))
        summary[name] = {"verdict": res.verdict, "seconds": sec}
        _say(ctx, f"{name}: {res.verdict} ({sec:.1f} s)")
    atomic_write_text(ctx.path("report.md"), "\n".join(parts))
    return {"experiments": summary, "report": str(ctx.path("report.md"))}


def _quick_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="CI-sized profile")  # fmt: skip


def _declare(name: str) -> None:
    def run(cfg: Config, ctx: RunContext) -> dict:
        res, sec = _run_one(name, cfg, ctx)
        atomic_write_text(ctx.path("report.md"), _section(name, res, sec))
        _say(ctx, res.table_md())
        _say(ctx, f"verdict: {res.verdict}")
        return _metrics(res)

    command(f"reproduce {name}", lambda: load(name).CONFIG, add_arguments=_quick_args)(run)


for _name in EXPERIMENTS:
    _declare(_name)
