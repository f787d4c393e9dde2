"""§3.3 with the 4 ms cycle and the joint servos: which thesis claims hold, and what sets K_e,max in the cell.

The thesis's stability analysis (Fig 3.9–3.11, :func:`controllers.kf_max`) is continuous. This experiment runs
the same scenarios (:func:`controllers.thesis_contact_cases`, 2 and 4 springs) through
:class:`controllers.SampledLoop`:

1. ``K_f,max`` of the 3-mass loop continuous, sampled at 4 ms (force held, no delay), and with one cycle of
   delay; and of the adjusted loop the KR10 runs (the impedance computed every cycle, its position command
   interpolated over the next one, lag-free, thesis-like (``t_1%`` 120 ms, 5 %) and Table 6.2 A3 servos).
   For each it marks the Fig 3.11 orderings — "stiffer than the environment → wider stable gain range" and
   "slower → wider" — as holding or reversed.
2. ``K_e,max``, the stiffest stable environment, for the contact demo's former gain set (5 kg, 400 N·s/m,
   ``k_p`` 1, substitution, RK4; :data:`DEMO_GAINS`) on the demo's plant (a rigid spring read at the command,
   no delay) and in the cell (sensor 1e7 N/m on a 2 kg plate, command interpolated over the next cycle,
   90 Hz low-pass): lag-free
   (``≈ 2 b / T``), with the thesis-like servo, the Table 6.2 loops and the envs' default PT2.
3. A map of ``K_e,max`` over servo bandwidth × cycle time (``map.png``), and z-plane root loci.

The thesis gives no numbers for these (Table 3.1 lists symbols only); its claims are the rows' ``thesis``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

import controllers as ctl
from cfw_learn import Config, check

from . import Result, Row

CLAIM_STIFFER = "stiffer robot → larger K_f,max (Fig 3.11a)"
CLAIM_SLOWER = "slower robot → larger K_f,max (Fig 3.11b)"
ISSUE_RATIO = 11.0  # "≈ 11× lower with thesis-like servos": the finding of issue 37 this experiment documents


@dataclasses.dataclass
class CONFIG(Config):  # noqa: N801 - the registry's name for an experiment's config class
    """``cfw reproduce fig3.11-sampled``.

    Attributes:
        quick: Small map (3 × 2) and the 2-spring cases only.
        cycle: Control cycle (s).
        n_springs: Environment-simulator spring counts (Fig 3.13).
        map_omega: ``[lo, hi]`` servo bandwidth ω of the map (rad/s, PT2 with 5 % overshoot).
        map_cycle: ``[lo, hi]`` cycle times of the map (s).
        map_points: ``(n_omega, n_cycle)`` of the map.
    """

    quick: bool = False
    cycle: float = 0.004
    n_springs: tuple[int, ...] = (2, 4)
    map_omega: tuple[float, float] = (15.0, 1500.0)
    map_cycle: tuple[float, float] = (0.001, 0.016)
    map_points: tuple[int, int] = (16, 9)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        check(self.cycle > 0, "cycle", self.cycle, "> 0 s")
        check(all(int(n) >= 1 for n in self.n_springs), "n_springs", self.n_springs, "spring counts >= 1")
        for f in ("map_omega", "map_cycle"):
            v = getattr(self, f)
            check(len(v) == 2 and 0 < v[0] < v[1], f, v, "[lo, hi] with 0 < lo < hi")
        check(len(self.map_points) == 2 and min(self.map_points) >= 2, "map_points", self.map_points, "two counts >= 2")


def _servos() -> dict[str, ctl.ServoModel]:
    return {
        "lag-free": ctl.ServoModel.ideal(),
        "envs PT2 20 Hz": ctl.ServoModel.pt2(2 * math.pi * 20, 0.9, "envs PT2 20 Hz"),
        "thesis-like PT2": ctl.ServoModel.from_spec(0.120, 0.05),
        "Table 6.2 A2": ctl.ServoModel.table_6_2("A2"),
        "Table 6.2 A3": ctl.ServoModel.table_6_2("A3"),
        "Table 6.2 A5": ctl.ServoModel.table_6_2("A5"),
        "Table 6.2 A3, table PD": ctl.ServoModel.table_6_2("A3", gains="table"),
    }


DEMO_GAINS = {"mass": 5.0, "damping": 400.0, "stiffness": 1000.0, "kp": 1.0}
"""The contact demo's normal axis before issue 37 (one set for 1e3–1e5 N/m, stable there only lag-free)."""


def _demo_params() -> ctl.ContactParams:
    g = DEMO_GAINS
    return ctl.ContactParams(m_r=g["mass"], K_r=g["stiffness"], b_r=g["damping"], m_s=0.25, K_s=1e7,
                             b_s=2 * 0.05 * math.sqrt(1e7 * 0.25), m_e=2.0, K_e=1e4, b_e=28.3)  # fmt: skip


def _kf_settings(T: float) -> dict[str, ctl.SampledLoop | None]:
    adj: dict[str, Any] = dict(cycle=T, delay=1, hold="linear")
    return {
        "continuous (thesis)": None,
        "3-mass, sampled (ZOH)": ctl.SampledLoop(structure="three_mass", cycle=T, delay=0, hold="zoh"),
        "3-mass, sampled + 1 cycle": ctl.SampledLoop(structure="three_mass", cycle=T, delay=1, hold="zoh"),
        "adjusted, RSI, lag-free": ctl.SampledLoop(**adj),
        "adjusted, RSI, thesis-like servo": ctl.SampledLoop(servo=ctl.ServoModel.from_spec(0.12), **adj),
        "adjusted, RSI, Table 6.2 A3": ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A3"), **adj),
    }


def _ordering(k: dict[str, float], wide: str, narrow: str) -> str:
    """``holds``/``reversed`` for ``k[wide] > k[matched] > k[narrow]``.

    ``n/a`` when a case is unstable at every gain (``K_f,max = 0``: no range to compare).
    """
    trio = (k[wide], k["matched"], k[narrow])
    if min(trio) <= 0:
        return (
            "n/a: " + ", ".join(n for n, v in zip((wide, "matched", narrow), trio, strict=True) if v <= 0) + " unstable"
        )
    return "holds" if trio[0] > trio[1] > trio[2] else "reversed"


def run(cfg: CONFIG, ctx) -> Result:
    """Run the three parts; returns the claims table and the K_e,max rows."""
    T = cfg.cycle
    springs = cfg.n_springs[:1] if cfg.quick else cfg.n_springs
    rows: list[Row] = []
    kf: dict = {}
    for ns in springs:
        cases = ctl.thesis_contact_cases(int(ns))
        names = list(cases)
        p = ctl.ContactParams.stack(list(cases.values()))
        for label, loop in _kf_settings(T).items():
            k = dict(zip(names, np.asarray(ctl.kf_max(p, loop).K_max).tolist(), strict=True))
            stiff, slow = _ordering(k, "stiffer", "softer"), _ordering(k, "slower", "faster")
            kf[f"{ns} springs / {label}"] = {**k, "stiffer_wider": stiff, "slower_wider": slow}
            for claim, verdict in ((CLAIM_STIFFER, stiff), (CLAIM_SLOWER, slow)):
                rows.append(Row(f"{ns} springs, {label}: {claim}", verdict, "holds"))
        cont = kf[f"{ns} springs / continuous (thesis)"]["matched"]
        zoh = kf[f"{ns} springs / 3-mass, sampled (ZOH)"]["matched"]
        rows.append(Row(f"{ns} springs, matched: continuous / sampled K_f,max", cont / zoh, None, "×"))

    # Part 2: K_e,max of the contact demo's gain set.
    base = _demo_params()
    demo = ctl.SampledLoop(cycle=T, delay=0, hold="zoh", contact="spring", integrator="rk4", force_substitution=True)
    cell = ctl.SampledLoop(cycle=T, delay=1, hold="linear", integrator="rk4", force_substitution=True,
                           lowpass_cutoff=90.0)  # fmt: skip
    ke: dict = {"demo": {}, "cell": {}, "cell_semi_implicit_euler": {}}
    plants = {"demo": demo, "cell": cell, "cell_semi_implicit_euler": cell.replace(integrator="semi_implicit_euler")}
    for name, servo in _servos().items():
        for plant, loop in plants.items():
            ke[plant][name] = float(ctl.ke_max(base, loop.replace(servo=servo), DEMO_GAINS["kp"], env_zeta=0.1))
    b = float(base.b_r)
    lag_free, thesis = ke["demo"]["lag-free"], ke["demo"]["thesis-like PT2"]
    rows += [
        Row("contact demo, lag-free: K_e,max / (2 b / T)", lag_free / (2 * b / T), None, "", "≈ 1"),
        Row("contact demo, lag-free / thesis-like servo K_e,max", lag_free / thesis, None, "×",
            f"≈ {ISSUE_RATIO:g} (±50 %): the servo lag, not the cycle, sets K_e,max",
            abs(lag_free / thesis / ISSUE_RATIO - 1) < 0.5),
        Row("contact demo, thesis-like servo: K_e,max", thesis, None, "N/m"),
        Row("cell (interpolated, 2 kg plate, 90 Hz): lag-free / thesis-like", ke["cell"]["lag-free"]
            / ke["cell"]["thesis-like PT2"], None, "×"),
    ]  # fmt: skip
    for name in ("Table 6.2 A3", "envs PT2 20 Hz"):
        rows.append(Row(f"contact demo, {name}: K_e,max", ke["demo"][name], None, "N/m"))

    # Part 3: the map and the z-plane root loci.
    (nw, nc) = (3, 2) if cfg.quick else cfg.map_points
    omegas = np.geomspace(*cfg.map_omega, nw)
    cycles = np.geomspace(*cfg.map_cycle, nc)
    zeta = ctl.ServoModel.from_spec(0.12).zeta
    grid = {"demo": np.zeros((nc, nw)), "cell": np.zeros((nc, nw))}
    for i, Tc in enumerate(cycles):
        servo = ctl.ServoModel.pt2(omegas, zeta)
        for plant, loop in (("demo", demo), ("cell", cell)):
            sub = max(1, round(Tc / 0.001))
            lp = loop.replace(cycle=float(Tc), servo=servo, substeps=sub if plant == "cell" else 1)
            grid[plant][i] = ctl.ke_max(base, lp, 1.0, env_zeta=0.1)
    files = [_plot_map(ctx.path("ke_max_map.png"), omegas, cycles, grid, b, thesis_w=float(ctl.ServoModel.from_spec(
        0.12).omega))]  # fmt: skip
    p2 = ctl.ContactParams.stack([ctl.thesis_contact_cases(2)[n] for n in ("softer", "matched", "stiffer")])
    loc = ctl.root_locus(p2, n=120, loop=_kf_settings(T)["3-mass, sampled (ZOH)"])
    files.append(ctl.plot_root_locus(loc, ["softer", "matched", "stiffer"], ctx.path("root_locus_sampled.png"),
                                     f"3-mass loop sampled at {1e3 * T:g} ms (z-plane)", zoom=150.0).name)  # fmt: skip
    metrics = {"kf_max": kf, "ke_max": ke, "map": {"omega": omegas.tolist(), "cycle": cycles.tolist(),
               "zeta": float(zeta), **{k: v.tolist() for k, v in grid.items()}}}  # fmt: skip
    notes = ("The thesis's orderings hold in its continuous model; sampled with a held force and no delay the "
             "stiffness ordering reverses, one cycle of delay restores it. In the adjusted loop the KR10 runs (the "
             "impedance computed every cycle, its command interpolated, the servos) with the thesis's light "
             "impedances, the matched and softer robots are unstable at every gain behind the servos: only the "
             "stiffer and slower ones keep a stable range. K_e,max of the demo gains falls from ≈ 2b/T lag-free to "
             "the servo-limited value.")  # fmt: skip
    return Result(metrics, rows, files, notes)


def _plot_map(path, omegas, cycles, grid, b, thesis_w: float) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.8), dpi=110)
    for k, (plant, title) in enumerate(
        (
            ("demo", "contact demo plant (rigid spring, no delay)"),
            ("cell", "cell (sensor + plate, interpolated, 90 Hz)"),
        )
    ):
        ax = fig.add_subplot(1, 2, k + 1)
        z = np.log10(np.where(grid[plant] > 0, grid[plant], np.nan))
        im = ax.pcolormesh(omegas, cycles * 1e3, z, shading="auto")
        cs = ax.contour(omegas, cycles * 1e3, z, colors="w", linewidths=0.6)
        ax.clabel(cs, fmt="%.1f", fontsize=7)
        ax.axvline(thesis_w, color="r", ls="--", lw=1, label="thesis-like servo (t1% 120 ms)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("servo bandwidth ω [rad/s] (PT2, 5 % overshoot)")
        ax.set_ylabel("cycle T [ms]")
        ax.set_title(f"log10 K_e,max [N/m]: {title}", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
        fig.colorbar(im, ax=ax)
    fig.suptitle(f"K_e,max of the contact-demo gains (b = {b:g} N·s/m, k_p = 1); lag-free limit ≈ 2b/T", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path.name
