"""Typed configuration: dataclasses with ``validate()``, loaded from YAML/JSON, ``key=value`` overrides.

Every experiment or environment defines a ``@dataclass`` subclass of :class:`Config` with defaults
(``default_config()`` is just ``Cls()``), overrides it from a file and ``--set a.b=value`` pairs, validates
it, and saves the resolved config next to its results.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from ._io import atomic_write_text

C = TypeVar("C", bound="Config")


@dataclasses.dataclass
class Config:
    """Base class for typed configs; subclasses add fields and extend :meth:`validate`.

    Example:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Gains(Config):
        ...     kp: float = 1.0
        ...     axes: tuple[int, ...] = (0, 1)
        >>> g = Gains().override(["kp=2.5", "axes=[2]"])
        >>> g
        Gains(kp=2.5, axes=(2,))
        >>> g.to_dict()
        {'kp': 2.5, 'axes': [2]}
        >>> Gains.from_dict({"kp": 3}) == Gains(kp=3.0)
        True
        >>> Gains.from_dict({"kd": 1.0})
        Traceback (most recent call last):
        ...
        ValueError: Gains: unknown key(s) ['kd']; known: ['axes', 'kp']
    """

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field and value; the base checks nested configs."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Config):
                v.validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists)."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any], where: str = "") -> C:
        """Build from a (possibly partial) dict; unknown keys raise ``ValueError``."""
        return _from_dict(cls, data, where)

    def override(self: C, pairs: list[str] | tuple[str, ...]) -> C:
        """A copy with ``key=value`` pairs applied (dotted keys for nested configs, YAML-parsed values)."""
        data = self.to_dict()
        for pair in pairs:
            if "=" not in pair:
                raise ValueError(f"override {pair!r} must look like key=value")
            key, raw = pair.split("=", 1)
            node = data
            parts = key.strip().split(".")
            for p in parts[:-1]:
                if not isinstance(node.get(p), dict):
                    raise ValueError(f"override {pair!r}: {p!r} is not a nested section of the config")
                node = node[p]
            if parts[-1] not in node:
                raise ValueError(f"override {pair!r}: unknown key {key!r}; known: {sorted(node)}")
            node[parts[-1]] = yaml.safe_load(raw)
        return type(self).from_dict(data)

    def save(self, path: str | os.PathLike) -> Path:
        """Write YAML (``.yaml``/``.yml``) or JSON (otherwise), atomically."""
        path = Path(path)
        if path.suffix in (".yaml", ".yml"):
            text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        else:
            text = json.dumps(self.to_dict(), indent=2) + "\n"
        return atomic_write_text(path, text)

    @classmethod
    def load(cls: type[C], path: str | os.PathLike) -> C:
        """Read a YAML or JSON file (partial configs allowed: missing keys keep their defaults)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"config file {str(path)!r} does not exist")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"config file {str(path)!r} must hold a mapping, got {type(data).__name__}")
        return cls.from_dict(data, where=str(path))


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def _from_dict(cls, data: dict[str, Any], where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}{' in ' + where if where else ''}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        loc = f"{cls.__name__}{' in ' + where if where else ''}"
        raise ValueError(f"{loc}: unknown key(s) {sorted(unknown)}; known: {sorted(fields)}")
    kwargs = {}
    defaults = cls()
    for name, value in data.items():
        hint = hints[name]
        current = getattr(defaults, name)
        if isinstance(current, Config):
            kwargs[name] = _from_dict(type(current), {**current.to_dict(), **value}, where)
        else:
            kwargs[name] = _coerce(value, hint, f"{cls.__name__}.{name}")
    return dataclasses.replace(defaults, **kwargs)


# YAML 1.1 (PyYAML) reads ``1e-3`` and ``2E5`` as strings (it wants ``1.0e-3``); a float field takes them as numbers.
_FLOAT_LITERAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _coerce(value: Any, hint: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is float and isinstance(value, str) and _FLOAT_LITERAL.fullmatch(value.strip()):
        return float(value)
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if origin is tuple and isinstance(value, list | tuple):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], name) for v in value)
        if len(args) != len(value):
            raise ValueError(f"{name} must have {len(args)} entries, got {value!r}")
        return tuple(_coerce(v, a, name) for v, a in zip(value, args, strict=True))
    if origin is list and isinstance(value, list | tuple):
        return [_coerce(v, args[0], name) for v in value] if args else list(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ValueError(f"{name} must be {hint.__name__}, got {value!r}")
    return value


def check(ok: bool, field: str, value: Any, expected: str) -> None:
    """Raise ``ValueError(f"{field} = {value!r}: expected {expected}")`` unless ``ok``.

    Example:
        >>> check(0 < 3 <= 4, "n_cameras", 3, "1-4")
        >>> check(0 < 5 <= 4, "n_cameras", 5, "1-4")
        Traceback (most recent call last):
        ...
        ValueError: n_cameras = 5: expected 1-4
    """
    if not ok:
        raise ValueError(f"{field} = {value!r}: expected {expected}")


def check_positive(field: str, value: float) -> None:
    """``value`` must be a finite number > 0.

    Example:
        >>> check_positive("dt", 0.004)
        >>> check_positive("dt", float("nan"))
        Traceback (most recent call last):
        ...
        ValueError: dt = nan: expected a finite number > 0
    """
    check(
        isinstance(value, int | float) and math.isfinite(value) and value > 0,
        field,
        value,
        "a finite number > 0",
    )
