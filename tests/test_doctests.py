"""The ``>>>`` examples of the public docstrings run (docs/DESIGN.md, convention 14)."""

from __future__ import annotations

import doctest
import importlib

import pytest

# modules whose docstrings carry runnable examples; add a module here when you give it one
MODULES = ["cfw_learn._config", "cfw_learn._spatial"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    tests = doctest.DocTestFinder().find(importlib.import_module(name))
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for t in tests:
        runner.run(t)
    res = runner.summarize(verbose=False)
    assert res.attempted > 0, f"{name} has no doctest"
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples of {name} failed (output above)"
