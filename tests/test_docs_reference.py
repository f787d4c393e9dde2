"""docs/ is reference: no command writes into it by default, and it holds no dated run history."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE_DIRS = ("cfw_learn", "controllers", "envs", "knife_net", "safety_gpu", "train", "benchmarks", "tools")


def _into_docs(node: ast.AST) -> bool:
    return any(
        isinstance(c, ast.Constant) and isinstance(c.value, str) and re.match(r"^(\./)?docs(/|$)", c.value)
        for c in ast.walk(node)
    )


def default_paths_into_docs(src: str) -> list[int]:
    """Lines of argparse ``default=``s, function defaults and class-field defaults that name a path under docs/."""
    bad = []
    for node in ast.walk(ast.parse(src)):
        values: list[ast.AST] = []
        if isinstance(node, ast.keyword) and node.arg == "default":
            values = [node.value]
        elif isinstance(node, ast.arguments):
            values = [*node.defaults, *(d for d in node.kw_defaults if d is not None)]
        elif isinstance(node, ast.ClassDef):
            values = [s.value for s in node.body if isinstance(s, ast.AnnAssign | ast.Assign) and s.value is not None]
        bad += [v.lineno for v in values if _into_docs(v)]
    return bad


def test_checker_sees_a_default_into_docs() -> None:
    assert default_paths_into_docs('p.add_argument("--md", default="docs/RESULTS.md")\n') == [1]
    assert default_paths_into_docs('def f(out=Path("docs") / "x.json"):\n    pass\n') == [1]
    assert default_paths_into_docs('class C:\n    out: str = "docs/bench"\n') == [2]
    assert default_paths_into_docs('p.add_argument("--out", default="runs/bench")\n') == []


def test_no_default_path_points_into_docs() -> None:
    files = [p for d in CODE_DIRS for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 50
    found = {p.relative_to(ROOT).as_posix(): b for p in files if (b := default_paths_into_docs(p.read_text()))}
    assert found == {}
    for sh in [*ROOT.glob("benchmarks/*.sh"), *ROOT.glob("tools/*.sh")]:
        code = [ln for ln in sh.read_text().splitlines() if not ln.lstrip().startswith("#")]
        assert not [ln for ln in code if re.search(r"(>|--out[ =]|cp .* |mv .* )\s*\S*docs/", ln)], sh.name


def test_results_page_is_generated_from_the_committed_json(tmp_path: Path) -> None:
    import runpy

    page = runpy.run_path(str(ROOT / "tools" / "results_page.py"))["main"](["--out", str(tmp_path / "RESULTS.md")])
    text = page.read_text()
    assert "## Batched kinematics" in text and "MAE" not in text  # no knife accuracy: no checkpoint ships
    assert text == (ROOT / "docs" / "RESULTS.md").read_text(), (
        "rerun: python tools/results_page.py --out docs/RESULTS.md"
    )


def test_results_json_lives_outside_docs() -> None:
    assert not list((ROOT / "docs").rglob("*.json"))
    assert sorted(p.name for p in (ROOT / "benchmarks" / "results").glob("*.json"))
