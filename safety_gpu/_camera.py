"""Pinhole camera model (OpenCV convention) and rigid-pose validation shared by the voxelizer and the simulator.

Camera frame: x right, y down, z forward (optical axis). A pixel ``(u, v)`` (column, row; integer
coordinates at pixel centres, as in OpenCV) with z-depth ``d`` back-projects to
``p_cam = ((u − c_x)·d / f_x, (v − c_y)·d / f_y, d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera.

    Attributes:
        width: Image width (pixels, ≥ 1).
        height: Image height (pixels, ≥ 1).
        fx: Focal length along x (pixels, > 0).
        fy: Focal length along y (pixels, > 0).
        cx: Principal point x (pixels).
        cy: Principal point y (pixels).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 1 <= v <= 1 << 15:
                raise ValueError(f"intrinsics.{name} = {v!r}: expected an integer in [1, 32768] pixels")
        for name in ("fx", "fy"):
            if finite_scalar(getattr(self, name), f"intrinsics.{name}", "a finite focal length > 0 pixels") <= 0:
                raise ValueError(f"intrinsics.{name} = {getattr(self, name)!r}: expected a finite focal length > 0")
        for name in ("cx", "cy"):
            finite_scalar(getattr(self, name), f"intrinsics.{name}", "a finite principal point (pixels)")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view ``hfov_deg``."""
        if not (isinstance(hfov_deg, int | float) and 1.0 <= hfov_deg <= 170.0):
            raise ValueError(f"hfov_deg = {hfov_deg!r}: expected a field of view in [1, 170] degrees")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    def as_vec4(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)``."""
        return (float(self.fx), float(self.fy), float(self.cx), float(self.cy))


def finite_scalar(x, name: str, what: str = "a finite number") -> float:
    """A finite real scalar (Python or NumPy int/float, never bool) as ``float``; anything else → ValueError."""
    if isinstance(x, bool | np.bool_) or not isinstance(x, int | float | np.integer | np.floating):
        raise ValueError(f"{name} = {x!r:.60}: expected {what}")
    try:
        v = float(x)
    except (OverflowError, ValueError):
        raise ValueError(f"{name} = {x!r:.60}: expected {what}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} = {x!r:.60}: expected {what}")
    return v


def finite_array(x, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``x`` as a finite float64 array (of ``shape`` if given); anything else → ValueError."""
    try:
        a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, this is not a real array
        raise ValueError(f"{name} must be a finite real array, got {type(x).__name__}") from None
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def check_pose(T, name: str = "T_world_sensor", tol: float = 1e-4) -> np.ndarray:
    """Validate a rigid transform ``(4, 4)``: finite, orthonormal rotation with det +1, last row ``[0 0 0 1]``.

    Returns:
        The pose as ``float64`` ``(4, 4)``.

    Raises:
        ValueError: naming ``name`` and what is wrong.
    """
    try:
        T = np.asarray(T.detach().cpu().numpy() if hasattr(T, "detach") else T, dtype=np.float64)
    except Exception:  # noqa: BLE001 - whatever the conversion raises, this is not a transform
        raise ValueError(f"{name} must be a numeric (4, 4) rigid transform, got {type(T).__name__}") from None
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} must be finite")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if np.abs(R).max() > 1.0 + tol:
        raise ValueError(f"{name} rotation must be orthonormal (an entry is {np.abs(R).max():.3g})")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation must be orthonormal with det +1 (|RᵀR − I| = {err:.2e})")
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` ``(4, 4)`` of a camera at ``eye`` whose optical axis (+z) points at ``target``.

    Camera +x is ``forward × up`` (right), +y completes the right-handed frame (down in the image).

    Raises:
        ValueError: ``eye == target`` or ``up`` parallel to the viewing direction.
    """
    eye, target, up = (finite_array(v, name, (3,)) for v, name in ((eye, "eye"), (target, "target"), (up, "up")))
    z = target - eye
    n = np.linalg.norm(z)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"look_at: eye {eye} and target {target} must differ")
    z /= n
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError(f"look_at: up {up} must not be parallel to the viewing direction {z}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
