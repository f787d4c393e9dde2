"""Repository style rules that ruff cannot express (docs/DESIGN.md, conventions 13)."""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SKIPPED_DIRS = {".venv", ".git", "build", "dist", "runs", ".mypy_cache", ".ruff_cache", ".pytest_cache"}


def _py_files() -> list[Path]:
    return [p for p in sorted(ROOT.rglob("*.py")) if not SKIPPED_DIRS & set(p.relative_to(ROOT).parts)]


def fmt_skip_violations(src: str) -> list[int]:
    """Lines whose ``# fmt: skip`` does not end a statement that spans several lines."""
    ends: dict[int, list[ast.stmt]] = {}
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.stmt) and node.end_lineno is not None:
            ends.setdefault(node.end_lineno, []).append(node)
    bad = []
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT and tok.string.replace(" ", "").lower().startswith("#fmt:skip"):
            line = tok.start[0]
            if not any(s.lineno < line for s in ends.get(line, [])):
                bad.append(line)
    return bad


def test_checker_flags_single_line_and_wrapped_markers() -> None:
    table = "T = [\n    1, 0,\n    0, 1,\n]  # fmt: skip\n"
    assert fmt_skip_violations(table) == []
    assert fmt_skip_violations("x = [1,  2]  # fmt: skip\n") == [1]
    # a wrapped loop header: the statement (the loop) ends further down
    assert fmt_skip_violations("for k in (1,\n          2):  # fmt: skip\n    pass\n") == [2]
    # a marker on an argument inside a call, not on the statement's last line
    assert fmt_skip_violations("f(\n    g(1,\n      2),  # fmt: skip\n    3,\n)\n") == [3]


def test_fmt_skip_only_on_multiline_statements() -> None:
    files = _py_files()
    assert len(files) > 100
    found = {}
    for p in files:
        bad = fmt_skip_violations(p.read_text())
        if bad:
            found[p.relative_to(ROOT).as_posix()] = bad
    assert found == {}, "see docs/DESIGN.md convention 13"
