"""``cfw`` — the command-line entry point (console script ``cfw = "train.cli:main"``).

The argparse tree lists every command of :func:`train._declared.declared` (top-level commands and groups) from the
declared table alone; only the module of the command being run is imported (``cfw --help`` and ``cfw <group>``
import none). Errors map to exit codes (2 = bad input).
"""

from __future__ import annotations

import argparse
import logging
import sys

from ._command import add_common_arguments, execute, load
from ._declared import GROUPS, declared


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cfw-learn")
    except PackageNotFoundError:  # a source tree that is not installed
        return "unknown (not installed)"


def _target(argv: list[str]) -> str | None:
    """The declared command that ``argv`` names (its first one or two words), or ``None``."""
    table = declared()
    if argv and argv[0] in table:
        return argv[0]
    if len(argv) >= 2 and f"{argv[0]} {argv[1]}" in table:
        return f"{argv[0]} {argv[1]}"
    return None


def build_parser(target: str | None = None) -> argparse.ArgumentParser:
    """The ``cfw`` parser: every declared command listed; ``target``'s module imported and its flags added."""
    parser = argparse.ArgumentParser(
        prog="cfw",
        description="cfw-learn: compliant, safe and learnable control of a KUKA KR10 with a wrist F/T sensor.",
    )
    parser.add_argument("--version", action="version", version=f"cfw {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for g, text in GROUPS.items():
        gp = sub.add_parser(g, help=text, description=text)
        gp.set_defaults(_group=gp)
        groups[g] = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    for name, (_, text) in sorted(declared().items()):
        parts = name.split()
        target_sub = sub if len(parts) == 1 else groups[parts[0]]
        text = text.replace("%", "%%")  # argparse formats help strings with %
        p = target_sub.add_parser(parts[-1], help=text, description=text)
        if name == target:
            cmd = load(name)
            if cmd.add_arguments:
                cmd.add_arguments(p)
            add_common_arguments(p)
            p.set_defaults(_cmd=cmd)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cfw``; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_target(argv))
    args = parser.parse_args(argv)
    cmd = getattr(args, "_cmd", None)
    if cmd is None:
        group = getattr(args, "_group", None)
        if group is not None:
            group.print_help(sys.stderr)
            if not any(n.split()[0] == args.command and " " in n for n in declared()):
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
