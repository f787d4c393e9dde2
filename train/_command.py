"""The command framework behind ``cfw``: one registry, the common flags, and the run lifecycle.

A command module defines a :class:`~cfw_learn.Config` subclass and a function
``run(cfg, ctx) -> dict`` and registers it::

    @command("safety reproduce", "Table 5.2 experiment", SafetyReproduceConfig)
    def reproduce(cfg, ctx): ...
        return {"mean_stop_cm": ...}

Every command then takes ``--device``, ``--out DIR`` (default ``runs/<command>/<timestamp>/``),
``--json`` (metrics JSON on stdout), ``--rerun FILE.rrd``, ``--config FILE`` and ``--set key=value``;
the resolved config is saved as ``config.yaml`` and the metrics as ``metrics.json`` in the out dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cfw_learn import Config, Device, atomic_write_json, atomic_write_text, resolve_device

log = logging.getLogger("cfw")

GROUPS: dict[str, str] = {
    "safety": "voxel swept-volume collision detection (safety_gpu)",
    "knife": "plastering-knife simulator, dataset and estimator (knife_net)",
    "tune": "batch impedance tuning over many worlds",
    "train": "training entry points (policies, estimators)",
    "control": "compliance control, stability analysis, servo models (controllers)",
    "plaster": "the closed plastering inclination loop",
    "bench": "side-by-side performance runs",
    "reproduce": "reproduce the thesis' tables and figures",
    "pbd": "programming by demonstration: pen calibration, workspace sketching, localization",
}


@dataclasses.dataclass
class RunContext:
    """What a running command gets besides its config.

    Attributes:
        device: The resolved device (Warp + torch).
        out: Output folder (created).
        rerun: Path for a rerun recording, or ``None`` when not requested.
        json: ``--json`` was given (stdout is reserved for the metrics JSON).
        name: The command's name, e.g. ``"safety reproduce"``.
    """

    device: Device
    out: Path
    rerun: Path | None
    json: bool
    name: str

    def path(self, name: str) -> Path:
        """A file path inside the out folder."""
        return self.out / name


@dataclasses.dataclass
class Command:
    """A registered ``cfw`` command."""

    name: str
    help: str
    config: type[Config] | Callable[[], type[Config]]
    run: Callable[[Config, RunContext], dict[str, Any]]
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
    default_rerun: str | None = None


REGISTRY: dict[str, Command] = {}


def command(
    name: str,
    help: str,  # noqa: A002 - argparse vocabulary
    config: type[Config] | Callable[[], type[Config]],
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    default_rerun: str | None = None,
):
    """Register ``run(cfg, ctx) -> metrics`` as ``cfw <name>`` (``name`` is ``"cmd"`` or ``"group cmd"``).

    ``config`` is the config class, or a function returning it (imported only when the command runs).
    """
    parts = name.split()
    if len(parts) not in (1, 2) or (len(parts) == 2 and parts[0] not in GROUPS):
        raise ValueError(f"command name {name!r} must be 'cmd' or '<group> cmd' with a group in {sorted(GROUPS)}")

    def deco(fn):
        if name in REGISTRY:
            raise ValueError(f"command {name!r} registered twice")
        REGISTRY[name] = Command(name, help, config, fn, add_arguments, default_rerun)
        return fn

    return deco


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """The flags every command takes."""
    g = p.add_argument_group("common options")
    g.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N (default: $CFW_DEVICE or auto)")
    g.add_argument("--out", type=Path, default=None, help="output folder (default runs/<command>/<timestamp>/)")
    g.add_argument("--json", action="store_true", help="print the metrics JSON on stdout")
    g.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd", help="write a rerun recording")
    g.add_argument("--config", type=Path, default=None, metavar="FILE", help="YAML/JSON config file")
    g.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key",
    )
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def default_out(name: str, root: Path = Path("runs")) -> Path:
    """``runs/<command>/<timestamp>/``, made unique if that folder exists."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / name.replace(" ", "_") / stamp
    out, k = base, 1
    while out.exists():
        out, k = base.with_name(f"{stamp}-{k}"), k + 1
    return out


def execute(cmd: Command, args: argparse.Namespace) -> int:
    """Resolve config and device, run the command, save config + metrics, report."""
    cls = cmd.config if isinstance(cmd.config, type) else cmd.config()
    cfg = cls.load(args.config) if args.config else cls()
    cfg = cfg.override(args.overrides)
    # Command-specific flags with dest "cfg_<key>" (nested: "cfg_<a>__<b>") override config keys.
    extra = [
        f"{k[4:].replace('__', '.')}={json.dumps(v)}"
        for k, v in vars(args).items()
        if k.startswith("cfg_") and v is not None
    ]
    cfg = cfg.override(extra)
    cfg.validate()
    device = resolve_device(args.device)
    out = (args.out or default_out(cmd.name)).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rerun = args.rerun or (out / cmd.default_rerun if cmd.default_rerun else None)
    ctx = RunContext(device=device, out=out, rerun=rerun, json=args.json, name=cmd.name)
    cfg.save(out / "config.yaml")
    log.info("cfw %s on %s -> %s", cmd.name, device, out)
    t0 = time.perf_counter()
    metrics = dict(cmd.run(cfg, ctx) or {})
    metrics.setdefault("command", cmd.name)
    metrics.setdefault("device", str(device))
    metrics.setdefault("wall_s", time.perf_counter() - t0)
    metrics.setdefault("out", str(out))
    if rerun is not None and Path(rerun).exists():
        metrics.setdefault("rerun", str(Path(rerun).resolve()))
    atomic_write_json(out / "metrics.json", metrics)
    if args.json:
        sys.stdout.write(json.dumps(json.loads((out / "metrics.json").read_text()), indent=2) + "\n")
    else:
        print(f"cfw {cmd.name}: outputs in {out}")
        for f in sorted(out.iterdir()):
            print(f"  {f.name}")
    return 0


def upsert_results_md(path: str | Path, section: str, tag: str, text: str) -> Path:
    """Replace (or append) the block ``<!-- tag begin -->…<!-- tag end -->`` inside ``section`` of a markdown file.

    ``section`` is a ``## …`` heading line; it is appended when missing. The rest of the file is left as it is.
    """
    p = Path(path)
    doc = p.read_text() if p.is_file() else "# Results\n"
    begin, end = f"<!-- {tag} begin -->", f"<!-- {tag} end -->"
    body = f"{begin}\n{text.rstrip()}\n{end}\n"
    if section not in doc:
        doc = doc.rstrip() + f"\n\n{section}\n\n"
    if begin in doc and end in doc:
        a, b = doc.index(begin), doc.index(end) + len(end) + 1
        doc = doc[:a] + body + doc[b:]
    else:
        start = doc.index(section) + len(section)
        nxt = doc.find("\n## ", start)
        at = len(doc) if nxt < 0 else nxt + 1
        doc = doc[:at].rstrip() + "\n\n" + body + ("\n" + doc[at:] if at < len(doc) else "")
    return atomic_write_text(p, doc)
