"""Simulated motion-capture recordings with known ground truth, for the virtual-pen procedures (§4.2).

* :class:`MocapNoise` — per-sample marker-pose noise (position σ, rotation σ per axis, body frame) and gross
  outliers (a swapped/occluded marker: a large random jump). :meth:`MocapNoise.mocap_like` is the default
  "mocap-like" level used for the reproductions: 0.15 mm and 0.25° per axis, a rigid-body jitter of the order
  a multi-camera IR system shows on a ~10 cm marker tree (an assumption, documented here).
* :func:`point_pen` / :func:`line_pen` — ground-truth ``T_I^P`` of a pen whose marker tree is mounted with a
  rotation error (30° in Table 4.3).
* :func:`simulate_pivot` — marker-centroid poses around a fixed tip (the tip may slip in its dimple).
* :func:`hole_tool` / :func:`simulate_holes` — the angle-calibration tool of Fig 4.6 (holes of known inclination;
  the tip tilts by the hole's play and spins freely about its axis).
* :func:`line_tool` / :func:`simulate_line_tool` — the tool of Fig 4.7: lines of 1 cm-pitch holes tangent to a
  10 cm circle; the pen's tips sit in holes ``i`` and ``i + 3`` and the pen rolls about the line through them.
* :class:`Solid` + :func:`kr10_base_solid` / :func:`mould_solid` + :func:`simulate_scribbles` — CAD-like shapes
  built from boxes, cylinders and spheres (union minus cavities), their dense surface clouds, and pen strokes
  drawn on their surfaces (partial coverage, noise, lifted-pen outliers) for localization (§4.2.3.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._spatial import axis_angle_to_matrix, invert_transform, make_transform, quat_to_matrix, rpy_to_matrix

__all__ = [
    "MocapNoise",
    "perturb_poses",
    "point_pen",
    "line_pen",
    "simulate_pivot",
    "HoleRecording",
    "hole_tool",
    "simulate_holes",
    "LineTool",
    "line_tool",
    "simulate_line_tool",
    "Primitive",
    "Solid",
    "kr10_base_solid",
    "mould_solid",
    "simulate_scribbles",
    "random_pose",
]


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _finite_nonneg(name: str, v: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} = {v!r}: expected a finite number >= 0")


# -------------------------------------------------------------------------------------------- noise
@dataclass(frozen=True)
class MocapNoise:
    """Marker-pose noise of a simulated mocap system.

    Attributes:
        pos_std_m: Position noise σ per axis (m).
        rot_std_deg: Rotation noise σ per axis (deg), applied in the marker (body) frame.
        outlier_fraction: Fraction of samples replaced by gross errors, in ``[0, 0.5)``.
        outlier_pos_m: Magnitude of an outlier's position jump (m, random direction).
        outlier_rot_deg: Magnitude of an outlier's rotation jump (deg, random axis).
    """

    pos_std_m: float = 0.0
    rot_std_deg: float = 0.0
    outlier_fraction: float = 0.0
    outlier_pos_m: float = 0.03
    outlier_rot_deg: float = 10.0

    def __post_init__(self) -> None:
        for name in ("pos_std_m", "rot_std_deg", "outlier_pos_m", "outlier_rot_deg"):
            _finite_nonneg(f"noise.{name}", getattr(self, name))
        if not 0.0 <= self.outlier_fraction < 0.5:
            raise ValueError(f"noise.outlier_fraction = {self.outlier_fraction!r}: expected a fraction in [0, 0.5)")

    @classmethod
    def mocap_like(cls, outlier_fraction: float = 0.0) -> MocapNoise:
        """0.15 mm / 0.25° per axis (see the module docstring), optional outliers."""
        return cls(pos_std_m=1.5e-4, rot_std_deg=0.25, outlier_fraction=outlier_fraction)


def _small_rotations(n: int, std_rad: float, rng: np.random.Generator) -> np.ndarray:
    if std_rad == 0:
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    return axis_angle_to_matrix(rng.normal(0.0, std_rad, (n, 3)))


def _random_unit(n: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def perturb_poses(T, noise: MocapNoise, seed=None) -> tuple[np.ndarray, np.ndarray]:
    """Apply :class:`MocapNoise` to true marker poses ``(..., 4, 4)``.

    Returns:
        ``(T_noisy, outlier_mask)`` with the input's shape (mask without the ``4, 4``).
    """
    rng = _rng(seed)
    T = np.asarray(T, dtype=np.float64)
    shape = T.shape[:-2]
    F = T.reshape(-1, 4, 4).copy()
    n = len(F)
    F[:, :3, :3] = F[:, :3, :3] @ _small_rotations(n, math.radians(noise.rot_std_deg), rng)
    F[:, :3, 3] += rng.normal(0.0, noise.pos_std_m, (n, 3)) if noise.pos_std_m > 0 else 0.0
    out = rng.random(n) < noise.outlier_fraction
    k = int(out.sum())
    if k:
        F[out, :3, 3] += noise.outlier_pos_m * _random_unit(k, rng)
        F[out, :3, :3] = F[out, :3, :3] @ axis_angle_to_matrix(
            math.radians(noise.outlier_rot_deg) * _random_unit(k, rng)
        )
    return F.reshape(T.shape), out.reshape(shape)


# ---------------------------------------------------------------------------------------------- pens
def point_pen(length: float = 0.15, offset=(0.003, -0.002), mount_error_deg: float = 30.0, mount_axis=(1.0, 0.5, 0.0)):
    """Ground-truth ``T_I^P`` ``(4, 4)`` of a point pen.

    The tip frame's z is the pen axis pointing out of the tip (into a hole). The marker tree is mounted with
    a rotation of ``mount_error_deg`` about ``mount_axis``, so an uncalibrated (identity) rotation is off by
    exactly that angle; the tip lies ``length`` along the pen axis from the marker centroid, displaced by
    ``offset`` (m) across it.
    """
    a = np.asarray(mount_axis, float)
    R = axis_angle_to_matrix(math.radians(mount_error_deg) * a / np.linalg.norm(a))
    return make_transform(R, R @ np.array([offset[0], offset[1], length]))


def line_pen(
    length: float = 0.15, spacing: float = 0.03, mount_error_deg: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth ``(T_I^P1, T_I^P2)`` of a line pen: master and slave tips ``spacing`` apart across the pen axis."""
    T1 = point_pen(length, (-spacing / 2, 0.001), mount_error_deg, (0.3, 1.0, 0.2))
    T2 = T1.copy()
    T2[:3, 3] = T1[:3, 3] + spacing * T1[:3, 0]
    return T1, T2


def _tip_frames(z: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """Rotations ``(n, 3, 3)`` whose z column is ``z`` (unit, ``(n, 3)``), spun by ``spin`` (rad) about it."""
    helper = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    x = np.cross(helper, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)
    return R @ rpy_to_matrix(np.stack([np.zeros_like(spin), np.zeros_like(spin), spin], -1))


def simulate_pivot(
    T_I_P,
    n: int = 200,
    pivot=(0.4, 0.1, 0.0),
    cone_deg=(30.0, 30.0),
    spin_deg: float = 180.0,
    slip_m: float = 0.0,
    noise: MocapNoise | None = None,
    seed=None,
) -> np.ndarray:
    """Marker poses ``(n, 4, 4)`` recorded while the tip of the pen ``T_I_P`` pivots in a fixed point.

    The pen axis points down into the pivot, tilted uniformly within ``±cone_deg[0]`` about the mocap x axis and
    ``±cone_deg[1]`` about y, and spun within ``±spin_deg`` about itself; the tip wanders by ``slip_m`` (σ, m).
    """
    rng = _rng(seed)
    if not (isinstance(n, int) and n >= 3):
        raise ValueError(f"n = {n!r}: expected an integer >= 3")
    ax, ay = (math.radians(c) for c in cone_deg)
    tilt = rpy_to_matrix(np.stack([rng.uniform(-ax, ax, n), rng.uniform(-ay, ay, n), np.zeros(n)], -1))
    down = tilt @ np.array([0.0, 0.0, -1.0])
    R_0P = _tip_frames(down, rng.uniform(-math.radians(spin_deg), math.radians(spin_deg), n))
    p = np.asarray(pivot, float) + (rng.normal(0.0, slip_m, (n, 3)) if slip_m > 0 else 0.0)
    T = make_transform(R_0P, p) @ invert_transform(np.asarray(T_I_P, float))
    return perturb_poses(T, noise, rng)[0] if noise is not None else T


# ------------------------------------------------------------------------------------------ hole tool
@dataclass(frozen=True)
class HoleRecording:
    """A hole-tool recording: marker poses ``T_0_I`` ``(r, N, 4, 4)``, hole axes ``z_ref`` ``(r, 3)``, ``positions``."""

    T_0_I: np.ndarray
    z_ref: np.ndarray
    positions: np.ndarray


def hole_tool(inclinations_deg=(0.0, 15.0, 30.0, 45.0), azimuths: int = 3, center=(0.4, 0.0, 0.0), pitch: float = 0.04):
    """Holes of the angle-calibration tool (Fig 4.6): ``(positions (r, 3), z_ref (r, 3))``.

    One hole per (inclination, azimuth) pair (a single hole for 0°); ``z_ref`` points into the hole, i.e. down and
    tilted by the inclination toward the azimuth.
    """
    pos, dirs = [], []
    for k, inc in enumerate(inclinations_deg):
        for a in range(1 if inc == 0 else azimuths):
            phi = 2 * math.pi * a / azimuths + 0.3 * k
            th = math.radians(inc)
            dirs.append([math.sin(th) * math.cos(phi), math.sin(th) * math.sin(phi), -math.cos(th)])
            pos.append([center[0] + pitch * k, center[1] + pitch * a, center[2]])
    return np.array(pos), np.array(dirs)


def simulate_holes(
    T_I_P,
    positions,
    z_ref,
    n_per_hole: int = 30,
    play_deg: float = 0.0,
    spin_deg: float = 180.0,
    noise: MocapNoise | None = None,
    seed=None,
) -> HoleRecording:
    """Marker poses with the tip in each hole: the tip axis tilts by ``play_deg`` (σ per axis) and spins freely."""
    rng = _rng(seed)
    positions, z_ref = np.asarray(positions, float), np.asarray(z_ref, float)
    z_ref = z_ref / np.linalg.norm(z_ref, axis=1, keepdims=True)
    r, N = len(positions), int(n_per_hole)
    z = np.repeat(z_ref, N, axis=0)
    spin = rng.uniform(-math.radians(spin_deg), math.radians(spin_deg), r * N)
    R = _tip_frames(z, spin)
    if play_deg > 0:
        tilt = rng.normal(0.0, math.radians(play_deg), (r * N, 3))
        tilt[:, 2] = 0.0  # tilt only: about the tip frame's x and y
        R = R @ axis_angle_to_matrix(tilt)
    T = make_transform(R, np.repeat(positions, N, axis=0)) @ invert_transform(np.asarray(T_I_P, float))
    if noise is not None:
        T = perturb_poses(T, noise, rng)[0]
    return HoleRecording(T.reshape(r, N, 4, 4), z_ref, positions)


# ------------------------------------------------------------------------------------------ line tool
@dataclass(frozen=True)
class LineTool:
    """Lines of equally spaced holes (Fig 4.7).

    Attributes:
        origins: First hole of each line ``(L, 3)``.
        directions: Unit line directions ``(L, 3)`` (first hole → last).
        spacing: Hole pitch (m).
        n_holes: Holes per line.
        normal: Hole axis, pointing into the tool ``(3,)``.
    """

    origins: np.ndarray
    directions: np.ndarray
    spacing: float
    n_holes: int
    normal: np.ndarray

    def hole(self, line: int, index) -> np.ndarray:
        """Position of hole ``index`` (array-like) on ``line``."""
        return self.origins[line] + np.multiply.outer(np.asarray(index, float) * self.spacing, self.directions[line])


def line_tool(
    radius: float = 0.10, n_lines: int = 7, n_holes: int = 12, spacing: float = 0.01, center=(0.4, 0.0, 0.0)
) -> LineTool:
    """The line tool: ``n_lines`` lines of ``n_holes`` holes at ``spacing``, tangent to a circle of ``radius``."""
    c = np.asarray(center, float)
    phi = 2 * np.pi * np.arange(n_lines) / n_lines
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(n_lines)], -1)
    d = np.stack([-np.sin(phi), np.cos(phi), np.zeros(n_lines)], -1)
    origins = c + radius * radial - 0.5 * (n_holes - 1) * spacing * d
    return LineTool(origins, d, float(spacing), int(n_holes), np.array([0.0, 0.0, -1.0]))


def simulate_line_tool(
    T_I_P1,
    T_I_P2,
    tool: LineTool,
    positions: int = 9,
    n_per_position: int = 20,
    offset: int = 3,
    roll_deg: float = 20.0,
    play_m: float = 0.0,
    noise: MocapNoise | None = None,
    seed=None,
) -> np.ndarray:
    """Marker poses ``(L, positions, N, 4, 4)`` of the line pen moved one hole at a time along each tool line.

    At position ``i`` the master tip sits in hole ``i`` and the slave in hole ``i + offset`` (the tips must be
    ``offset · spacing`` apart); the pen rolls by ``±roll_deg`` about the line through its tips; each tip sits in
    its hole with ``play_m`` (σ) clearance.
    """
    rng = _rng(seed)
    T1, T2 = np.asarray(T_I_P1, float), np.asarray(T_I_P2, float)
    p1, p2 = T1[:3, 3], T2[:3, 3]
    if positions + offset > tool.n_holes:
        raise ValueError(f"positions + offset = {positions + offset} exceeds the tool's {tool.n_holes} holes per line")
    base = np.linalg.norm(p2 - p1)
    if abs(base - offset * tool.spacing) > 1e-9:
        raise ValueError(f"the pen's tips are {base:.6f} m apart; the tool needs {offset * tool.spacing:.6f} m")
    w = (p2 - p1) / base
    a = T1[:3, 2] - np.dot(T1[:3, 2], w) * w  # pen axis ⟂ the tip line
    a /= np.linalg.norm(a)
    B_I = np.stack([w, a, np.cross(w, a)], -1)  # marker-frame triad
    L, N = len(tool.origins), int(n_per_position)
    out = np.empty((L, positions, N, 4, 4))
    for line in range(L):
        for i in range(positions):
            m = tool.hole(line, i) + (rng.normal(0.0, play_m, (N, 3)) if play_m > 0 else np.zeros((N, 3)))
            s = tool.hole(line, i + offset) + (rng.normal(0.0, play_m, (N, 3)) if play_m > 0 else np.zeros((N, 3)))
            mid = 0.5 * (m + s)
            d = (s - m) / np.linalg.norm(s - m, axis=1, keepdims=True)
            roll = rng.uniform(-math.radians(roll_deg), math.radians(roll_deg), N)
            n = tool.normal - (d @ tool.normal)[:, None] * d
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            n = np.cos(roll)[:, None] * n + np.sin(roll)[:, None] * np.cross(d, n)
            B_0 = np.stack([d, n, np.cross(d, n)], -1)
            R = B_0 @ B_I.T
            t = mid - R @ (0.5 * (p1 + p2))
            out[line, i] = make_transform(R, t)
    if noise is not None:
        out = perturb_poses(out, noise, rng)[0]
    return out


# ---------------------------------------------------------------------------------- CAD-like solids
@dataclass(frozen=True)
class Primitive:
    """A box (``size`` = half extents), a z-cylinder (``size`` = radius, half height, –) or a sphere (radius, –, –).

    ``center`` and ``R`` (object-from-primitive rotation) place it in the object frame.
    """

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    R: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self) -> None:
        if self.kind not in ("box", "cylinder", "sphere"):
            raise ValueError(f"primitive kind {self.kind!r}: expected 'box', 'cylinder' or 'sphere'")

    def _local(self, p: np.ndarray) -> np.ndarray:
        return (p - np.asarray(self.center)) @ np.asarray(self.R)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance ``(n,)`` of object-frame points ``(n, 3)`` (negative inside)."""
        q = self._local(p)
        s = np.asarray(self.size)
        if self.kind == "sphere":
            return np.linalg.norm(q, axis=1) - s[0]
        if self.kind == "box":
            d = np.abs(q) - s
        else:
            d = np.stack([np.linalg.norm(q[:, :2], axis=1) - s[0], np.abs(q[:, 2]) - s[1]], -1)
        return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)

    def area(self) -> float:
        """Surface area (m²)."""
        s = self.size
        if self.kind == "sphere":
            return 4 * math.pi * s[0] ** 2
        if self.kind == "box":
            return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
        return 2 * math.pi * s[0] * 2 * s[1] + 2 * math.pi * s[0] ** 2

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` uniform surface points and outward normals in the object frame."""
        s = np.asarray(self.size, float)
        if self.kind == "sphere":
            nrm = _random_unit(n, rng)
            pts = s[0] * nrm
        elif self.kind == "box":
            areas = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]]).repeat(2)
            face = rng.choice(6, n, p=areas / areas.sum())
            ax, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
            pts = rng.uniform(-1, 1, (n, 3)) * s
            pts[np.arange(n), ax] = sign * s[ax]
            nrm = np.zeros((n, 3))
            nrm[np.arange(n), ax] = sign
        else:
            r, h = s[0], s[1]
            side = 2 * math.pi * r * 2 * h
            cap = math.pi * r * r
            which = rng.choice(3, n, p=np.array([side, cap, cap]) / (side + 2 * cap))
            phi = rng.uniform(0, 2 * math.pi, n)
            rad = np.where(which == 0, r, r * np.sqrt(rng.random(n)))
            z = np.where(which == 0, rng.uniform(-h, h, n), np.where(which == 1, h, -h))
            pts = np.stack([rad * np.cos(phi), rad * np.sin(phi), z], -1)
            nrm = np.where(
                (which == 0)[:, None],
                np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1),
                np.stack([np.zeros(n), np.zeros(n), np.where(which == 1, 1.0, -1.0)], -1),
            )
        R = np.asarray(self.R)
        return pts @ R.T + np.asarray(self.center), nrm @ R.T


@dataclass(frozen=True)
class Solid:
    """Union of ``add`` primitives minus the union of ``cut`` primitives (a CAD-like part in its own frame)."""

    add: tuple[Primitive, ...]
    cut: tuple[Primitive, ...] = ()
    name: str = "solid"

    def sdf(self, p) -> np.ndarray:
        """Signed distance ``(n,)`` (exact zero set; approximate magnitude inside cuts)."""
        p = np.atleast_2d(np.asarray(p, float))
        d = np.min([a.sdf(p) for a in self.add], axis=0)
        for c in self.cut:
            d = np.maximum(d, -c.sdf(p))
        return d

    def surface(self, spacing: float = 0.002, seed=0) -> tuple[np.ndarray, np.ndarray]:
        """Dense surface cloud ``(points, normals)`` with about one point per ``spacing²`` (object frame)."""
        rng = _rng(seed)
        pts, nrm = [], []
        tol = 1e-9
        for k, prim in enumerate(self.add):
            p, n = prim.sample(max(int(prim.area() / spacing**2), 1), rng)
            others = [a for j, a in enumerate(self.add) if j != k]
            keep = np.all([o.sdf(p) > tol for o in others], axis=0) if others else np.ones(len(p), bool)
            for c in self.cut:
                keep &= c.sdf(p) > tol
            pts.append(p[keep])
            nrm.append(n[keep])
        for k, prim in enumerate(self.cut):
            p, n = prim.sample(max(int(prim.area() / spacing**2), 1), rng)
            keep = np.min([a.sdf(p) for a in self.add], axis=0) < -tol
            for j, c in enumerate(self.cut):
                if j != k:
                    keep &= c.sdf(p) > tol
            pts.append(p[keep])
            nrm.append(-n[keep])
        return np.concatenate(pts), np.concatenate(nrm)

    def on_boundary(self, p, delta: float = 1e-4) -> np.ndarray:
        """Mask ``(n,)``: the zero-level point lies on the outer boundary, not on a face shared inside the union.

        Two primitives that touch (a boss standing on a block) share a face where ``min`` of their distances is zero
        too; a step of ``delta`` along some axis leaves the solid only from an exposed face.
        """
        p = np.atleast_2d(np.asarray(p, float))
        out = np.max([self.sdf(p + sg * delta * u) for u in np.eye(3) for sg in (1.0, -1.0)], axis=0)
        return out > 0.25 * delta  # an exposed face of normal n gives delta · max|n_i| >= delta / √3

    def project(self, p: np.ndarray, iters: int = 8) -> np.ndarray:
        """Points moved onto the surface along the numerical SDF gradient (Newton steps)."""
        p = np.array(p, float)
        e = 1e-6
        for _ in range(iters):
            d = self.sdf(p)
            g = np.stack([(self.sdf(p + e * u) - self.sdf(p - e * u)) / (2 * e) for u in np.eye(3)], -1)
            p -= (d / np.maximum(np.sum(g * g, axis=1), 1e-12))[:, None] * g
        return p


def kr10_base_solid() -> Solid:
    """A CAD-like proxy of the KR10 R1100 sixx base.

    It fits the base's visual-mesh box ``[-0.221, 0.107] × ±0.107 × [0, 0.261]`` m: foot plate with a step, the
    A1 housing cylinder, the rear connector box and its cable socket.
    The frame is the robot's ``base_link``.
    """
    return Solid(
        add=(
            Primitive("box", (0.0, 0.0, 0.0125), (0.107, 0.107, 0.0125)),
            Primitive("box", (0.0, 0.0, 0.035), (0.09, 0.09, 0.01)),
            Primitive("cylinder", (0.0, 0.0, 0.1305), (0.095, 0.1305, 0.0)),
            Primitive("box", (-0.155, 0.0, 0.075), (0.066, 0.07, 0.075)),
            Primitive("cylinder", (-0.205, 0.035, 0.11), (0.018, 0.016, 0.0), ((0, 0, 1), (0, 1, 0), (-1, 0, 0))),
        ),
        name="kr10_base",
    )


def mould_solid() -> Solid:
    """A mould-like part (300 × 200 × 80 mm block): a spherical cavity, a rectangular pocket, a boss and a rib."""
    return Solid(
        add=(
            Primitive("box", (0.0, 0.0, 0.04), (0.15, 0.10, 0.04)),
            Primitive("cylinder", (0.09, -0.055, 0.095), (0.025, 0.015, 0.0)),
            Primitive("box", (-0.12, 0.0, 0.09), (0.01, 0.07, 0.01)),
        ),
        cut=(
            Primitive("sphere", (-0.03, 0.01, 0.16), (0.105, 0.0, 0.0)),
            Primitive("box", (0.095, 0.05, 0.08), (0.03, 0.025, 0.02)),
        ),
        name="mould",
    )


def random_pose(seed=None, translation_range: float = 0.5, center=(0.6, 0.0, 0.3)) -> np.ndarray:
    """A uniformly random rotation with a translation within ``±translation_range`` of ``center``."""
    rng = _rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return make_transform(quat_to_matrix(q), np.asarray(center) + rng.uniform(-translation_range, translation_range, 3))


def simulate_scribbles(
    solid: Solid,
    T_world_object,
    n_strokes: int = 12,
    stroke_length: float = 0.25,
    step: float = 0.0015,
    region=None,
    noise_m: float = 3e-4,
    outlier_fraction: float = 0.0,
    seed=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pen strokes drawn on ``solid``'s surface, as a world-frame cloud (§4.2.3.3, Fig 4.12).

    Each stroke starts at a random surface point allowed by ``region`` (a predicate on object-frame points;
    default: not the bottom face, which stands on the table), walks ``step`` at a time along a slowly turning
    tangent direction, re-projected onto the surface, and ends after ``stroke_length``, on leaving the region or on
    reaching a face two primitives share inside the solid (:meth:`Solid.on_boundary`: a pen cannot go there).
    Points get isotropic ``noise_m`` (σ) noise; ``outlier_fraction`` of them are lifted 5–30 mm off the surface.

    Returns:
        ``(points_world (M, 3), points_object_true (M, 3))`` (the latter without noise, inliers and outliers alike).
    """
    rng = _rng(seed)
    if region is None:

        def region(p):
            return p[:, 2] > 0.003

    cand, cand_n = solid.surface(spacing=0.004, seed=rng)
    ok = region(cand)
    if not ok.any():
        raise ValueError("region admits no surface point of the solid")
    idx = rng.choice(np.flatnonzero(ok), n_strokes)
    p, nrm = cand[idx], cand_n[idx]
    d = np.cross(nrm, _random_unit(n_strokes, rng))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    alive = np.ones(n_strokes, bool)
    out = [p.copy()]
    for _ in range(int(stroke_length / step)):
        turn = rng.normal(0.0, 0.08, n_strokes)
        d = d * np.cos(turn)[:, None] + np.cross(nrm, d) * np.sin(turn)[:, None]
        q = solid.project(p + step * d)
        mv = q - p
        norm = np.linalg.norm(mv, axis=1, keepdims=True)
        e = 1e-6
        g = np.stack([(solid.sdf(q + e * u) - solid.sdf(q - e * u)) / (2 * e) for u in np.eye(3)], -1)
        nrm = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        d = mv / np.maximum(norm, 1e-12)
        d -= np.sum(d * nrm, axis=1, keepdims=True) * nrm
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        alive &= region(q) & (np.abs(solid.sdf(q)) < 1e-5) & solid.on_boundary(q) & (norm[:, 0] > 0.2 * step)
        p = q
        if not alive.any():
            break
        out.append(p[alive].copy())
    true = np.concatenate(out)
    meas = true + rng.normal(0.0, noise_m, true.shape) if noise_m > 0 else true.copy()
    lift = rng.random(len(true)) < outlier_fraction
    if lift.any():
        nn = solid.project(true[lift])  # on-surface; lift along the local gradient direction
        g = np.stack([(solid.sdf(nn + 1e-6 * u) - solid.sdf(nn - 1e-6 * u)) / 2e-6 for u in np.eye(3)], -1)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        meas[lift] = true[lift] + rng.uniform(0.005, 0.03, (int(lift.sum()), 1)) * g
    T = np.asarray(T_world_object, float)
    return meas @ T[:3, :3].T + T[:3, 3], true
