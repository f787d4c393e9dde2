"""Typed configs: defaults, file loading, key=value overrides, validation errors, atomic writes."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cfw_learn import Config, atomic_write_json, check


@dataclasses.dataclass
class Inner(Config):
    gain: float = 1.0
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def validate(self) -> None:
        check(self.gain > 0, "inner.gain", self.gain, "> 0")


@dataclasses.dataclass
class Outer(Config):
    name: str = "x"
    steps: int = 10
    inner: Inner = dataclasses.field(default_factory=Inner)


def test_override_and_roundtrip(tmp_path):
    cfg = Outer().override(["steps=20", "inner.gain=2.5", "inner.axes=[1, 2, 3]"])
    assert cfg.steps == 20 and cfg.inner.gain == 2.5 and cfg.inner.axes == (1.0, 2.0, 3.0)
    for suffix in (".yaml", ".json"):
        path = cfg.save(tmp_path / f"c{suffix}")
        assert Outer.load(path) == cfg


def test_scientific_notation_reaches_float_fields(tmp_path):
    """PyYAML leaves ``2e-3`` a string (YAML 1.1); float fields, in overrides and files, take it as a number."""
    cfg = Outer().override(["inner.gain=2e-3", "inner.axes=[1e3, -2.5E-1, 3]"])
    assert cfg.inner.gain == 0.002 and cfg.inner.axes == (1000.0, -0.25, 3.0)
    (tmp_path / "c.yaml").write_text("inner:\n  gain: 1E5\n")
    assert Outer.load(tmp_path / "c.yaml").inner.gain == 1e5
    with pytest.raises(ValueError, match="Outer.steps must be int"):
        Outer().override(["steps=1e3"])  # an int field still wants an int
    with pytest.raises(ValueError, match="Inner.gain must be float"):
        Outer().override(["inner.gain=e5"])


def test_partial_file_keeps_defaults(tmp_path):
    (tmp_path / "c.yaml").write_text("inner:\n  gain: 3\n")
    cfg = Outer.load(tmp_path / "c.yaml")
    assert cfg.inner.gain == 3.0 and cfg.steps == 10 and cfg.inner.axes == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(
    ("pairs", "match"),
    [
        (["nope=1"], "unknown key 'nope'"),
        (["inner.nope=1"], "unknown key 'inner.nope'"),
        (["steps"], "key=value"),
        (["steps=abc"], "Outer.steps must be int"),
        (["inner.axes=[1, 2]"], "must have 3 entries"),
    ],
)
def test_bad_overrides(pairs, match):
    with pytest.raises(ValueError, match=match):
        Outer().override(pairs)


def test_validate_names_field():
    with pytest.raises(ValueError, match=r"inner.gain = -1.0: expected > 0"):
        Outer().override(["inner.gain=-1"]).validate()


def test_missing_config_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        Outer.load(tmp_path / "missing.yaml")


def test_atomic_json_handles_numpy_and_nan(tmp_path):
    import numpy as np

    p = atomic_write_json(tmp_path / "m.json", {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan")})
    assert json.loads(p.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": None}
    assert list(tmp_path.iterdir()) == [p]  # no temp files left behind


def test_save_figure_writes_a_png_of_the_figure_atomically(tmp_path):
    cv2 = pytest.importorskip("cv2")
    from matplotlib.figure import Figure

    from cfw_learn import save_figure

    fig = Figure(figsize=(2.0, 1.0), dpi=50)
    fig.add_subplot().plot([0, 1], [0, 1])
    path = save_figure(fig, tmp_path / "sub" / "f.png", dpi=100, tight=False)
    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (100, 200), "2 x 1 inches at 100 dpi"
    assert [p.name for p in path.parent.iterdir()] == ["f.png"], "no temporary file left behind"
