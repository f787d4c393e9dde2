"""The command framework behind ``cfw``: registration against the declared table, the common flags, the run lifecycle.

**Adding a command** takes one row in the table of :mod:`train._declared` and one decorator in its module:

1. a row in :data:`train._declared.COMMANDS`: ``"<group> <cmd>": ("_cmd_<module>", "one-line help")`` (a top-level
   command has no group; a new group also gets a row in :data:`~train._declared.GROUPS`). That table is all that
   ``cfw --help`` and ``cfw <group>`` read: they list every command without importing any command module (so they
   stay fast and print nothing);
2. in ``train/_cmd_<module>.py``, the run function, a :class:`~cfw_learn.Config` subclass and, optionally, extra
   flags, registered under the same name::

       @command("safety reproduce", Table52Config, add_arguments=_reproduce_args)
       def reproduce(cfg, ctx): ...
           return {"mean_stop_cm": ...}

``cfw <group> <cmd> ...`` imports that one module (:func:`load`), builds its parser and runs it. A command
registered but not declared (or declared for another module) raises at import, and ``tests/test_cli.py`` imports
every module and checks the table against the registry both ways. ``cfw reproduce NAME`` rows are not written
here: they come from the declarations in :mod:`train.experiments` (``register(...)``, one line per experiment).

Every command then takes ``--device``, ``--out DIR`` (default ``runs/<command>/<timestamp>/``),
``--json`` (metrics JSON on stdout), ``--rerun FILE.rrd``, ``--config FILE`` and ``--set key=value``;
the resolved config is saved as ``config.yaml`` and the metrics as ``metrics.json`` in the out dir. A command's own
flags with dest ``cfg_<key>`` override config keys; those with dest ``opt_<name>`` are run options
(``ctx.options[name]``, e.g. ``--scale``), never part of the config. Under ``torchrun`` (``WORLD_SIZE`` > 1) every
rank runs the command into the one ``--out`` it must be given, and only rank 0 writes these two files.
Nothing heavy is imported at module level here (``cfw_learn`` only inside :func:`execute`).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import importlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ._declared import declared

if TYPE_CHECKING:
    from cfw_learn import Config, Device

log = logging.getLogger("cfw")


@dataclasses.dataclass
class RunContext:
    """What a running command gets besides its config.

    Attributes:
        device: The resolved device (Warp + torch).
        out: Output folder (created).
        rerun: Path for a rerun recording, or ``None`` when not requested.
        json: ``--json`` was given (stdout is reserved for the metrics JSON).
        name: The command's name, e.g. ``"safety reproduce"``.
        options: Run options of the command's own flags with dest ``opt_<name>`` (how to run, not what: never
            config keys, never in ``config.yaml``), e.g. ``options["scale"]`` of ``--scale``.
    """

    device: Device
    out: Path
    rerun: Path | None
    json: bool
    name: str
    options: dict[str, Any] = dataclasses.field(default_factory=dict)

    def path(self, name: str) -> Path:
        """A file path inside the out folder."""
        return self.out / name


@dataclasses.dataclass
class Command:
    """A registered ``cfw`` command (its help is its row of :data:`train._declared.COMMANDS`)."""

    name: str
    help: str
    config: type[Config] | Callable[[], type[Config]]
    run: Callable[[Config, RunContext], dict[str, Any]]
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
    default_rerun: str | None = None


REGISTRY: dict[str, Command] = {}


def command(
    name: str,
    config: type[Config] | Callable[[], type[Config]],
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    default_rerun: str | None = None,
):
    """Register ``run(cfg, ctx) -> metrics`` as the declared command ``cfw <name>``.

    ``config`` is the config class, or a function returning it (imported only when the command runs).

    Raises:
        ValueError: ``name`` is not declared in :data:`train._declared.COMMANDS` (or by an experiment), is declared
            for another module, or is registered twice.
        TypeError: ``config`` is a string (the help now lives in :data:`train._declared.COMMANDS`).
    """
    if isinstance(config, str):
        raise TypeError(
            f"command({name!r}, {config!r}, ...): the help string lives in train._declared.COMMANDS; "
            f"declare the command there and register it as command(name, ConfigClass, ...)"
        )
    table = declared()
    if name not in table:
        raise ValueError(
            f"command {name!r} is not declared: add a row to train._declared.COMMANDS (name: (module, help))"
        )

    def deco(fn):
        module = f"train.{table[name][0]}"
        if fn.__module__ != module:
            raise ValueError(f"command {name!r} is declared in {module}, registered from {fn.__module__}")
        if name in REGISTRY:
            raise ValueError(f"command {name!r} registered twice")
        REGISTRY[name] = Command(name, table[name][1], config, fn, add_arguments, default_rerun)
        return fn

    return deco


def load(name: str) -> Command:
    """Import the module that declares ``name`` and return its registered :class:`Command`."""
    table = declared()
    if name not in table:
        raise ValueError(f"unknown command {name!r}; known: {sorted(table)}")
    module = f"train.{table[name][0]}"
    importlib.import_module(module)
    if name not in REGISTRY:
        raise ValueError(f"{module} is declared to register command {name!r} but does not")
    return REGISTRY[name]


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
    from cfw_learn import atomic_write_json, resolve_device

    cls: type[Config] = cmd.config if isinstance(cmd.config, type) else cmd.config()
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
    ranks = int(os.environ.get("WORLD_SIZE") or 1)  # under torchrun: every rank runs the command, rank 0 writes
    main_rank = os.environ.get("RANK", "0") in ("", "0")
    if ranks > 1 and args.out is None:
        raise ValueError(f"WORLD_SIZE={ranks} (torchrun): give --out, the one folder every rank shares")
    out = (args.out or default_out(cmd.name)).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rerun = args.rerun or (out / cmd.default_rerun if cmd.default_rerun else None)
    options = {k[4:]: v for k, v in vars(args).items() if k.startswith("opt_")}
    ctx = RunContext(device=device, out=out, rerun=rerun, json=args.json, name=cmd.name, options=options)
    if main_rank:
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
    if not main_rank:
        return 0
    atomic_write_json(out / "metrics.json", metrics)
    if args.json:
        sys.stdout.write(json.dumps(json.loads((out / "metrics.json").read_text()), indent=2) + "\n")
    else:
        print(f"cfw {cmd.name}: outputs in {out}")
        for f in sorted(out.iterdir()):
            print(f"  {f.name}")
    return 0
