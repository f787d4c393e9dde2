"""The knife, its camera and the simulator's shared pieces: geometry/material, the mount camera, the crop.

Frames and units: the MuJoCo world frame of the knife simulator (:class:`knife_net.KnifeStream`) *is* the mount
frame M (metres inside; mm/deg in labels). Origin at the clamp edge on the blade mid-surface centreline, ``x`` along
the blade, ``z`` the back-face normal (camera side, the side the blade bends toward).

Discretization (why it converges fast): the blade is ``N = n_segments`` rigid links with hinges at
``x_j = (j − ½)·ℓ`` (``ℓ = L/N``, ``j = 1..N``), each with rotational stiffness ``k = E·I/ℓ``. The rigid half-link
``[0, ℓ/2]`` is part of the clamp body and the last link is a half-link ``[(N−½)ℓ, L]``. Hinge ``j`` lumps the
curvature of the interval ``[(j−1)ℓ, jℓ]``: this is the midpoint rule for ``θ(s) = ∫κ`` and for the position
integral, so tip deflection and angle converge as ``O(1/N²)``. With ``N = 20`` the chain is within ~0.1 % of the
elastica (see tests).

Settle scheme (quasi-static): gravity and contacts are off (the tip load stands in for the surface). The Euler
integrator treats joint damping implicitly, so with a very large step ``dt`` and damping ``c = k·dt/ω`` the inertia
is negligible (``c·dt ≫ M``) and one step is the relaxed fixed-point update ``q ← q + ω (Jᵀ(q) F / k − q)``: in joint
coordinates the bending stiffness is the *diagonal* ``k·I``, so every bending mode relaxes at the same rate. The
load's geometric stiffness ``g`` makes the per-step error factor ``1 − ω(1 + g)``; ``ω = 0.5`` keeps it inside
(−1, 1) for the loads in range. Loads are dead (fixed direction), applied through ``xfrc_applied`` of a massless-ish
``tip`` body whose centre of mass is the tip point of the centreline.

Camera: ``CameraParams.crop`` selects the part of the 640×480 D435 frame that is rendered (default ``DEFAULT_CROP``:
the region holding the clamp edge and the blade at every deflection plus the camera mount error), at 128 × 84 px
with square pixels; ``intrinsics()`` is the camera matrix of that rendered image.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from typing import Any

import numpy as np

from cfw_learn import Config, matrix_to_quat

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_CROP", "PHI_MAX_DEG", "CameraParams", "KnifeParams", "look_at_rotation", "recommended_roi"]

PHI_MAX_DEG = 52.0
"""Default tip angle (deg) that the largest sampled loads reach: at 52° the nominal 100 mm blade's tip shortening
covers the issue's Δx 0–20 mm (at 45° it tops out at 16 mm); Δz then reaches about 56 mm, Δφ 52°."""

_CLAMP_LEN = 0.030  # m, clamp block length behind the clamp edge (x < 0)
_CLAMP_TOP = 0.006  # m, height of the clamp top above the blade mid-surface (camera side)
_BACKGROUND_Z = -0.080  # m, surface/background plane below the blade
_STEP_DT = 1.0  # s, quasi-static "step" (see module docstring)
_RELAX = 0.5  # fixed-point relaxation ω per step (robust for geometric stiffness ratios g in (-1, 3))


@dataclasses.dataclass
class KnifeParams(Config):
    """Geometry and material of one knife (mm, GPa).

    Attributes:
        length_mm: free length ``L`` from the clamp edge to the tip.
        width_mm: blade width ``b``.
        thickness_mm: blade thickness ``t``.
        youngs_gpa: Young's modulus ``E``.
        n_segments: hinge-chain links ``N``.
        dot_pitch_mm: spacing of the printed dot grid on the back face.
        dot_diameter_mm: printed dot diameter.
    """

    length_mm: float = 100.0
    width_mm: float = 60.0
    thickness_mm: float = 0.5
    youngs_gpa: float = 200.0
    n_segments: int = 20
    dot_pitch_mm: float = 6.0
    dot_diameter_mm: float = 2.5

    def validate(self) -> None:
        super().validate()
        for name in ("length_mm", "width_mm", "thickness_mm", "youngs_gpa", "dot_pitch_mm", "dot_diameter_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"KnifeParams.{name} must be a positive number, got {v!r}")
        if not (isinstance(self.n_segments, int) and 2 <= self.n_segments <= 200):
            raise ValueError(f"KnifeParams.n_segments must be an int in [2, 200], got {self.n_segments!r}")
        if self.dot_diameter_mm >= self.dot_pitch_mm:
            raise ValueError(
                f"KnifeParams.dot_diameter_mm ({self.dot_diameter_mm}) must be < dot_pitch_mm ({self.dot_pitch_mm})"
            )
        if self.thickness_mm >= 0.2 * self.width_mm:
            raise ValueError(f"KnifeParams.thickness_mm {self.thickness_mm} is not thin against width {self.width_mm}")

    @property
    def ei_nm2(self) -> float:
        """Bending stiffness ``E·b·t³/12`` in N·m²."""
        return self.youngs_gpa * 1e9 * (self.width_mm * 1e-3) * (self.thickness_mm * 1e-3) ** 3 / 12.0


# Default crop of the 640x480 reference frame: pixels [26, 570) x [61, 418), i.e. 544 x 357 px, which hold the
# blade and the clamp edge at every deflection in range under the full camera jitter (>= 13 px margin; see
# ``recommended_roi``), rendered at 128 x 84 = exactly 4/17 scale in both axes (square pixels).
DEFAULT_CROP = (26 / 640, 61 / 480, 570 / 640, 418 / 480)


@dataclasses.dataclass
class CameraParams(Config):
    """Mount camera: RealSense-D435-like intrinsics (given at ``ref`` resolution), a crop, and its pose in M.

    The rendered image is the ``crop`` of the ``ref_width × ref_height`` frame scaled to ``width × height``: rays are
    only spent on the region the network sees. A real full-frame recording matches the render after cropping with
    ``PreprocessParams(roi=camera.crop)`` (the default crop lies on whole reference pixels); a sim dataset of a
    cropped camera uses ``roi=(0, 0, 1, 1)`` (what ``recommended_roi`` returns for it).

    Attributes:
        width, height: render resolution in pixels (default 128 × 84: the default crop at 4/17 scale).
        fx, fy, cx, cy: pinhole intrinsics at ``ref_width × ref_height`` (OpenCV convention, pixel centres at
            integer coordinates).
        ref_width, ref_height: resolution the intrinsics refer to.
        crop: ``(x0, y0, x1, y1)`` fractions of the reference frame that the render covers; ``(0, 0, 1, 1)`` = full
            frame. Pixel aspect is square when ``width / height`` equals the crop's aspect in reference pixels.
        pos_mm: camera centre in the mount frame.
        look_at_mm: point on the optical axis in the mount frame; image ``x`` points along ``+x_M`` as far as
            possible, so the blade runs left → right.
    """

    width: int = 128
    height: int = 84
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 320.0
    cy: float = 240.0
    ref_width: int = 640
    ref_height: int = 480
    crop: tuple[float, float, float, float] = DEFAULT_CROP
    pos_mm: tuple[float, float, float] = (-30.0, 0.0, 135.0)
    look_at_mm: tuple[float, float, float] = (48.0, 0.0, 22.0)

    def validate(self) -> None:
        super().validate()
        for name in ("width", "height", "ref_width", "ref_height"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 8 <= v <= 4096):
                raise ValueError(f"CameraParams.{name} must be an int in [8, 4096], got {v!r}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CameraParams.{name} must be > 0, got {v!r}")
        c = tuple(self.crop)
        if not (
            len(c) == 4
            and all(isinstance(v, int | float) and math.isfinite(v) for v in c)
            and 0.0 <= c[0] < c[2] <= 1.0
            and 0.0 <= c[1] < c[3] <= 1.0
        ):
            raise ValueError(f"CameraParams.crop must be fractions (x0, y0, x1, y1) with 0 <= x0 < x1 <= 1, got {c!r}")
        if len(self.pos_mm) != 3 or len(self.look_at_mm) != 3:
            raise ValueError(
                f"CameraParams.pos_mm/look_at_mm must have 3 entries, got {self.pos_mm}, {self.look_at_mm}"
            )
        if np.linalg.norm(np.subtract(self.look_at_mm, self.pos_mm)) < 1.0:
            raise ValueError(f"CameraParams.look_at_mm {self.look_at_mm} coincides with pos_mm {self.pos_mm}")

    @property
    def is_cropped(self) -> bool:
        """Whether the render covers less than the full reference frame."""
        return tuple(float(v) for v in self.crop) != (0.0, 0.0, 1.0, 1.0)

    def intrinsics(self) -> np.ndarray:
        """``(3, 3)`` OpenCV camera matrix of the rendered (cropped and scaled) image.

        With pixel centres at integers, the image spans ``[-½, W-½]``; a crop starting at reference pixel edge
        ``e = x0·ref_width`` scaled by ``s = width / (crop width in ref pixels)`` maps ``u ↦ (u + ½ − e)·s − ½``.
        """
        x0, y0, x1, y1 = (float(v) for v in self.crop)
        ex, ey = x0 * self.ref_width, y0 * self.ref_height
        sx = self.width / ((x1 - x0) * self.ref_width)
        sy = self.height / ((y1 - y0) * self.ref_height)
        return np.array(
            [
                [self.fx * sx, 0.0, (self.cx + 0.5 - ex) * sx - 0.5],
                [0.0, self.fy * sy, (self.cy + 0.5 - ey) * sy - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )

    def T_mount_cam(self) -> np.ndarray:
        """``(4, 4)`` pose of the OpenCV camera frame (x right, y down, z forward) in the mount frame, metres."""
        T = np.eye(4)
        T[:3, :3] = look_at_rotation(np.asarray(self.pos_mm, float), np.asarray(self.look_at_mm, float))
        T[:3, 3] = np.asarray(self.pos_mm, float) * 1e-3
        return T


def look_at_rotation(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``R_mount_cam`` of an OpenCV camera at ``pos`` looking at ``target``, image x as close to +x_M as possible."""
    z = target - pos
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:  # looking along x: fall back to y
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _mj_cam_quat(T_mount_cam: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion(s) ``[w x y z]`` (camera looks along −z, y up) from OpenCV pose(s) ``(..., 4, 4)``."""
    q = matrix_to_quat(T_mount_cam[..., :3, :3] @ np.diag([1.0, -1.0, -1.0]))  # [x y z w]
    return q[..., [3, 0, 1, 2]]


@functools.cache
def _pack_kernel() -> Any:
    """Warp kernel: packed ``0x00RRGGBB`` + float depth (m) → uint8 RGB and uint16 depth (mm, clipped, rounded)."""
    import warp as wp

    @wp.kernel(module="unique", enable_backward=False)
    def pack(
        rgb_in: wp.array2d[wp.uint32],
        depth_in: wp.array2d[wp.float32],
        scale: wp.float32,
        rgb_out: wp.array2d[wp.uint8],
        depth_out: wp.array2d[wp.uint16],
    ):
        w, p = wp.tid()
        v = rgb_in[w, p]
        rgb_out[w, 3 * p] = wp.uint8((v >> wp.uint32(16)) & wp.uint32(255))
        rgb_out[w, 3 * p + 1] = wp.uint8((v >> wp.uint32(8)) & wp.uint32(255))
        rgb_out[w, 3 * p + 2] = wp.uint8(v & wp.uint32(255))
        d = wp.clamp(wp.round(depth_in[w, p] * scale), 0.0, 65535.0)
        depth_out[w, p] = wp.uint16(int(d))

    return pack


# ---------------------------------------------------------------------- dataset generation


@functools.lru_cache(maxsize=8)
def _alpha_max_table(phi_max_deg: float, betas_deg: tuple[float, ...]) -> np.ndarray:
    """Force parameter ``α = F L²/EI`` at which the tip angle reaches ``phi_max_deg``, per force tilt ``β``."""
    from ._elastica import _solve_nd

    mesh = np.linspace(0.0, 1.0, 101)
    out = []
    for b in np.radians(betas_deg):
        sol, prev = None, (0.0, 0.0)
        for a in np.arange(0.2, 4.01, 0.2):
            guess = None if sol is None else sol.sol(mesh)
            sol = _solve_nd(-a * math.sin(b), a * math.cos(b), 0.0, guess, mesh)
            phi = math.degrees(sol.sol(1.0)[0])
            if phi >= phi_max_deg:
                out.append(prev[0] + (a - prev[0]) * (phi_max_deg - prev[1]) / (phi - prev[1]))
                break
            prev = (a, phi)
        else:
            out.append(4.0)
    return np.array(out)


def _blade_envelope_mm(knife: KnifeParams, phi_max_deg: float) -> np.ndarray:
    """``(n, 3)`` mount-frame points (mm): clamp edge corners and blade edges at the extreme deflections."""
    from ._elastica import elastica_tip

    L, b, EI = knife.length_mm, knife.width_mm, knife.ei_nm2
    betas = tuple(np.linspace(-30, 45, 6).round(6))
    amax = _alpha_max_table(phi_max_deg, betas)
    pts = [[-3.0, y, _CLAMP_TOP * 1e3] for y in (-b / 2, b / 2)]
    for beta in (-30.0, 0.0, 45.0):
        F = float(np.interp(beta, betas, amax)) * EI / (L * 1e-3) ** 2
        br = math.radians(beta)
        for scale in (0.0, 0.5, 1.0):
            r = elastica_tip(L, EI, (-scale * F * math.sin(br), scale * F * math.cos(br)), n_points=21)
            for x, z in zip(r.x_mm, r.z_mm, strict=True):
                pts += [[x, -b / 2, z], [x, b / 2, z]]
    return np.array(pts)


def recommended_roi(
    camera: CameraParams | None = None,
    knife: KnifeParams | None = None,
    phi_max_deg: float = PHI_MAX_DEG,
    margin: float = 0.04,
) -> tuple[float, float, float, float]:
    """Preprocessing crop ``(x0, y0, x1, y1)`` (fractions of the rendered image) for the network input.

    Full-frame camera (``crop=(0, 0, 1, 1)``): the box holding the clamp edge and the blade at every deflection up
    to ``phi_max_deg`` (elastica shapes for the extreme force tilts), widened by ``margin`` for the camera jitter.
    Cropped camera: the render already *is* that region, so this returns ``(0, 0, 1, 1)`` (a warning is logged if
    the blade envelope, without margin, leaves the rendered image — the crop is then too tight for this knife).
    """
    camera = camera or CameraParams()
    knife = knife or KnifeParams()
    lo, hi = _envelope_fractions(camera, knife, phi_max_deg)
    if camera.is_cropped:
        tol = 1.0 / max(camera.width, camera.height)
        if np.any(lo < -tol) or np.any(hi > 1.0 + tol):
            log.warning(
                "recommended_roi: the blade envelope %s..%s (fractions of the render) leaves the camera crop %s",
                np.round(lo, 3), np.round(hi, 3), tuple(round(float(v), 4) for v in camera.crop),
            )  # fmt: skip
        return (0.0, 0.0, 1.0, 1.0)
    x0, y0 = lo - margin
    x1, y1 = hi + margin
    return (float(max(x0, 0.0)), float(max(y0, 0.0)), float(min(x1, 1.0)), float(min(y1, 1.0)))


def _envelope_fractions(camera: CameraParams, knife: KnifeParams, phi_max_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Min and max ``(u, v)`` of the blade envelope as fractions of the rendered image."""
    K, T = camera.intrinsics(), camera.T_mount_cam()
    P = (_blade_envelope_mm(knife, phi_max_deg) * 1e-3 - T[:3, 3]) @ T[:3, :3]
    uv = P @ K.T
    uv = (uv[:, :2] / uv[:, 2:] + 0.5) / [camera.width, camera.height]  # pixel edges: image spans [0, 1]
    return uv.min(0), uv.max(0)
