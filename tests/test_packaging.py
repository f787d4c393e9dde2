"""Packaging: each package imports with only the core dependencies (+ its extra), the version, ``py.typed``.

A fresh venv per extras set would take ~2 min each here (1 min 46 s for the CPU torch wheel from disk and the core
alone), so the check reuses this environment's installed files: a subprocess without ``site`` sees a folder of links
to only the distributions that ``pip install 'cfw-learn[extras]'`` pulls in (the closure of the requirements in
``pyproject.toml``, markers evaluated), so anything else is simply not importable there.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import json
import re
import subprocess
import sys
import tomllib
from collections import defaultdict
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
ALWAYS = {"pip", "setuptools", "wheel", "cfw-learn"}  # the installer, and this project itself


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements(extras: tuple[str, ...]) -> list[Requirement]:
    reqs = [Requirement(r) for r in PYPROJECT["dependencies"]]
    todo, seen = list(extras), set()
    while todo:
        e = todo.pop()
        if e in seen:
            continue
        seen.add(e)
        for r in map(Requirement, PYPROJECT["optional-dependencies"][e]):
            if _norm(r.name) == "cfw-learn":
                todo += sorted(r.extras)
            else:
                reqs.append(r)
    return reqs


def allowed_distributions(extras: tuple[str, ...]) -> set[str]:
    """Every distribution that installing the core and ``extras`` pulls in (transitively, markers evaluated)."""
    allowed, todo = set(ALWAYS), [(r, ()) for r in _requirements(extras)]
    while todo:
        req, parent_extras = todo.pop()
        env = [{"extra": e} for e in parent_extras] or [{"extra": ""}]
        if req.marker is not None and not any(req.marker.evaluate(x) for x in env):
            continue
        name = _norm(req.name)
        if name in allowed and not req.extras:
            continue
        allowed.add(name)
        try:
            todo += [(Requirement(r), tuple(req.extras)) for r in md.requires(req.name) or []]
        except md.PackageNotFoundError:
            pass
    return allowed


def site_view(allowed: set[str], dest: Path) -> Path:
    """``dest`` filled with links to the installed files of the ``allowed`` distributions (by their RECORD)."""
    owners: dict[tuple[Path, ...], set[str]] = defaultdict(set)
    for d in md.distributions():
        name, base = _norm(d.metadata["Name"]), Path(d.locate_file(""))
        for f in d.files or []:
            if f.parts and f.parts[0] != ".." and not f.name.endswith(".pth"):
                owners[(base, f.parts[0])].add(name)
                if len(f.parts) > 1:
                    owners[(base, f.parts[0], f.parts[1])].add(name)
    for key, names in owners.items():
        base, rel = key[0], key[1:]
        src, link = base.joinpath(*rel), dest.joinpath(*rel)
        shared = len(rel) == 1 and not names <= allowed and names & allowed  # a folder of several distributions
        if not src.exists() or link.exists() or (len(rel) == 2 and (dest / rel[0]).is_symlink()):
            continue
        if shared and src.is_dir():
            link.mkdir(parents=True)
        elif names <= allowed and (len(rel) == 1 or (dest / rel[0]).is_dir()):
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(src)
    return dest


PROBE = r"""
import importlib, json, sys
view, root, modules, absent = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
sys.path[:0] = [root, view]
for m in modules:
    importlib.import_module(m)
for m in absent:
    if importlib.util.find_spec(m) is not None:
        raise SystemExit(f"{m} is importable in the view")
print("ok")
"""


@pytest.mark.parametrize(
    ("extras", "modules", "absent"),
    [
        (("safety",), ["cfw_learn", "cfw_learn.pbd", "safety_gpu", "controllers"], ["mujoco", "cv2", "matplotlib"]),
        (("knife",), ["knife_net", "knife_net._ddp"], ["stable_baselines3", "rerun", "ray"]),
        (("rl",), ["envs"], ["mujoco", "cv2", "ray"]),  # envs imports its SB3 adapter at import today
        (("scale",), ["train._scale", "train._sweep", "ray.tune.search.optuna", "optuna"], ["mujoco", "cv2"]),
    ],
)
def test_imports_with_only_core_and_extras(extras, modules, absent, tmp_path):
    view = site_view(allowed_distributions(extras), tmp_path / "site")
    absent = [m for m in absent if importlib.util.find_spec(m) is not None]  # only what is here to be left out
    r = subprocess.run(
        [sys.executable, "-I", "-S", "-c", PROBE, str(view), str(ROOT), json.dumps(modules), json.dumps(absent)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert r.returncode == 0 and r.stdout.startswith("ok"), f"with core + {extras}: {r.stderr[-3000:]}"


def test_core_requirements_closure_excludes_the_extras():
    core = allowed_distributions(())
    for heavy in (
        "mujoco",
        "mujoco-warp",
        "opencv-python-headless",
        "torchvision",
        "stable-baselines3",
        "rerun-sdk",
        "matplotlib",
        "open3d",
        "pytorch-kinematics",
        "toppra",
        "onnx",
    ):
        assert heavy not in core, heavy
    assert {"torch", "warp-lang", "numpy", "scipy", "gymnasium"} <= core


def test_version_from_metadata_and_py_typed():
    import cfw_learn

    assert cfw_learn.__version__ == md.version("cfw-learn") == PYPROJECT["version"]
    for pkg in ("cfw_learn", "controllers", "safety_gpu", "knife_net", "envs", "train"):
        assert (ROOT / pkg / "py.typed").is_file(), pkg
