"""The labeller's error statistics (overall, per Δφ bin), its CSV and its plot, for :mod:`train.experiments.labels`."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from cfw_learn import atomic_write_bytes, atomic_write_text

BIAS_BAR_DEG = 1.0  # issue 34: Δφ bias of the labeller over the label range
MIN_BIN_FRAMES = 5  # a Δφ bin's bias is judged from this many frames on
LABELS = ("dx_mm", "dz_mm", "dphi_deg")
NAMES = {"dx_mm": "Δx", "dz_mm": "Δz", "dphi_deg": "Δφ"}
UNITS = {"dx_mm": "mm", "dz_mm": "mm", "dphi_deg": "°"}


def error_stats(err: np.ndarray) -> dict[str, Any]:
    """Per label: ``n`` (labelled), ``refused``, ``mean`` (the bias), ``mae``, ``p95`` and ``max`` of ``|err|``."""
    ok = np.all(np.isfinite(err), axis=1)
    e = err[ok]
    res: dict[str, Any] = {"n": int(ok.sum()), "refused": int((~ok).sum())}
    for j, k in enumerate(LABELS):
        a = np.abs(e[:, j])
        res[k] = {
            "mean": float(e[:, j].mean()) if len(e) else float("nan"),
            "mae": float(a.mean()) if len(e) else float("nan"),
            "p95": float(np.percentile(a, 95)) if len(e) else float("nan"),
            "max": float(a.max()) if len(e) else float("nan"),
        }
    return res


def binned_stats(truth_dphi: np.ndarray, err: np.ndarray, bin_deg: float) -> list[dict[str, Any]]:
    """:func:`error_stats` per bin ``[lo, lo + bin_deg)`` of the true Δφ (bins with frames only)."""
    out = []
    top = float(np.nanmax(truth_dphi)) if len(truth_dphi) else 0.0
    for lo in np.arange(0.0, top + bin_deg, bin_deg):
        m = (truth_dphi >= lo) & (truth_dphi < lo + bin_deg)
        if m.any():
            out.append({"lo_deg": float(lo), "hi_deg": float(lo + bin_deg), **error_stats(err[m])})
    return out


def _worst_bin_bias(bins: list[dict[str, Any]]) -> tuple[float, str]:
    judged = [b for b in bins if b["n"] >= MIN_BIN_FRAMES]
    if not judged:
        return float("nan"), "—"
    b = max(judged, key=lambda b: abs(b["dphi_deg"]["mean"]))
    return float(b["dphi_deg"]["mean"]), f"{b['lo_deg']:g}–{b['hi_deg']:g}°"


def _write_csv(path: Path, lab: dict[str, Any]) -> None:
    import csv

    cols = ["id", *(f"true_{k}" for k in LABELS), *(f"est_{k}" for k in LABELS), *(f"err_{k}" for k in LABELS)]
    extra = ("x0_mm", "tip_gap_mm", "excess_mm", "length_mm", "thickness_mm")
    cols += [*extra, *((f"err_zx_{k}" for k in LABELS) if "est_zx" in lab else ()), "refused"]
    err = lab["est"] - lab["truth"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for i, ident in enumerate(lab["ids"]):
        vals = [*lab["truth"][i], *lab["est"][i], *err[i], *(lab[k][i] for k in extra)]
        if "est_zx" in lab:
            vals += list(lab["est_zx"][i] - lab["truth"][i])
        w.writerow([ident, *(repr(float(v)) for v in vals), lab["reason"][i]])
    atomic_write_text(path, buf.getvalue())


def _plot(results: dict[str, dict[str, Any]], bin_deg: float, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 4.2), dpi=100)
    axes = [fig.add_subplot(1, 3, j + 1) for j in range(3)]
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:red", "tab:brown", "tab:grey"]
    for c, (profile, r) in zip(colours, results.items(), strict=False):
        truth, err = r["lab"]["truth"], r["lab"]["est"] - r["lab"]["truth"]
        centres = [0.5 * (b["lo_deg"] + b["hi_deg"]) for b in r["bins"]]
        for j, (ax, k) in enumerate(zip(axes, LABELS, strict=True)):
            ax.scatter(truth[:, 2], err[:, j], s=4, alpha=0.35, color=c)
            ax.plot(centres, [b[k]["mean"] for b in r["bins"]], "-o", ms=3, color=c, label=f"{profile}: bin mean")
            if "bins_zx" in r:
                ax.plot(
                    centres,
                    [b[k]["mean"] for b in r["bins_zx"]],
                    "--",
                    color=c,
                    lw=1.0,
                    label=f"{profile}: thesis cubic z(x), bin mean",
                )
    for ax, k in zip(axes, LABELS, strict=True):
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xlabel("true Δφ [°]")
        ax.set_ylabel(f"{NAMES[k]} error (labeller − truth) [{UNITS[k]}]")
        ax.grid(True, alpha=0.3)
    for s in (-BIAS_BAR_DEG, BIAS_BAR_DEG):
        axes[2].axhline(s, color="tab:red", ls=":", lw=1.0)
    axes[2].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"labels_from_depth vs simulator truth ({bin_deg:g}° bins; red: the ±{BIAS_BAR_DEG:g}° bias bar)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
