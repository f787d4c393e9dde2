"""§6.3.2: the point-cloud labeller on the dataset's depth images — its error against simulator truth.

Real recordings are labelled by :func:`knife_net.labels_from_depth` (vertical slice, knife start from the z
discontinuity, cubic fit), so a real-data MAE carries the labeller's own error. This experiment measures that error
where the truth is known: it renders seeded sets with :func:`knife_net.write_stream_dataset` (profile ``target``:
the target knife; ``train``: the training family of knives, 92–108 mm long, 0.4–0.6 mm thick; both under the
training scene with the camera mount jittered per frame), runs the labeller on every frame's depth PNG with only what
a recording has — depth, intrinsics, the frame's calibrated ``T_mount_cam`` (:func:`knife_net.frame_camera_pose`),
the knife's length and thickness — and compares with the simulator's tip in ``labels.csv``. Per label it reports
the mean error (the bias), MAE, p95, max and the frames refused, overall and in bins of the true Δφ; the same frames
also go through the thesis's literal cubic ``z(x)`` for comparison. The thesis's network MAE is context: the error a
label of this quality leaves room for.

Writes ``errors_<profile>.csv`` (one row per frame), ``label_error_vs_dphi.png`` and the rows below.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import Config, check

from . import Result, Row
from ._label_stats import (
    BIAS_BAR_DEG,
    LABELS,
    NAMES,
    UNITS,
    _plot,
    _worst_bin_bias,
    _write_csv,
    binned_stats,
    error_stats,
)

log = logging.getLogger(__name__)

THESIS_NET_MAE = {"dx_mm": 0.61, "dz_mm": 0.93, "dphi_deg": 1.88}  # §6.3.2: the network's test MAE
MIN_LABELLED = 0.99  # frames the labeller must label (the rest it refuses with a reason)
PROFILES = ("target", "train")


@dataclasses.dataclass
class CONFIG(Config):  # noqa: N801 - the registry's name for an experiment's config class
    """``cfw reproduce labels``.

    Attributes:
        quick: CI size: 16 states, one frame each, per profile.
        profiles: stream profiles to render (``target``, ``train``, or any of ``knife_net.STREAM_PROFILES``).
        n_states: deformation states per profile.
        frames_per_state: renders per state (scene and camera mount redrawn).
        seed: stream seed of the first profile (profile ``i`` uses ``seed + i``).
        bin_deg: width of the true-Δφ bins.
        thesis_cubic: also label every frame with the thesis's literal cubic ``z(x)``.
        keep_data: keep the rendered sets under ``out/data_<profile>`` (default: a temporary folder).
        batch: worlds per render batch (0: the writer's default).
    """

    quick: bool = False
    profiles: list[str] = dataclasses.field(default_factory=lambda: list(PROFILES))
    n_states: int = 400
    frames_per_state: int = 2
    seed: int = 3400
    bin_deg: float = 10.0
    thesis_cubic: bool = True
    keep_data: bool = False
    batch: int = 0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        from knife_net import STREAM_PROFILES

        check(bool(self.profiles), "CONFIG.profiles", self.profiles, "at least one profile")
        for p in self.profiles:
            check(p in STREAM_PROFILES, "CONFIG.profiles", self.profiles, f"profiles among {STREAM_PROFILES}")
        check(isinstance(self.n_states, int) and self.n_states >= 1, "CONFIG.n_states", self.n_states, "an int >= 1")
        check(
            isinstance(self.frames_per_state, int) and self.frames_per_state >= 1,
            "CONFIG.frames_per_state",
            self.frames_per_state,
            "an int >= 1",
        )
        check(isinstance(self.seed, int) and self.seed >= 0, "CONFIG.seed", self.seed, "an int >= 0")
        check(0 < self.bin_deg <= 60, "CONFIG.bin_deg", self.bin_deg, "in (0, 60] deg")
        check(isinstance(self.batch, int) and self.batch >= 0, "CONFIG.batch", self.batch, "an int >= 0")


def label_dataset(root: str | Path, thesis_cubic: bool = True) -> dict[str, Any]:
    """Label every frame of a stream dataset from its depth and compare with its ``labels.csv``.

    Returns per-frame arrays: ``ids``, ``truth`` ``(N, 3)``, ``est`` ``(N, 3)`` (NaN where refused), ``reason``
    (empty where labelled), ``x0_mm``, ``tip_gap_mm``, ``excess_mm``, ``length_mm``, ``thickness_mm``, and with
    ``thesis_cubic`` ``est_zx`` (the thesis's cubic ``z(x)``).
    """
    import knife_net as kn

    ds = kn.load_dataset(root)
    cam = kn.CameraParams.from_dict(ds.meta["camera"]["params"])
    K = np.asarray(ds.meta["camera"]["intrinsics"], float)
    scale = float(ds.meta["camera"].get("depth_scale_mm", 1.0))
    n = len(ds)
    out: dict[str, Any] = {"ids": list(ds.ids), "truth": ds.labels.copy(), "est": np.full((n, 3), np.nan)}
    out["reason"] = [""] * n
    for k in ("x0_mm", "tip_gap_mm", "excess_mm"):
        out[k] = np.full(n, np.nan)
    out["length_mm"], out["thickness_mm"] = ds.params["length_mm"].copy(), ds.params["thickness_mm"].copy()
    if thesis_cubic:
        out["est_zx"] = np.full((n, 3), np.nan)
    zx = kn.LabelParams(model="zx", order=3)
    for i in range(n):
        row = {k: v[i] for k, v in ds.params.items()}
        depth, T = ds.read_depth(i), kn.frame_camera_pose(cam, row)
        L, t = float(row["length_mm"]), float(row["thickness_mm"])
        try:
            fit = kn.labels_from_depth(depth, K, T, L, t, depth_scale_mm=scale)
        except ValueError as e:
            out["reason"][i] = str(e)
        else:
            out["est"][i] = fit.labels
            out["x0_mm"][i], out["tip_gap_mm"][i], out["excess_mm"][i] = fit.x0_mm, fit.tip_gap_mm, fit.excess_mm
        if thesis_cubic:
            try:
                out["est_zx"][i] = kn.labels_from_depth(depth, K, T, L, t, zx, depth_scale_mm=scale).labels
            except ValueError:
                pass
    return out


def run(cfg: CONFIG, ctx) -> Result:
    """Render, label, compare, plot."""
    import knife_net as kn

    n_states, fps = (min(cfg.n_states, 16), 1) if cfg.quick else (cfg.n_states, cfg.frames_per_state)
    tmp = None if cfg.keep_data else Path(tempfile.mkdtemp(prefix="cfw_labels_"))
    results: dict[str, dict[str, Any]] = {}
    try:
        for i, profile in enumerate(cfg.profiles):
            root = ctx.path(f"data_{profile}") if tmp is None else tmp / profile
            if root.exists():
                shutil.rmtree(root)
            log.info("labels: rendering %d × %d frames of %r", n_states, fps, profile)
            w = kn.write_stream_dataset(root, profile, n_states, fps, cfg.seed + i, "test", ctx.device, cfg.batch)
            lab = label_dataset(root, cfg.thesis_cubic)
            err = lab["est"] - lab["truth"]
            r: dict[str, Any] = {
                "lab": lab,
                "stats": error_stats(err),
                "bins": binned_stats(lab["truth"][:, 2], err, cfg.bin_deg),
            }
            r["dataset_hash"], r["seed"] = w["dataset_hash"], cfg.seed + i
            if cfg.thesis_cubic:
                ez = lab["est_zx"] - lab["truth"]
                r["stats_zx"], r["bins_zx"] = error_stats(ez), binned_stats(lab["truth"][:, 2], ez, cfg.bin_deg)
            _write_csv(ctx.path(f"errors_{profile}.csv"), lab)
            results[profile] = r
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    _plot(results, cfg.bin_deg, ctx.path("label_error_vs_dphi.png"))
    rows: list[Row] = []
    metrics: dict[str, Any] = {"frames_per_profile": n_states * fps, "bin_deg": cfg.bin_deg, "profiles": {}}
    for profile, r in results.items():
        st = r["stats"]
        total = st["n"] + st["refused"]
        worst, where = _worst_bin_bias(r["bins"])
        rows.append(
            Row(
                f"{profile}: frames labelled",
                f"{st['n']} / {total}",
                None,
                "",
                f"≥ {100 * MIN_LABELLED:g} %",
                st["n"] >= MIN_LABELLED * total,
            )
        )
        rows.append(
            Row(
                f"{profile}: Δφ bias, worst {cfg.bin_deg:g}° bin ({where})",
                worst,
                None,
                "°",
                f"abs ≤ {BIAS_BAR_DEG:g}",
                bool(abs(worst) <= BIAS_BAR_DEG),
            )
        )
        for k in LABELS:
            s = st[k]
            rows.append(
                Row(
                    f"{profile}: {NAMES[k]} bias / MAE / p95 / max",
                    f"{s['mean']:+.3f} / {s['mae']:.3f} / {s['p95']:.3f} / {s['max']:.3f}",
                    None,
                    UNITS[k],
                )
            )
            rows.append(
                Row(f"{profile}: {NAMES[k]} MAE (thesis: the network's)", s["mae"], THESIS_NET_MAE[k], UNITS[k])
            )
        if "stats_zx" in r:
            wz, wherez = _worst_bin_bias(r["bins_zx"])
            rows.append(
                Row(
                    f"{profile}: thesis cubic z(x): Δφ bias, worst bin ({wherez}) / MAE",
                    f"{wz:+.3f} / {r['stats_zx']['dphi_deg']['mae']:.3f}",
                    None,
                    "°",
                )
            )
        metrics["profiles"][profile] = {
            "seed": r["seed"],
            "dataset_hash": r["dataset_hash"],
            "stats": st,
            "bins": r["bins"],
            "worst_bin_dphi_bias_deg": worst,
            "stats_thesis_cubic": r.get("stats_zx"),
            "bins_thesis_cubic": r.get("bins_zx"),
            "refusals": sorted({m for m in r["lab"]["reason"] if m}),
        }
    notes = (
        "Errors are labeller − simulator truth on the datasets' 128 × 84 uint16 depth (1 mm quanta, ≈ 1.1 mm pixels), "
        "each frame with its own jittered camera mount pose as the calibration. The labeller's default is the cubic "
        "tangent angle in arc length with a moment-free tip, fitted along the pixel rays with the ±½ mm quanta as "
        "tolerance; the thesis cubic z(x) rows run the same slice and start on the same frames. What limits it: the "
        "clamp edge is located to ±½ pixel (Δz error ≈ that × sin Δφ), blade stretches that face the camera share one "
        "depth value (largest errors at Δφ ≈ 30–40°, the camera's tilt), and the cubic's own model error (≤ 0.2°) at "
        "the largest deflections. A tip moment (not in these profiles) would bias Δφ by ≈ −8° per unit μ = M L/EI."
    )
    return Result(metrics, rows, ["label_error_vs_dphi.png", *(f"errors_{p}.csv" for p in results)], notes)
