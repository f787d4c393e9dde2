"""Pieces shared by the programming-by-demonstration experiments (Tables 4.2–4.5, boxes, localization, Table 5.1)."""

from __future__ import annotations

import dataclasses
import math

from cfw_learn import Config, check
from cfw_learn.pbd import MocapNoise

from . import Row

METHODS: dict[str, tuple[str, str]] = {
    "multistart": ("multistart", "torch"),
    "open3d": ("open3d", "open3d"),
    "auto": ("auto", "auto"),
}
"""Registration path name → ``(global_method, refine)`` of :func:`cfw_learn.pbd.register`."""

STATS_HEAD = "| | mean | std | RMS | min | max |\n|---|---|---|---|---|---|"
SLIP_M = 1e-4
"""σ of the tip's wander in its dimple during a noisy pivot recording (m)."""


def stats_row(name: str, st: dict, fmt: str = ".4g") -> str:
    """One markdown row of :func:`cfw_learn.pbd.error_stats` values."""
    return f"| {name} | " + " | ".join(f"{st[k]:{fmt}}" for k in ("mean", "std", "rms", "min", "max")) + " |"


def at_most(quantity: str, ours: float, limit: float, thesis: float | None = None, unit: str = "") -> Row:
    """A comparison row whose bar is ``ours <= limit``."""
    return Row(quantity, float(ours), thesis, unit, f"≤ {limit:g}", bool(ours <= limit))


def check_methods(methods) -> None:
    """``methods`` must be a non-empty subset of :data:`METHODS`."""
    check(
        len(methods) >= 1 and all(m in METHODS for m in methods), "methods", methods, f"a subset of {sorted(METHODS)}"
    )


@dataclasses.dataclass
class PenConfigBase(Config):
    """Settings shared by the virtual-pen experiments (Tables 4.2–4.5).

    Attributes:
        quick: Small recordings (the CI profile).
        seed: Simulation seed.
        mount_error_deg: Rotation error of the marker mount (Table 4.3: 30°).
        noise_pos_mm: Mocap position noise σ (mm) of the noisy runs.
        noise_rot_deg: Mocap rotation noise σ per axis (deg) of the noisy runs.
        n_pivot: Pivot samples.
        pivot_cone_deg: Pivot tilt range (± deg about x and y).
    """

    quick: bool = False
    seed: int = 0
    mount_error_deg: float = 30.0
    noise_pos_mm: float = 0.15
    noise_rot_deg: float = 0.25
    n_pivot: int = 200
    pivot_cone_deg: float = 30.0

    def validate(self) -> None:
        """Check ranges."""
        super().validate()
        check(0 <= self.mount_error_deg <= 90, "mount_error_deg", self.mount_error_deg, "in [0, 90] deg")
        for name in ("noise_pos_mm", "noise_rot_deg"):
            v = getattr(self, name)
            check(math.isfinite(v) and v >= 0, name, v, ">= 0")
        check(self.n_pivot >= 10, "n_pivot", self.n_pivot, "an integer >= 10")
        check(0 < self.pivot_cone_deg <= 80, "pivot_cone_deg", self.pivot_cone_deg, "in (0, 80] deg")

    def noise(self, outlier_fraction: float = 0.0) -> MocapNoise:
        """The mocap noise of the noisy runs."""
        return MocapNoise(self.noise_pos_mm * 1e-3, self.noise_rot_deg, outlier_fraction)

    @property
    def pivots(self) -> int:
        """Pivot samples of this profile."""
        return 40 if self.quick else self.n_pivot

    @property
    def cone(self) -> tuple[float, float]:
        """The pivot tilt ranges about x and y (deg)."""
        return (self.pivot_cone_deg, self.pivot_cone_deg)
