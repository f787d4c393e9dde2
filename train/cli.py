"""``cfw`` — the command-line entry point (console script ``cfw = "train.cli:main"``).

Commands register themselves in :mod:`train._command`; this module imports them, builds the argparse
tree (top-level commands and groups), and maps errors to exit codes (2 = bad input).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from ._command import GROUPS, REGISTRY, add_common_arguments, execute


def _load_commands() -> None:
    """Import every ``train/_cmd_*.py`` module; importing one registers its commands."""
    for m in pkgutil.iter_modules(importlib.import_module("train").__path__):
        if m.name.startswith("_cmd_"):
            importlib.import_module(f"train.{m.name}")


def build_parser() -> argparse.ArgumentParser:
    """The full ``cfw`` argument parser."""
    _load_commands()
    parser = argparse.ArgumentParser(
        prog="cfw",
        description="cfw-learn: compliant, safe and learnable control of a KUKA KR10 with a wrist F/T sensor.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for g, text in GROUPS.items():
        gp = sub.add_parser(g, help=text, description=text)
        gp.set_defaults(_group=gp)
        groups[g] = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    for name, cmd in sorted(REGISTRY.items()):
        parts = name.split()
        target = sub if len(parts) == 1 else groups[parts[0]]
        p = target.add_parser(parts[-1], help=cmd.help, description=cmd.help)
        if cmd.add_arguments:
            cmd.add_arguments(p)
        add_common_arguments(p)
        p.set_defaults(_cmd=cmd)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cfw``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    cmd = getattr(args, "_cmd", None)
    if cmd is None:
        group = getattr(args, "_group", None)
        if group is not None:
            group.print_help(sys.stderr)
            names = [n for n in REGISTRY if n.split()[0] == args.command and " " in n]
            if not names:
                print(f"\ncfw {args.command}: no subcommands in this group yet", file=sys.stderr)
        else:
            parser.print_help(sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return execute(cmd, args)
    except ValueError as e:
        print(f"cfw {cmd.name}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
