"""Code-structure rules of the packages (issue 40), checked on the source tree itself.

* no ``from ._x import *``: every public name is imported by name, so a package's namespace is readable;
* no module under ``train/`` longer than 250 lines;
* no public name exported by two of the library packages bound to different objects;
* no import circle among the project's modules (module-level imports, resolved statically).
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cfw_learn", "safety_gpu", "controllers", "knife_net", "envs", "train")
# The library packages whose public names must mean one thing each (train is the CLI on top of them).
LIBRARIES = ("cfw_learn", "cfw_learn.pbd", "cfw_learn.viz", "safety_gpu", "controllers", "knife_net", "envs")
MAX_TRAIN_LINES = 250


def _modules() -> dict[str, Path]:
    """Every module of the packages: dotted name → file."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def _type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_level(body: list[ast.stmt]):
    """The statements that run on import: the module body and its if/try blocks, not functions or classes;
    ``if TYPE_CHECKING:`` blocks are skipped (they never run)."""
    for node in body:
        if isinstance(node, ast.If):
            if not _type_checking(node.test):
                yield from _module_level(node.body)
            yield from _module_level(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)):
                yield from _module_level(block)
        elif isinstance(node, (ast.With, ast.For, ast.While)):
            yield from _module_level(node.body)
        else:
            yield node


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """The absolute module name an ``ImportFrom`` names (relative imports resolved against ``module``)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if _is_package(module) else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str, path: Path) -> set[str]:
    """The project modules ``module`` imports when it is imported."""
    found: set[str] = set()
    for node in _module_level(ast.parse(path.read_text(encoding="utf-8")).body):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
            found.update(subs)
            if len(subs) < len(node.names):  # names bound from the module itself (not submodules of it)
                found.add(target)
    return {m for m in found if m in MODULES and m != module}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_star_imports():
    stars = [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for path in MODULES.values()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
        if isinstance(node, ast.ImportFrom) and any(a.name == "*" for a in node.names)
    ]
    assert not stars, f"star imports: {stars}"


def test_train_modules_at_most_250_lines():
    long = {
        str(path.relative_to(ROOT)): n
        for name, path in MODULES.items()
        if name.split(".")[0] == "train" and (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_TRAIN_LINES
    }
    assert not long, f"modules under train/ over {MAX_TRAIN_LINES} lines: {long}"


def test_public_names_mean_one_thing():
    owners: dict[str, list[tuple[str, object]]] = {}
    for pkg in LIBRARIES:
        mod = importlib.import_module(pkg)
        names = getattr(mod, "__all__", [n for n in vars(mod) if not n.startswith("_")])
        for name in names:
            if name in vars(mod):  # a lazy export (envs.SB3VecEnv) is not imported here
                owners.setdefault(name, []).append((pkg, vars(mod)[name]))
    clashes = {
        name: [pkg for pkg, _ in found]
        for name, found in owners.items()
        if any(obj is not found[0][1] for _, obj in found[1:])
    }
    assert not clashes, f"public names bound to different objects in two packages: {clashes}"


def test_import_graph_has_no_cycle():
    graph = {name: _imports(name, path) for name, path in MODULES.items()}
    assert graph["safety_gpu"] >= {"safety_gpu._monitor"}  # the scan sees the packages' imports
    assert "cfw_learn" in graph["knife_net._labels"]
    cycle = _cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize(
    ("source", "cyclic"),
    [
        ({"a": "from . import _b\n", "a._b": "from a._c import x\n", "a._c": "import a\n"}, True),
        (
            {"a": "from ._b import y\n", "a._b": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import a\n"},
            False,
        ),
        ({"a": "from ._b import y\n", "a._b": "def f():\n    import a\n"}, False),
    ],
)
def test_cycle_finder_on_a_toy_package(tmp_path, monkeypatch, source, cyclic):
    """The scan itself: a real circle is found; function-level and TYPE_CHECKING imports are not edges."""
    files = {}
    for name, text in source.items():
        parts = name.split(".")
        path = tmp_path.joinpath(*parts, "__init__.py") if name == "a" else tmp_path.joinpath(*parts).with_suffix(".py")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        files[name] = path
    monkeypatch.setitem(globals(), "MODULES", files)
    graph = {name: _imports(name, path) for name, path in files.items()}
    assert (_cycle(graph) is not None) == cyclic
