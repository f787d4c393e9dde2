"""Workspace sketching with the virtual pen (thesis §4.2.3.2): obstacle boxes from marked points, scene files.

:func:`box_from_points` implements Eq 4.10–4.15. Three points ``P1, P2, P3`` are marked around one face of the
obstacle (``P2`` is the corner between the two edges), a fourth point ``P4`` marks the height (or the height is
given). ``D = ‖P1 − P2‖`` (Eq 4.11), ``W = ‖P3 − P2‖`` (Eq 4.10), ``H = ‖P4 − P2‖`` (Eq 4.12) — for a ``P4``
that is not exactly above ``P2`` the height is taken along the face normal, which is Eq 4.12 when it is.
The frame ``B'`` at ``P2`` has ``x = (P1 − P2)/D`` (Eq 4.13), a temporary ``y' = (P3 − P2)/W`` (Eq 4.14),
``z = x × y'`` (normalized) and ``y = z × x``, so it is orthonormal even when the marked corner is not a right
angle; the box centre is ``T_B = T_B' · Trans(D/2, W/2, ±H/2)`` (Eq 4.15), on the side of ``P4`` (or of ``+z``
for a given positive height, ``−z`` for a negative one). Points marked counter-clockwise as seen from outside
the obstacle give a ``z`` that points into it, so a positive height extends the box behind the marked face.
The box is then enlarged about its centre by the safety scale ``s`` (``s > 1``).

A :class:`Scene` (boxes in one frame) saves to and loads from JSON, converts to ``safety_gpu`` obstacles
(:meth:`Scene.as_box_dicts`: ``center``/``half_size``/``rotation`` keyword arguments of ``safety_gpu.Box``) and
exports MoveIt ``moveit_msgs/CollisionObject`` dictionaries (:meth:`Scene.to_moveit`; the box dimensions are
given along the box frame's x, y, z, i.e. ``[D, W, H]·s``; the thesis' ``addBox`` lists ``(W, D, H)``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from .._spatial import make_transform, matrix_to_quat, pose7_to_matrix

__all__ = ["SketchBox", "Scene", "box_from_points", "save_scene", "load_scene", "SCENE_FORMAT"]

SCENE_FORMAT = "cfw-scene/1"
"""The ``format`` tag of scene JSON files."""

_MIN_EDGE = 1e-4  # m: shorter marked edges are rejected as coincident points
_MIN_SINE = 1e-3  # |sin| of the corner angle below which P1, P2, P3 count as collinear


def _point(p, name: str) -> np.ndarray:
    """A marked point: ``(3,)`` position or ``(7,)`` pose ``[x y z qx qy qz qw]`` (Eq 4.9) → position."""
    try:
        a = np.asarray(p, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (3,) position or a (7,) pose [x y z qx qy qz qw]") from None
    if a.shape not in ((3,), (7,)) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be a finite (3,) position or (7,) pose [x y z qx qy qz qw], got {p!r}")
    return a[:3].copy()


@dataclass(frozen=True)
class SketchBox:
    """An obstacle box.

    Attributes:
        name: Object id.
        T_frame_box: Box-centre pose ``(4, 4)`` in the scene frame (Eq 4.15).
        size: Measured edge lengths ``(D, W, H)`` along the box x, y, z (m), before scaling.
        safety_scale: ``s`` (≥ 1); the obstacle is ``s · size``.
    """

    name: str
    T_frame_box: np.ndarray = field(repr=False)
    size: tuple[float, float, float]
    safety_scale: float = 1.0

    def __post_init__(self) -> None:
        T = np.asarray(self.T_frame_box, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"box {self.name!r}: T_frame_box must be a finite (4, 4) transform")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise ValueError(f"box {self.name!r}: T_frame_box rotation must be orthonormal with det +1")
        s = np.asarray(self.size, dtype=np.float64)
        if s.shape != (3,) or not np.isfinite(s).all() or (s <= 0).any():
            raise ValueError(f"box {self.name!r}: size = {self.size!r}: expected 3 edge lengths > 0 m")
        if not (math.isfinite(self.safety_scale) and self.safety_scale >= 1.0):
            raise ValueError(
                f"box {self.name!r}: safety_scale = {self.safety_scale!r}: expected s >= 1 (s > 1 enlarges)"
            )
        object.__setattr__(self, "T_frame_box", T)
        object.__setattr__(self, "size", tuple(float(x) for x in s))

    @property
    def scaled_size(self) -> np.ndarray:
        """``s · (D, W, H)`` (m)."""
        return self.safety_scale * np.asarray(self.size)

    @property
    def center(self) -> np.ndarray:
        """Box centre ``(3,)`` in the scene frame."""
        return self.T_frame_box[:3, 3].copy()

    @property
    def rotation(self) -> np.ndarray:
        """Scene-from-box rotation ``(3, 3)``."""
        return self.T_frame_box[:3, :3].copy()

    @property
    def pose7(self) -> np.ndarray:
        """Centre pose ``[x y z qx qy qz qw]`` (Eq 4.9)."""
        return np.concatenate([self.center, matrix_to_quat(self.rotation)])

    def corners(self, scaled: bool = True) -> np.ndarray:
        """The 8 corners ``(8, 3)`` in the scene frame."""
        h = 0.5 * (self.scaled_size if scaled else np.asarray(self.size))
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        return (signs * h) @ self.rotation.T + self.center

    def contains(self, points, scaled: bool = True, tol: float = 1e-9) -> np.ndarray:
        """Mask ``(n,)``: points ``(n, 3)`` inside (or on) the box."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        local = (p - self.center) @ self.rotation
        h = 0.5 * (self.scaled_size if scaled else np.asarray(self.size))
        return np.all(np.abs(local) <= h + tol, axis=1)

    def to_dict(self) -> dict:
        """JSON form: pose7 of the centre, scaled and measured sizes, the scale."""
        return {
            "name": self.name,
            "pose": self.pose7.tolist(),
            "size": self.scaled_size.tolist(),
            "size_measured": list(self.size),
            "safety_scale": self.safety_scale,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "box") -> SketchBox:
        """Inverse of :meth:`to_dict` (``size_measured`` + ``safety_scale``; ``size`` alone means ``s = 1``)."""
        if not isinstance(d, dict) or "pose" not in d or ("size" not in d and "size_measured" not in d):
            raise ValueError(f"{where}: expected a mapping with 'pose' [x y z qx qy qz qw] and 'size' [x y z]")
        s = float(d.get("safety_scale", 1.0))
        size = d.get("size_measured")
        if size is None:
            size, s = d["size"], 1.0
        pose = np.asarray(d["pose"], dtype=np.float64)
        if pose.shape != (7,) or not np.isfinite(pose).all() or np.linalg.norm(pose[3:]) < 1e-12:
            raise ValueError(f"{where}: pose must be 7 finite numbers [x y z qx qy qz qw] with a non-zero quaternion")
        return cls(str(d.get("name", "box")), pose7_to_matrix(pose), tuple(size), s)


def box_from_points(
    p1,
    p2,
    p3,
    p4=None,
    height: float | None = None,
    safety_scale: float = 1.1,
    name: str = "box",
) -> SketchBox:
    """Obstacle box from three marked corners and a height point or a given height (Eq 4.10–4.15).

    Args:
        p1: First point (``(3,)`` or ``(7,)`` pose); ``P1 − P2`` is the depth edge ``D`` (box x).
        p2: The corner point; origin of the temporary frame ``B'``.
        p3: Third point; ``P3 − P2`` is the width edge ``W`` (box y after orthonormalization).
        p4: Optional height point; the height is its distance from the face plane, on its side.
        height: Height when ``p4`` is not given (m; sign selects ``±z = ±(x × y')``).
        safety_scale: ``s ≥ 1`` enlarging the box about its centre (thesis: ``s > 1``).
        name: Object id.

    Returns:
        :class:`SketchBox`.

    Raises:
        ValueError: Non-finite/ill-shaped points, coincident or collinear ``p1, p2, p3``, neither or both of
            ``p4``/``height``, zero height, ``safety_scale < 1``.
    """
    a, b, c = _point(p1, "p1"), _point(p2, "p2"), _point(p3, "p3")
    if (p4 is None) == (height is None):
        raise ValueError("give exactly one of p4 (a height point) or height (m)")
    if not (isinstance(safety_scale, int | float) and math.isfinite(safety_scale) and safety_scale >= 1.0):
        raise ValueError(f"safety_scale = {safety_scale!r}: expected s >= 1 (the thesis uses s > 1 to enlarge)")
    D = float(np.linalg.norm(a - b))  # Eq 4.11
    W = float(np.linalg.norm(c - b))  # Eq 4.10
    if D < _MIN_EDGE or W < _MIN_EDGE:
        raise ValueError(
            f"p1, p2, p3: edges |p1 - p2| = {D:.3g} m and |p3 - p2| = {W:.3g} m; expected three distinct corners "
            f"(edges >= {_MIN_EDGE} m)"
        )
    x = (a - b) / D  # Eq 4.13
    y_t = (c - b) / W  # Eq 4.14
    zc = np.cross(x, y_t)
    sine = float(np.linalg.norm(zc))
    if sine < _MIN_SINE:
        raise ValueError(
            f"p1, p2, p3 are collinear (|sin| of the corner angle = {sine:.2e} < {_MIN_SINE}); "
            "expected three corners of one box face"
        )
    z = zc / sine
    y = np.cross(z, x)
    if p4 is not None:
        h = float(np.dot(_point(p4, "p4") - b, z))  # Eq 4.12 along the face normal
        what = "p4 lies in the plane of p1, p2, p3"
    else:
        if isinstance(height, bool) or not isinstance(height, int | float) or not math.isfinite(height):
            raise ValueError(f"height = {height!r}: expected a finite height (m)")
        h, what = float(height), "height is 0"
    if abs(h) < _MIN_EDGE:
        raise ValueError(f"{what} (H = {h:.3g} m); expected a box height >= {_MIN_EDGE} m")
    T_b = make_transform(np.stack([x, y, z], axis=1), b)
    T_center = T_b @ make_transform(np.eye(3), np.array([D / 2, W / 2, h / 2]))  # Eq 4.15
    return SketchBox(name, T_center, (D, W, abs(h)), float(safety_scale))


@dataclass
class Scene:
    """Obstacle boxes in one frame (default the robot's ``base_link``)."""

    boxes: list[SketchBox] = field(default_factory=list)
    frame: str = "base_link"

    def add(self, box: SketchBox) -> None:
        """Add (or replace, by name) a box."""
        if not isinstance(box, SketchBox):
            raise ValueError(f"box must be a SketchBox, got {type(box).__name__}")
        self.boxes = [b for b in self.boxes if b.name != box.name] + [box]

    def to_dict(self) -> dict:
        """JSON form (``format`` = :data:`SCENE_FORMAT`)."""
        return {"format": SCENE_FORMAT, "frame": self.frame, "boxes": [b.to_dict() for b in self.boxes]}

    @classmethod
    def from_dict(cls, d: dict, where: str = "scene") -> Scene:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(d, dict) or d.get("format") != SCENE_FORMAT or not isinstance(d.get("boxes"), list):
            raise ValueError(f"{where}: expected a mapping with format {SCENE_FORMAT!r} and a 'boxes' list")
        boxes = [SketchBox.from_dict(b, f"{where}: boxes[{i}]") for i, b in enumerate(d["boxes"])]
        return cls(boxes, str(d.get("frame", "base_link")))

    def as_box_dicts(self) -> list[dict]:
        """Keyword arguments of ``safety_gpu.Box`` per box (scaled): ``center``, ``half_size``, ``rotation``."""
        return [
            {
                "center": tuple(b.center.tolist()),
                "half_size": tuple((0.5 * b.scaled_size).tolist()),
                "rotation": tuple(tuple(r) for r in b.rotation.tolist()),
            }
            for b in self.boxes
        ]

    def to_moveit(self) -> list[dict]:
        """``moveit_msgs/CollisionObject`` dictionaries (operation ADD, one BOX primitive each, scaled sizes)."""
        out = []
        for b in self.boxes:
            q = matrix_to_quat(b.rotation)
            c = b.center
            out.append(
                {
                    "header": {"frame_id": self.frame},
                    "id": b.name,
                    "primitives": [{"type": 1, "dimensions": b.scaled_size.tolist()}],  # SolidPrimitive.BOX
                    "primitive_poses": [
                        {
                            "position": {"x": c[0], "y": c[1], "z": c[2]},
                            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
                        }
                    ],
                    "operation": 0,  # CollisionObject.ADD
                }
            )
        return out


def save_scene(path: str | os.PathLike, scene: Scene) -> Path:
    """Write ``scene`` as JSON atomically."""
    return atomic_write_text(path, json.dumps(scene.to_dict(), indent=2) + "\n")


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene JSON written by :func:`save_scene`."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"scene file {str(p)!r} does not exist")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"scene file {str(p)!r} is not valid JSON: {e}") from None
    return Scene.from_dict(data, where=str(p))
