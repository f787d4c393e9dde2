"""Stream profiles: the ranges a :class:`knife_net.KnifeStream` draws — knife family, scene, sensor, loads.

Ranges are ``(lo, hi)`` uniform draws or ``(lo, a, b, hi)``: uniform over ``[lo, a] ∪ [b, hi]`` — the shells that the
out-of-distribution profiles use, so they never overlap the training ranges (:func:`stream_profile`).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from cfw_learn import Config, check

from ._sim import PHI_MAX_DEG, KnifeParams

__all__ = [
    "KnifeFamily",
    "OOD_FAMILIES",
    "STREAM_PROFILES",
    "SceneParams",
    "SensorParams",
    "StreamProfile",
    "stream_profile",
]

Range = tuple[float, ...]


def _check_range(name: str, r: Range, lo_bound: float = -math.inf) -> None:
    ok = len(r) in (2, 4) and all(isinstance(v, int | float) and math.isfinite(v) for v in r)
    ok = ok and all(a <= b for a, b in zip(r[:-1], r[1:], strict=False)) and r[0] >= lo_bound
    check(ok, name, r, f"(lo, hi) or (lo, a, b, hi) ascending, finite, >= {lo_bound}")


def _range_hi(r: Range) -> float:
    return float(r[-1])


def _draw(r: Range, shape: tuple[int, ...], gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """Uniform draws on ``[lo, hi]``, or on ``[lo, a] ∪ [b, hi]`` (by length) for a 4-tuple."""
    u = torch.rand(shape, generator=gen, device=gen.device, dtype=dtype)
    if len(r) == 2:
        return r[0] + (r[1] - r[0]) * u
    lo, a, b, hi = (float(v) for v in r)
    w1, w2 = a - lo, hi - b
    t = u * (w1 + w2)
    return torch.where(t < w1, lo + t, b + (t - w1))


@dataclasses.dataclass
class KnifeFamily(Config):
    """Ranges of the blade geometry (mm, GPa); a degenerate range ``(v, v)`` fixes a value.

    The default is the target knife's family: the nominal 100 × 60 × 0.5 mm blade with a 6 mm / 2.5 mm dot grid,
    ±8 % in length and width, ±20 % in thickness, ±1 mm in pitch.
    """

    length_mm: Range = (92.0, 108.0)
    width_mm: Range = (55.0, 65.0)
    thickness_mm: Range = (0.4, 0.6)
    youngs_gpa: Range = (190.0, 210.0)
    dot_pitch_mm: Range = (5.0, 7.0)
    dot_frac: Range = (0.35, 0.5)  # dot diameter / pitch
    n_segments: int = 20

    @classmethod
    def single(cls, knife: KnifeParams) -> KnifeFamily:
        """The family of exactly one knife."""
        return cls(
            length_mm=(knife.length_mm,) * 2,
            width_mm=(knife.width_mm,) * 2,
            thickness_mm=(knife.thickness_mm,) * 2,
            youngs_gpa=(knife.youngs_gpa,) * 2,
            dot_pitch_mm=(knife.dot_pitch_mm,) * 2,
            dot_frac=(knife.dot_diameter_mm / knife.dot_pitch_mm,) * 2,
            n_segments=knife.n_segments,
        )

    def nominal(self) -> KnifeParams:
        """The knife at the middle of every range (the template's geometry)."""
        mid = lambda r: 0.5 * (float(r[0]) + float(r[-1]))  # noqa: E731
        p = mid(self.dot_pitch_mm)
        return KnifeParams(
            length_mm=mid(self.length_mm),
            width_mm=mid(self.width_mm),
            thickness_mm=mid(self.thickness_mm),
            youngs_gpa=mid(self.youngs_gpa),
            n_segments=self.n_segments,
            dot_pitch_mm=p,
            dot_diameter_mm=mid(self.dot_frac) * p,
        )

    def validate(self) -> None:
        super().validate()
        for name in ("length_mm", "width_mm", "thickness_mm", "youngs_gpa", "dot_pitch_mm"):
            _check_range(f"KnifeFamily.{name}", getattr(self, name), 1e-6)
        _check_range("KnifeFamily.dot_frac", self.dot_frac, 0.05)
        check(_range_hi(self.dot_frac) <= 0.8, "KnifeFamily.dot_frac", self.dot_frac, "diameters <= 0.8 pitch")
        check(
            isinstance(self.n_segments, int) and 2 <= self.n_segments <= 200,
            "KnifeFamily.n_segments",
            self.n_segments,
            "an int in [2, 200]",
        )
        check(
            _range_hi(self.thickness_mm) < 0.2 * self.width_mm[0],
            "KnifeFamily.thickness_mm",
            self.thickness_mm,
            "thin against the width",
        )


@dataclasses.dataclass
class SceneParams(Config):
    """Per-frame scene randomization: colours, smudges, lighting, background, clutter, camera mount pose.

    Colour ranges are grey levels in ``[0, 1]``; ``tint`` is a per-channel colour jitter amplitude. The camera's
    mounting tolerance is ``cam_pos_mm`` per axis and ``cam_rot_deg`` about a random axis (the pose of the camera
    on the tool mount is known only to that tolerance).
    """

    blade_grey: Range = (0.55, 0.85)
    tint: Range = (0.0, 0.12)
    dot_contrast: Range = (0.65, 0.95)
    dot_scale: Range = (0.85, 1.15)
    smudge_frac: Range = (0.0, 0.15)
    clamp_grey: Range = (0.05, 0.35)
    background_grey: Range = (0.15, 0.85)
    background_dist_mm: Range = (70.0, 95.0)  # background plane below the blade's mid-surface
    texture_prob: float = 0.5
    texture_scale: Range = (2.0, 12.0)  # texture repeats per 100 mm
    clutter: Range = (0.0, 3.0)  # boxes on the background (count, rounded down)
    clutter_size_mm: Range = (4.0, 20.0)
    light_diffuse: Range = (0.45, 0.85)
    light_ambient: Range = (0.09, 0.35)
    light_offset_mm: Range = (0.0, 80.0)  # light position jitter (|each axis|)
    light_elevation_deg: Range = (38.0, 90.0)
    cam_pos_mm: Range = (0.0, 1.5)  # |per-axis| mount position error
    cam_rot_deg: Range = (0.0, 0.75)  # mount rotation error about a random axis

    def validate(self) -> None:
        super().validate()
        for f in dataclasses.fields(self):
            if f.name != "texture_prob":
                _check_range(f"SceneParams.{f.name}", getattr(self, f.name), 0.0)
        for name in ("blade_grey", "dot_contrast", "smudge_frac", "clamp_grey", "background_grey"):
            check(_range_hi(getattr(self, name)) <= 1.0, f"SceneParams.{name}", getattr(self, name), "values <= 1")
        check(0.0 <= self.texture_prob <= 1.0, "SceneParams.texture_prob", self.texture_prob, "a probability")
        check(self.background_dist_mm[0] >= 20.0, "SceneParams.background_dist_mm", self.background_dist_mm, ">= 20")


@dataclasses.dataclass
class SensorParams(Config):
    """The camera model applied to the rendered frame on the device (8-bit levels, pixels).

    Order: defocus (Gaussian, sigma px) → motion blur (a box of ``length`` px along a random direction) → exposure
    ``255 (gain u + offset/255)^gamma`` → additive Gaussian noise (sigma, levels) → round and clip to uint8.
    """

    defocus_px: Range = (0.0, 1.1)
    motion_px: Range = (0.0, 2.0)
    gain: Range = (0.8, 1.2)
    offset: Range = (-12.0, 12.0)
    gamma: Range = (0.85, 1.15)
    noise: Range = (0.0, 4.0)

    def validate(self) -> None:
        super().validate()
        for f in dataclasses.fields(self):
            lo = -255.0 if f.name == "offset" else 0.0
            _check_range(f"SensorParams.{f.name}", getattr(self, f.name), lo)
        check(self.gain[0] > 0 and self.gamma[0] > 0, "SensorParams.gain/gamma", (self.gain, self.gamma), "> 0")
        check(_range_hi(self.defocus_px) <= 4.0, "SensorParams.defocus_px", self.defocus_px, "sigmas <= 4 px")
        check(_range_hi(self.motion_px) <= 12.0, "SensorParams.motion_px", self.motion_px, "lengths <= 12 px")


@dataclasses.dataclass
class StreamProfile(Config):
    """Everything a stream draws: knife family, scene, sensor and loads.

    Attributes:
        family: blade geometry ranges.
        scene: scene randomization.
        sensor: camera model.
        phi_max_deg: tip angle the largest loads reach: the load size is uniform up to the elastica's ``α`` at
            this tip angle for the force tilt.
        beta_deg: force tilt range from ``+z_M`` toward ``−x_M``.
        moment_frac: tip-moment share of the loads.
    """

    family: KnifeFamily = dataclasses.field(default_factory=KnifeFamily)
    scene: SceneParams = dataclasses.field(default_factory=SceneParams)
    sensor: SensorParams = dataclasses.field(default_factory=SensorParams)
    phi_max_deg: float = PHI_MAX_DEG
    beta_deg: tuple[float, float] = (-30.0, 45.0)
    moment_frac: float = 0.0

    def validate(self) -> None:
        super().validate()
        check(10.0 <= self.phi_max_deg <= 80.0, "StreamProfile.phi_max_deg", self.phi_max_deg, "in [10, 80] deg")
        check(-60 <= self.beta_deg[0] <= self.beta_deg[1] <= 60, "StreamProfile.beta_deg", self.beta_deg, "in ±60")
        check(0 <= self.moment_frac <= 1, "StreamProfile.moment_frac", self.moment_frac, "in [0, 1]")


OOD_FAMILIES = ("camera", "geometry", "background", "photometric")
"""The factor families of the out-of-distribution profiles ``ood_<family>``."""

STREAM_PROFILES = ("train", "target", "none", *(f"ood_{f}" for f in OOD_FAMILIES))


def stream_profile(name: str, knife: KnifeParams | None = None) -> StreamProfile:
    """A named profile; ``knife`` replaces the target knife (:class:`KnifeParams` defaults) where one is used.

    * ``train`` — the training distribution: the knife family, every scene and sensor range.
    * ``target`` — the target knife (:class:`KnifeParams` defaults) under the training scene and sensor: the
      in-distribution test set.
    * ``ood_camera`` — the target knife with a camera mount error of 1.5–2.5 mm per axis and 0.75–1.25°
      (training: ≤ 1.5 mm, ≤ 0.75°).
    * ``ood_geometry`` — knives outside the family: length 86–92 or 108–114 mm, width 50–55 or 65–70 mm,
      thickness 0.3–0.4 or 0.6–0.7 mm, pitch 4.3–5 or 7–7.7 mm, dots 30–35 % or 50–55 % of the pitch.
    * ``ood_background`` — the target knife over a background 55–70 or 95–110 mm away, always textured at
      0.5–2 or 12–20 repeats per 100 mm, with 3–5 clutter boxes of 20–30 mm.
    * ``ood_photometric`` — the target knife under unseen light (diffuse 0.9–1.1, ambient 0.02–0.08, elevation
      15–35°, tint 0.12–0.2), 15–25 % of the dots under plaster, stronger defocus (1.1–1.8 px), motion blur
      (2–3.5 px) and noise (4–7 levels), exposure gain 0.65–0.8 or 1.2–1.35.
    * ``none`` — the target knife, fixed mid-range scene, no sensor effects (for tests and references).
    """
    target = KnifeFamily.single(knife or KnifeParams())
    if name == "train":
        return StreamProfile()
    if name == "target":
        return StreamProfile(family=target)
    if name == "ood_camera":
        return StreamProfile(family=target, scene=SceneParams(cam_pos_mm=(1.5, 2.5), cam_rot_deg=(0.75, 1.25)))
    if name == "ood_geometry":
        return StreamProfile(
            family=KnifeFamily(
                length_mm=(86.0, 92.0, 108.0, 114.0),
                width_mm=(50.0, 55.0, 65.0, 70.0),
                thickness_mm=(0.3, 0.4, 0.6, 0.7),
                dot_pitch_mm=(4.3, 5.0, 7.0, 7.7),
                dot_frac=(0.3, 0.35, 0.5, 0.55),
            )
        )
    if name == "ood_background":
        return StreamProfile(
            family=target,
            scene=SceneParams(
                background_dist_mm=(55.0, 70.0, 95.0, 110.0),
                texture_prob=1.0,
                texture_scale=(0.5, 2.0, 12.0, 20.0),
                clutter=(3.0, 5.99),
                clutter_size_mm=(20.0, 30.0),
            ),
        )
    if name == "ood_photometric":
        return StreamProfile(
            family=target,
            scene=SceneParams(
                light_diffuse=(0.9, 1.1),
                light_ambient=(0.02, 0.08),
                light_elevation_deg=(15.0, 35.0),
                tint=(0.12, 0.2),
                smudge_frac=(0.15, 0.25),
            ),
            sensor=SensorParams(
                defocus_px=(1.1, 1.8), motion_px=(2.0, 3.5), noise=(4.0, 7.0), gain=(0.65, 0.8, 1.2, 1.35)
            ),
        )
    if name == "none":
        z = lambda v: (v, v)  # noqa: E731
        return StreamProfile(
            family=target,
            scene=SceneParams(
                blade_grey=z(0.7),
                tint=z(0.0),
                dot_contrast=z(0.9),
                dot_scale=z(1.0),
                smudge_frac=z(0.0),
                clamp_grey=z(0.15),
                background_grey=z(0.45),
                background_dist_mm=z(80.0),
                texture_prob=0.0,
                clutter=z(0.0),
                light_diffuse=z(0.6),
                light_ambient=z(0.25),
                light_offset_mm=z(0.0),
                light_elevation_deg=z(70.0),
                cam_pos_mm=z(0.0),
                cam_rot_deg=z(0.0),
            ),
            sensor=SensorParams(
                defocus_px=z(0.0), motion_px=z(0.0), gain=z(1.0), offset=z(0.0), gamma=z(1.0), noise=z(0.0)
            ),
        )
    raise ValueError(f"stream profile {name!r}: expected one of {STREAM_PROFILES}")
