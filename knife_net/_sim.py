"""Knife simulator on MuJoCo Warp: a clamped spring-steel blade as a hinge chain, a mount camera, RGB + depth.

Frames and units: the MuJoCo world frame *is* the mount frame M of the spec (metres inside; mm/deg in labels).
Origin at the clamp edge on the blade mid-surface centreline, ``x`` along the blade, ``z`` the back-face normal
(camera side, the side the blade bends toward).

Discretization (why it converges fast): the blade is ``N = n_segments`` rigid links with hinges at
``x_j = (j − ½)·ℓ`` (``ℓ = L/N``, ``j = 1..N``), each with rotational stiffness ``k = E·I/ℓ``. The rigid half-link
``[0, ℓ/2]`` is part of the clamp body and the last link is a half-link ``[(N−½)ℓ, L]``. Hinge ``j`` lumps the
curvature of the interval ``[(j−1)ℓ, jℓ]``: this is the midpoint rule for ``θ(s) = ∫κ`` and for the position
integral, so tip deflection and angle converge as ``O(1/N²)`` (hinges at the interval ends would be ``O(1/N)``).
With ``N = 20`` the chain is within ~0.1 % of the elastica (see tests).

Settle scheme (quasi-static): gravity is off (the 23 g blade would sag 0.2 mm — real data gets its labels from the
cloud anyway) and contacts are off (the tip load stands in for the surface). The Euler integrator treats joint
damping implicitly, so with a very large step ``dt`` and damping ``c = k·dt/ω`` the inertia is negligible
(``c·dt ≫ M``) and one step is the relaxed fixed-point update ``q ← q + ω (Jᵀ(q) F / k − q)``: in joint
coordinates the bending stiffness is the *diagonal* ``k·I``, so every bending mode relaxes at the same rate and
the chain reaches equilibrium in a few tens of steps. The load's geometric stiffness ``g`` (``Jᵀ F`` changes with
``q``) makes the per-step error factor ``1 − ω(1 + g)``; ``ω = 0.5`` keeps it inside (−1, 1) for the loads in range
(``g`` from ≈ −0.6 pushed back to ≈ 1.5 at α = 2), and ``settle`` accelerates the slow monotone cases with an
Aitken extrapolation of the joint angles (then keeps stepping until the step size is below the tolerance, so the
final state is a simulator equilibrium). Loads are dead (fixed direction) and applied
through ``xfrc_applied`` of a massless-ish ``tip`` body whose centre of mass is the tip point of the centreline.

Camera and render cost: ``CameraParams.crop`` selects the part of the 640×480 D435 frame that is rendered (default
``DEFAULT_CROP``: the region holding the clamp edge and the blade at every deflection plus the camera jitter), at
128 × 84 px with square pixels; ``intrinsics()`` is the camera matrix of that rendered image. Rays are only spent on
what the network sees (2.6 ms/image on one CPU core vs 3.8 ms for the full frame at 160×120). Dataset generation
(``generate``, multi-process) and ``sim_throughput`` live in ``knife_net._simgen`` and are re-exported here.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import math
from typing import Any

import mujoco
import numpy as np

from cfw_learn import Config, axis_angle_to_matrix, matrix_to_quat, quat_to_matrix, resolve_device, warp_module

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CROP",
    "CameraParams",
    "KnifeParams",
    "KnifeSim",
    "PHI_MAX_DEG",
    "RandomizationParams",
    "randomization_profile",
    "build_mjcf",
    "generate",
    "look_at_rotation",
    "recommended_roi",
    "sample_loads",
    "sample_source_knives",
    "sim_throughput",
]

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


def dot_layout(knife: KnifeParams) -> np.ndarray:
    """``(n, 2)`` dot centres ``(x, y)`` in metres on the undeformed back face (grid centred across the width)."""
    p, r = knife.dot_pitch_mm * 1e-3, 0.5 * knife.dot_diameter_mm * 1e-3
    L, b = knife.length_mm * 1e-3, knife.width_mm * 1e-3
    xs = np.arange(0.5 * p, L - r - 1e-9, p)
    ny = int(math.floor((b - 2 * r) / p)) + 1
    ys = (np.arange(ny) - 0.5 * (ny - 1)) * p
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def build_mjcf(knife: KnifeParams, camera: CameraParams) -> str:
    """MJCF of mount/clamp block, hinge-chain blade with render-only dot geoms, background, a light, camera.

    Dots are thin render-only cylinders (2 µm proud of the back face) so their size and colour can be randomized
    per world through ``geom_size``/``geom_rgba``; they cost ~15 % of the render time (textures would save that but
    cannot change dot size per world). One light: a second one costs ~30 % render time on the CPU.
    Geom names: ``clamp``, ``blade_root``, ``blade_<j>``, ``dot_<i>``, ``background``; bodies ``seg_<j>`` and
    ``tip``; joints ``hinge_<j>``; camera ``mount_cam``; light ``key``.
    """
    knife.validate()
    camera.validate()
    N = knife.n_segments
    L, b, t = knife.length_mm * 1e-3, knife.width_mm * 1e-3, knife.thickness_mm * 1e-3
    ell = L / N
    k = knife.ei_nm2 / ell
    damping = k * _STEP_DT / _RELAX
    r_dot = 0.5 * knife.dot_diameter_mm * 1e-3
    dots = dot_layout(knife)
    # Link j (1..N) spans [(j-1/2) l, min((j+1/2) l, L)]; link 0 = [0, l/2] belongs to the clamp.
    starts = np.concatenate([[0.0], (np.arange(1, N + 1) - 0.5) * ell])
    ends = np.minimum(np.concatenate([[0.5 * ell], (np.arange(1, N + 1) + 0.5) * ell]), L)
    owner = np.clip(np.floor(dots[:, 0] / ell + 0.5).astype(int), 0, N)
    T = camera.T_mount_cam()
    # MuJoCo Warp casts the ray of pixel px through (px + 0.5 - W/2 + principal) / focal; the −0.5 makes the
    # renders follow OpenCV's convention (pixel centre at integer u) with camera.intrinsics().
    cq = _mj_cam_quat(T)
    cp = T[:3, 3]
    W, H = camera.width, camera.height
    Kc = camera.intrinsics()
    blade_rgba = "0.72 0.74 0.76 1"
    dot_rgba = "0.05 0.05 0.05 1"
    gattr = 'contype="0" conaffinity="0"'
    dot_h = 2e-6

    def dot_geoms(j: int, x0: float) -> str:
        out = []
        for i in np.nonzero(owner == j)[0]:
            x, y = dots[i]
            out.append(
                f'<geom name="dot_{i}" type="cylinder" size="{r_dot:.6g} {dot_h:.3g}" '
                f'pos="{x - x0:.6g} {y:.6g} {0.5 * t:.6g}" rgba="{dot_rgba}" mass="0" {gattr}/>'
            )
        return "\n".join(out)

    def link(j: int) -> str:
        x0, x1 = starts[j], ends[j]
        # The box reaches t/2 back into the previous link so the back face has no gaps at the (small) hinge
        # kinks; it ends exactly at the link end (the tip of the last link).
        half = 0.5 * (x1 - x0 + 0.5 * t)
        geoms = (
            f'<geom name="blade_{j}" type="box" size="{half:.6g} {0.5 * b:.6g} {0.5 * t:.6g}" '
            f'pos="{x1 - x0 - half:.6g} 0 0" rgba="{blade_rgba}" density="7850" {gattr}/>\n' + dot_geoms(j, x0)
        )
        child = (
            link(j + 1)
            if j < N
            else (
                f'<body name="tip" pos="{x1 - x0:.6g} 0 0">'
                '<inertial pos="0 0 0" mass="1e-6" diaginertia="1e-12 1e-12 1e-12"/></body>'
            )
        )
        return (
            f'<body name="seg_{j}" pos="{(x0 - (starts[j - 1] if j > 1 else 0.0)):.6g} 0 0">\n'
            f'<joint name="hinge_{j}" type="hinge" axis="0 -1 0" stiffness="{k:.9g}" damping="{damping:.9g}"/>\n'
            f"{geoms}\n{child}\n</body>"
        )

    root_half = 0.5 * ends[0]
    xml = f"""<mujoco model="knife">
  <compiler angle="radian"/>
  <option timestep="{_STEP_DT}" integrator="Euler" gravity="0 0 0" iterations="1" ls_iterations="1">
    <flag contact="disable" gravity="disable" constraint="disable" warmstart="disable"/>
  </option>
  <visual><map znear="0.01" zfar="5"/></visual>
  <worldbody>
    <light name="key" pos="0.05 0.12 0.25" dir="0 -0.4 -1" directional="false" diffuse="0.7 0.7 0.7"
      ambient="0.25 0.25 0.25" specular="0.1 0.1 0.1" castshadow="false"/>
    <camera name="mount_cam" pos="{cp[0]:.6g} {cp[1]:.6g} {cp[2]:.6g}"
      quat="{cq[0]:.9g} {cq[1]:.9g} {cq[2]:.9g} {cq[3]:.9g}"
      resolution="{W} {H}" sensorsize="{W} {H}" focal="{Kc[0, 0]:.9g} {Kc[1, 1]:.9g}"
      principal="{0.5 * W - Kc[0, 2] - 0.5:.9g} {0.5 * H - Kc[1, 2] - 0.5:.9g}"/>
    <geom name="background" type="box" size="0.5 0.5 0.005" pos="0.05 0 {_BACKGROUND_Z - 0.005}"
      rgba="0.45 0.42 0.38 1" {gattr}/>
    <geom name="clamp" type="box" size="{0.5 * _CLAMP_LEN} {0.5 * b + 0.005} {0.5 * (_CLAMP_TOP + 0.01)}"
      pos="{-0.5 * _CLAMP_LEN} 0 {0.5 * (_CLAMP_TOP - 0.01)}" rgba="0.15 0.15 0.17 1" {gattr}/>
    <geom name="blade_root" type="box" size="{root_half + 0.5 * t} {0.5 * b} {0.5 * t}" pos="{root_half} 0 0"
      rgba="{blade_rgba}" {gattr}/>
    {dot_geoms(0, 0.0)}
    {link(1)}
  </worldbody>
</mujoco>"""
    return xml


@dataclasses.dataclass
class RandomizationParams(Config):
    """Per-world appearance randomization in the simulator (image-space noise lives in ``_augment``).

    Ranges are ``(lo, hi)`` of uniform draws. Plaster smudges occlude dots by recolouring the chosen dots with the
    plaster colour (done here, through ``geom_rgba``); the ``ood`` profile occludes exactly 20 % of the dots.
    Every ``ood`` range lies outside the defaults (tint 0.20 vs ≤ 0.12, diffuse 0.9–1.1 vs ≤ 0.85, ambient
    0.02–0.08 vs ≥ 0.09, elevation 15–35° vs ≥ 38°, smudges 20 % vs ≤ 15 %).
    """

    blade_grey: tuple[float, float] = (0.55, 0.85)
    tint: float = 0.12  # per-channel colour tint amplitude of blade/light
    dot_contrast: tuple[float, float] = (0.65, 0.95)  # 1 = black dots
    dot_scale: tuple[float, float] = (0.85, 1.15)  # dot diameter factor
    smudge_frac: tuple[float, float] = (0.0, 0.15)  # fraction of dots under plaster
    background_grey: tuple[float, float] = (0.15, 0.85)
    clamp_grey: tuple[float, float] = (0.05, 0.35)
    light_diffuse: tuple[float, float] = (0.45, 0.85)
    light_ambient: tuple[float, float] = (0.09, 0.35)
    light_offset_m: float = 0.08  # light position jitter (each axis, ± m)
    light_elevation_deg: tuple[float, float] = (38.0, 90.0)  # elevation of the light above the blade plane
    cam_pos_jitter_mm: float = 1.5  # mount tolerance, ± per axis
    cam_rot_jitter_deg: float = 0.75  # mount tolerance, rotation about a random axis

    def validate(self) -> None:
        super().validate()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                if len(v) != 2 or not (v[0] <= v[1]) or not all(math.isfinite(x) for x in v):
                    raise ValueError(f"RandomizationParams.{f.name} must be (lo, hi) with lo <= hi, got {v!r}")
            elif not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RandomizationParams.{f.name} must be >= 0, got {v!r}")
        if not (0 <= self.smudge_frac[0] and self.smudge_frac[1] <= 1):
            raise ValueError(f"RandomizationParams.smudge_frac must lie in [0, 1], got {self.smudge_frac!r}")


def randomization_profile(name: str) -> RandomizationParams:
    """``"train"`` (default ranges), ``"ood"`` (unseen low/tinted lighting, 20 % of dots occluded) or ``"none"``."""
    if name == "train":
        return RandomizationParams()
    if name == "ood":
        return RandomizationParams(
            tint=0.20,
            smudge_frac=(0.20, 0.20),
            light_diffuse=(0.9, 1.1),
            light_ambient=(0.02, 0.08),
            light_elevation_deg=(15.0, 35.0),
        )
    if name == "none":
        z = (0.0, 0.0)
        return RandomizationParams(
            blade_grey=(0.7, 0.7), tint=0.0, dot_contrast=(0.9, 0.9), dot_scale=(1.0, 1.0), smudge_frac=z,
            background_grey=(0.45, 0.45), clamp_grey=(0.15, 0.15), light_diffuse=(0.6, 0.6), light_ambient=(0.25, 0.25),
            light_offset_m=0.0, light_elevation_deg=(70.0, 70.0), cam_pos_jitter_mm=0.0, cam_rot_jitter_deg=0.0,
        )  # fmt: skip
    raise ValueError(f"randomization profile must be 'train', 'ood' or 'none', got {name!r}")


class KnifeSim:
    """Batched knife worlds on MuJoCo Warp: tip loads → quasi-static settle → ground truth and RGB-D renders.

    Args:
        knife: blade geometry/material.
        camera: mount camera.
        nworld: number of parallel worlds ``B``.
        device: ``"cpu"``, ``"cuda"``, ``"auto"`` or ``None`` (see ``cfw_learn.resolve_device``).
        seed: seed of the appearance randomization stream.
        copy_threads: threads of :meth:`render`'s host copy into the returned arrays, whose page faults then run in
            parallel (``None``: 4 on CUDA, where it made one 4 096-world render 2.4× faster on an H100 host; 1 on
            the CPU, where the ray cast dominates).
    """

    _BATCHED = ("geom_rgba", "geom_size", "light_pos", "light_dir", "light_diffuse", "light_ambient")
    _BATCHED_CAM = ("cam_pos", "cam_quat")

    def __init__(
        self,
        knife: KnifeParams | None = None,
        camera: CameraParams | None = None,
        nworld: int = 16,
        device: str | None = None,
        seed: int = 0,
        copy_threads: int | None = None,
    ) -> None:
        self._wp = warp_module()  # quiet init first: importing mujoco_warp would init Warp with its stdout banner
        import mujoco_warp as mjw

        self.knife = knife or KnifeParams()
        self.camera = camera or CameraParams()
        if not (isinstance(nworld, int) and nworld >= 1):
            raise ValueError(f"nworld must be a positive int, got {nworld!r}")
        self.nworld = nworld
        self.device = resolve_device(device)
        if copy_threads is not None and not (isinstance(copy_threads, int) and copy_threads >= 1):
            raise ValueError(f"copy_threads must be None or an int >= 1, got {copy_threads!r}")
        self.copy_threads = copy_threads or (4 if self.device.is_cuda else 1)
        self.rng = np.random.default_rng(seed)
        self._mjw = mjw
        self.mjm = mujoco.MjModel.from_xml_string(build_mjcf(self.knife, self.camera))
        mjd = mujoco.MjData(self.mjm)
        mujoco.mj_forward(self.mjm, mjd)
        name = lambda t, i: mujoco.mj_id2name(self.mjm, t, i) or ""  # noqa: E731
        geom_names = [name(mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(self.mjm.ngeom)]
        self.dot_ids = np.array([i for i, n in enumerate(geom_names) if n.startswith("dot_")])
        self.blade_ids = np.array([i for i, n in enumerate(geom_names) if n.startswith("blade_")])
        self.clamp_id = geom_names.index("clamp")
        self.background_id = geom_names.index("background")
        self.tip_body = mujoco.mj_name2id(self.mjm, mujoco.mjtObj.mjOBJ_BODY, "tip")
        self._base = {f: getattr(self.mjm, f).copy() for f in self._BATCHED + self._BATCHED_CAM}
        self.T_mount_cam_nominal = self.camera.T_mount_cam()
        with self._wp.ScopedDevice(self.device.warp):
            self.m = mjw.put_model(self.mjm, batch_sizes={f: nworld for f in self._BATCHED + self._BATCHED_CAM})
            self.d = mjw.put_data(self.mjm, mjd, nworld=nworld)
            if hasattr(self.m.opt, "warn_overflow"):  # no constraints: the solver's iteration warning is moot
                self.m.opt.warn_overflow = 0
            self.rc = mjw.create_render_context(
                self.mjm,
                nworld=nworld,
                cam_res=(self.camera.width, self.camera.height),
                render_rgb=True,
                render_depth=True,
                use_textures=False,
                use_shadows=False,
                enable_specular=False,
                enable_emission=False,
                enable_backface_culling=False,
            )
        self._xfrc = np.zeros((nworld, self.mjm.nbody, 6), dtype=np.float32)
        self._rgb8: Any = None
        self._depth16: Any = None
        self._pinned: Any = None
        self._copy_pool: Any = None
        self._graphs: dict[int, Any] = {}  # CUDA: steps per replay → Warp graph (None: capture failed, eager)
        self.last_settle_steps = 0

    # ------------------------------------------------------------------ physics
    def set_loads(self, force_n: np.ndarray, moment_nm: np.ndarray | None = None) -> None:
        """Dead tip loads per world: ``force_n`` ``(B, 2)`` = ``(Fx, Fz)`` N in M, ``moment_nm`` ``(B,)`` (+: to +z)."""
        f = np.asarray(force_n, dtype=np.float64)
        if f.shape != (self.nworld, 2) or not np.all(np.isfinite(f)):
            raise ValueError(f"force_n must be a finite ({self.nworld}, 2) array, got shape {f.shape}")
        mo = np.zeros(self.nworld) if moment_nm is None else np.asarray(moment_nm, dtype=np.float64)
        if mo.shape != (self.nworld,) or not np.all(np.isfinite(mo)):
            raise ValueError(f"moment_nm must be a finite ({self.nworld},) array, got shape {mo.shape}")
        self._xfrc[:] = 0.0
        self._xfrc[:, self.tip_body, 0] = f[:, 0]
        self._xfrc[:, self.tip_body, 2] = f[:, 1]
        self._xfrc[:, self.tip_body, 4] = -mo  # torque about -y bends toward +z (hinge axis is -y)
        self.d.xfrc_applied.assign(self._xfrc)

    def reset_state(self) -> None:
        """Undeformed blade in every world."""
        self.d.qpos.zero_()
        self.d.qvel.zero_()

    def settle(self, max_steps: int = 200, tol_rad: float = 2e-7, check_every: int = 2) -> int:
        """Quasi-static relaxation to equilibrium under the current loads (continues from the current state).

        Returns:
            Steps taken. Stops when the largest joint-angle change per step is below ``tol_rad`` in every world.
        """
        mjw, wp = self._mjw, self._wp
        steps, prev, dq = 0, None, np.inf
        with wp.ScopedDevice(self.device.warp):
            while steps < max_steps:
                self._steps(check_every)
                steps += check_every
                q = self.d.qpos.numpy()
                step = self.d.qvel.numpy() * _STEP_DT  # the last step's joint-angle change
                dq = float(np.abs(step).max())
                if not np.isfinite(dq):
                    raise RuntimeError("knife simulation diverged (non-finite joint angles)")
                if dq < tol_rad:
                    break
                if prev is not None and steps % (4 * check_every) == 0:
                    # Aitken Δ² per world on monotone (geometric) convergence: q* ≈ q + step·r/(1−r).
                    num = np.einsum("wi,wi->w", step, prev)
                    den = np.einsum("wi,wi->w", prev, prev) + 1e-30
                    r = num / den
                    ok = (r > 0.2) & (r < 0.97)
                    if ok.any():
                        q[ok] += step[ok] * (r[ok] / (1.0 - r[ok]))[:, None]
                        self.d.qpos.assign(q)
                        self.d.qvel.zero_()
                    prev = None
                    continue
                prev = step
            else:
                log.warning("settle: not converged after %d steps (max joint step %.2e rad)", steps, dq)
            mjw.kinematics(self.m, self.d)
            mjw.com_pos(self.m, self.d)
            mjw.camlight(self.m, self.d)
        self.last_settle_steps = steps
        return steps

    def _steps(self, n: int) -> None:
        """``n`` ``mjw.step`` calls; on CUDA replayed from one Warp graph per ``n``, recorded on first use.

        The graph holds the addresses of the model and data arrays, which every other method writes in place.
        """
        mjw, wp = self._mjw, self._wp
        graph = self._graphs.get(n) if self.device.is_cuda else None
        if graph is not None:
            wp.capture_launch(graph)
            return
        for _ in range(n):  # this call's steps (on CUDA also loading every module before the capture)
            mjw.step(self.m, self.d)
        if self.device.is_cuda and n not in self._graphs:
            try:
                with wp.ScopedCapture() as cap:  # recorded, not executed
                    for _ in range(n):
                        mjw.step(self.m, self.d)
                self._graphs[n] = cap.graph
            except Exception as e:  # e.g. a driver without stream capture: stay eager
                log.warning("settle: CUDA graph capture failed (%s); stepping eagerly", e)
                self._graphs[n] = None

    def ground_truth(self) -> np.ndarray:
        """``(B, 3)`` labels ``[dx_mm, dz_mm, dphi_deg]`` of the tip point of the mid-surface centreline."""
        xpos = self.d.xpos.numpy()[:, self.tip_body]
        # body orientation from xquat (MuJoCo order w, x, y, z): MuJoCo Warp >= 4.1 keeps no xmat
        R = quat_to_matrix(self.d.xquat.numpy()[:, self.tip_body][:, [1, 2, 3, 0]].astype(np.float64))
        L = self.knife.length_mm
        dphi = np.degrees(np.arctan2(R[:, 2, 0], R[:, 0, 0]))
        return np.stack([L - xpos[:, 0] * 1e3, xpos[:, 2] * 1e3, dphi], axis=1)

    # ------------------------------------------------------------------ appearance
    def randomize(self, params: RandomizationParams, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """Draw per-world appearance (colours, dots, smudges, light, camera jitter) and apply it to the model.

        Returns the per-world columns. Same as :meth:`draw_appearance` followed by :meth:`apply_appearance`.
        """
        fields, cols = self.draw_appearance(params, rng)
        self.apply_appearance(fields)
        return cols

    def draw_appearance(
        self, params: RandomizationParams, rng: np.random.Generator | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The host half of :meth:`randomize`: the model fields to write (by name) and the per-world columns.

        Touches neither the model nor the device, so it can run in a thread while the previous frame renders.
        """
        params.validate()
        rng = self.rng if rng is None else rng
        B, nd = self.nworld, len(self.dot_ids)
        u = lambda r, size=B: rng.uniform(r[0], r[1], size)  # noqa: E731
        # float32 buffers (what the model holds); every value is computed in float64 and rounded once on store
        rgba = np.repeat(self._base["geom_rgba"][None].astype(np.float32), B, axis=0)
        size = np.repeat(self._base["geom_size"][None].astype(np.float32), B, axis=0)
        grey = u(params.blade_grey)
        blade = np.clip(grey[:, None] + rng.uniform(-params.tint, params.tint, (B, 3)), 0, 1)
        rgba[:, self.blade_ids, :3] = blade[:, None]
        contrast = u(params.dot_contrast)
        dot_col = blade * (1.0 - contrast[:, None])
        frac = u(params.smudge_frac)
        n_smudge = np.round(frac * nd).astype(int)
        plaster = np.clip(rng.uniform(0.75, 0.92, (B, 1)) + rng.uniform(-0.03, 0.03, (B, 3)), 0, 1)
        hidden = np.zeros((B, nd), bool)
        for w in range(B):  # one draw per world, in world order (the seeded stream of every dataset)
            hidden[w, rng.choice(nd, size=n_smudge[w], replace=False)] = True
        rgba[:, self.dot_ids, :3] = np.where(hidden[..., None], plaster[:, None], dot_col[:, None])
        scale = u(params.dot_scale)
        size[:, self.dot_ids, 0] *= scale[:, None]
        rgba[:, self.background_id, :3] = np.clip(
            u(params.background_grey)[:, None] + rng.uniform(-0.05, 0.05, (B, 3)), 0, 1
        )
        rgba[:, self.clamp_id, :3] = u(params.clamp_grey)[:, None]
        # Light: a point light above the blade, position jittered, aimed at the blade centre.
        centre = np.array([0.5 * self.knife.length_mm * 1e-3, 0.0, 0.0])
        elev = np.radians(u(params.light_elevation_deg))
        azim = rng.uniform(0, 2 * np.pi, B)
        dist = 0.25
        lpos = centre + dist * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], 1)
        lpos = lpos + rng.uniform(-params.light_offset_m, params.light_offset_m, (B, 3)) * np.array([1, 1, 0.3])
        ldir = centre - lpos
        ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
        diffuse = u(params.light_diffuse)[:, None] * np.clip(1 + rng.uniform(-params.tint, params.tint, (B, 3)), 0, 2)
        ambient = u(params.light_ambient)[:, None] * np.ones((B, 3))
        # Camera pose jitter within the mount tolerance (OpenCV pose → MuJoCo camera quaternion).
        dp = rng.uniform(-params.cam_pos_jitter_mm, params.cam_pos_jitter_mm, (B, 3))
        axis = rng.normal(size=(B, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        ang = rng.uniform(-params.cam_rot_jitter_deg, params.cam_rot_jitter_deg, B)
        R_jitter = axis_angle_to_matrix(axis * np.radians(ang)[:, None])
        T = np.repeat(self.T_mount_cam_nominal[None], B, axis=0)
        T[:, :3, :3] = R_jitter @ T[:, :3, :3]
        T[:, :3, 3] += dp * 1e-3
        cam_pos, cam_quat = T[:, None, :3, 3], _mj_cam_quat(T)[:, None]
        fields = {"geom_rgba": rgba, "geom_size": size, "light_pos": lpos[:, None], "light_dir": ldir[:, None],
                  "light_diffuse": diffuse[:, None], "light_ambient": ambient[:, None], "cam_pos": cam_pos,
                  "cam_quat": cam_quat}  # fmt: skip
        return fields, {
            "blade_grey": grey, "dot_contrast": contrast, "dot_scale": scale, "smudge_frac": n_smudge / max(nd, 1),
            "light_diffuse": diffuse.mean(1), "light_ambient": ambient[:, 0], "light_elev_deg": np.degrees(elev),
            "cam_dx_mm": dp[:, 0], "cam_dy_mm": dp[:, 1], "cam_dz_mm": dp[:, 2], "cam_rot_deg": ang,
        }  # fmt: skip

    def apply_appearance(self, fields: dict[str, np.ndarray]) -> None:
        """Write :meth:`draw_appearance`'s fields (keyed by model field) to the model and update cameras and lights."""
        for name, value in fields.items():
            getattr(self.m, name).assign(value.astype(np.float32, copy=False))
        with self._wp.ScopedDevice(self.device.warp):
            self._mjw.camlight(self.m, self.d)

    # ------------------------------------------------------------------ rendering
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Render the current state.

        Returns:
            ``rgb`` uint8 ``(B, H, W, 3)`` (RGB order) and ``depth`` uint16 ``(B, H, W)`` in mm along the optical
            axis (0 = no return), like an aligned RealSense frame.
        """
        wp = self._wp
        B, H, W = self.nworld, self.camera.height, self.camera.width
        with wp.ScopedDevice(self.device.warp):
            self.render_device()
            if self._rgb8 is None:
                self._rgb8 = wp.empty((B, H * W * 3), dtype=wp.uint8)
                self._depth16 = wp.empty((B, H * W), dtype=wp.uint16)
            wp.launch(
                _pack_kernel(),
                dim=(B, H * W),
                inputs=[self.rc.rgb_data, self.rc.depth_data, 1e3],
                outputs=[self._rgb8, self._depth16],
            )
            src = (self._rgb8, self._depth16)
            if self.device.is_cuda:  # DMA into pinned staging (a pageable copy goes through the driver's staging)
                if self._pinned is None:
                    self._pinned = tuple(wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True) for a in src)
                for host, dev in zip(self._pinned, src, strict=True):
                    wp.copy(host, dev)
                wp.synchronize_device(self.device.warp)
                src = self._pinned
            # .numpy() of a CPU array is a view of the buffer that the next render overwrites: hand out copies
            rgb_src, depth_src = src[0].numpy().reshape(B, H, W, 3), src[1].numpy().reshape(B, H, W)
            n = self.copy_threads
            if n <= 1 or B < 2 * n:
                return rgb_src.copy(), depth_src.copy()
            rgb, depth = np.empty_like(rgb_src), np.empty_like(depth_src)
            if self._copy_pool is None:
                self._copy_pool = concurrent.futures.ThreadPoolExecutor(n, thread_name_prefix="knife-copy")
            edges = np.linspace(0, B, n + 1).astype(int)

            def part(k: int) -> None:
                w = slice(edges[k], edges[k + 1])
                np.copyto(rgb[w], rgb_src[w])
                np.copyto(depth[w], depth_src[w])

            list(self._copy_pool.map(part, range(n)))
        return rgb, depth

    def render_device(self) -> None:
        """Refit the BVH and ray-cast into the render context's device buffers (no host copy, no sync)."""
        with self._wp.ScopedDevice(self.device.warp):
            self._mjw.refit_bvh(self.m, self.d, self.rc)
            self._mjw.render(self.m, self.d, self.rc)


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


def sample_loads(
    knife: KnifeParams,
    n: int,
    rng: np.random.Generator,
    phi_max_deg: float = PHI_MAX_DEG,
    beta_range_deg: tuple[float, float] = (-30.0, 45.0),
    moment_frac: float = 0.0,
) -> dict[str, np.ndarray]:
    """Random dead tip loads whose tip angles spread roughly uniformly over ``[0, phi_max_deg]``.

    The force tilts by ``β`` from ``+z_M`` toward ``−x_M`` (``β > 0``: the tip is pushed back, as when the
    inclined blade is pressed against a wall; ``β < 0``: pulled). Its size is ``α = u·α_max(β)`` with
    ``u ~ U(0, 1)`` and ``α_max`` from the elastica (tip angle ``phi_max_deg``). ``moment_frac`` adds a tip moment
    ``μ ~ U(−1, 1)·moment_frac·α`` (0 = pure force, like surface contact).

    Returns:
        ``force_n`` ``(n, 2)``, ``moment_nm`` ``(n,)`` and the columns ``alpha``, ``beta_deg``, ``mu``.
    """
    betas = tuple(np.linspace(beta_range_deg[0], beta_range_deg[1], 6).round(6))
    amax = _alpha_max_table(float(phi_max_deg), betas)
    beta = rng.uniform(beta_range_deg[0], beta_range_deg[1], n)
    alpha = rng.uniform(0.0, 1.0, n) * np.interp(beta, betas, amax)
    mu = rng.uniform(-1.0, 1.0, n) * moment_frac * alpha
    L, EI = knife.length_mm * 1e-3, knife.ei_nm2
    F = alpha * EI / L**2
    br = np.radians(beta)
    return {
        "force_n": np.stack([-F * np.sin(br), F * np.cos(br)], axis=1),
        "moment_nm": mu * EI / L,
        "alpha": alpha,
        "beta_deg": beta,
        "mu": mu,
    }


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


def sample_source_knives(
    n: int, rng: np.random.Generator, base_camera: CameraParams | None = None
) -> list[tuple[KnifeParams, CameraParams]]:
    """Varied knives (and their cameras) for pretraining.

    Lengths 60–140 mm, widths 0.4–0.75 L, thickness 0.3–1 mm, E 190–215 GPa, dot pitch 4–9 mm, dots 30–55 % of the
    pitch; each with the base camera pose scaled by ``max(L / 100 mm, b / 60 mm)`` so the blade (clamp edge to maximal
    deflection, full width) stays inside the base camera's crop.
    """
    base = base_camera or CameraParams()
    out = []
    for _ in range(n):
        L = float(rng.uniform(60.0, 140.0))
        pitch = float(rng.uniform(4.0, 9.0))
        k = KnifeParams(
            length_mm=round(L, 2),
            width_mm=round(float(rng.uniform(0.4, 0.75)) * L, 2),
            thickness_mm=round(float(rng.uniform(0.3, 1.0)), 3),
            youngs_gpa=round(float(rng.uniform(190.0, 215.0)), 1),
            n_segments=20,
            dot_pitch_mm=round(pitch, 2),
            dot_diameter_mm=round(float(rng.uniform(0.3, 0.55)) * pitch, 2),
        )
        s = max(L / 100.0, k.width_mm / 60.0)
        cam = dataclasses.replace(
            base,
            pos_mm=tuple(float(v) * s for v in base.pos_mm),
            look_at_mm=tuple(float(v) * s for v in base.look_at_mm),
        )
        k.validate()
        out.append((k, cam))
    return out


# Generation (chunked, multi-process) and its benchmark live in _simgen; re-exported here.
from ._simgen import generate, sim_throughput  # noqa: E402
