"""Eq 6.18: the knife-inclination PI by pole placement on the identified loop, vs the thesis's 7 % / 455 ms.

The thesis identifies the open loop of the knife inclination as ``G_Δα(s) = 1.63 / (0.0043 s² + 0.1036 s + 1)``
and reports that a PI "designed using standard pole placement" gives "7 % overshoot and 455 ms settling
time". :func:`controllers.design_inclination_pi` places the closed-loop pair so that the actual third-order
loop meets both, into a 2 % settling band (the thesis names none: the textbook band, MATLAB ``stepinfo``'s
default), then runs the same gains as the 100 Hz discrete PI of the outer loop (backward-Euler integral, ZOH
plant). Writes ``step_response.png`` (both step responses, the band, the thesis's numbers).
"""

from __future__ import annotations

import dataclasses
import io

import controllers
from cfw_learn import Config, atomic_write_bytes, check, check_positive

from . import Result, Row

THESIS_OVERSHOOT_PCT = 7.0
THESIS_SETTLING_MS = 455.0
THESIS_PLANT = (1.63, 0.0043, 0.1036)  # Eq 6.18: gain, a2 [s²], a1 [s]
OVERSHOOT_TOL_PCT = 0.5
SETTLING_TOL_MS = 10.0
DISCRETE_MAX_OVERSHOOT_PCT = 10.0
DISCRETE_MAX_SETTLING_S = 0.55


@dataclasses.dataclass
class CONFIG(Config):  # noqa: N801 - the registry's name for an experiment's config class
    """``cfw reproduce eq6.18``.

    Attributes:
        quick: Skip the loop-delay sweep (the design and its 100 Hz check run in both profiles).
        gain: Plant DC gain (Eq 6.18: 1.63).
        a2: Plant ``s²`` coefficient [s²] (0.0043).
        a1: Plant ``s`` coefficient [s] (0.1036).
        overshoot_pct: Target overshoot [%] (thesis: 7).
        settling_ms: Target settling time [ms] (thesis: 455).
        band_pct: Settling band [%] (the thesis names none; 2 %).
        rate_hz: Outer-loop rate of the discrete PI [Hz] (thesis: 100).
        delays: Extra loop delays [ticks] of the sweep (full profile).
    """

    quick: bool = False
    gain: float = THESIS_PLANT[0]
    a2: float = THESIS_PLANT[1]
    a1: float = THESIS_PLANT[2]
    overshoot_pct: float = THESIS_OVERSHOOT_PCT
    settling_ms: float = THESIS_SETTLING_MS
    band_pct: float = 2.0
    rate_hz: float = 100.0
    delays: list[int] = dataclasses.field(default_factory=lambda: [1, 2])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field."""
        super().validate()
        for f in ("a2", "a1", "settling_ms", "rate_hz"):
            check_positive(f"CONFIG.{f}", getattr(self, f))
        check(self.gain != 0, "CONFIG.gain", self.gain, "a nonzero plant gain")
        check(0 < self.overshoot_pct < 100, "CONFIG.overshoot_pct", self.overshoot_pct, "0 < overshoot_pct < 100")
        check(0 < self.band_pct < 100, "CONFIG.band_pct", self.band_pct, "0 < band_pct < 100")
        for d in self.delays:
            check(isinstance(d, int) and 0 <= d <= 50, "CONFIG.delays", self.delays, "integers 0..50 [ticks]")


def _plot(plant, d, T: float, band: float, path) -> None:
    from matplotlib.figure import Figure

    horizon = 3.0 * d.settling_time
    t, y = controllers.pi_step_response(plant, d.kp, d.ki, horizon)
    td, yd = controllers.pi_step_response(plant, d.kp, d.ki, horizon, T=T)
    fig = Figure(figsize=(7.5, 4.5), dpi=110)
    ax = fig.add_subplot()
    ax.plot(t, y, lw=1.6, label=f"continuous: {100 * d.overshoot:.2f} %, {1e3 * d.settling_time:.0f} ms")
    ax.step(td, yd, where="post", lw=1.1, label=f"{1 / T:.0f} Hz PI: {100 * d.discrete_overshoot:.2f} %, "
            f"{1e3 * d.discrete_settling_time:.0f} ms")  # fmt: skip
    for s in (1 - band, 1 + band):
        ax.axhline(s, color="k", ls=":", lw=0.8)
    ax.axhline(1 + THESIS_OVERSHOOT_PCT / 100, color="tab:red", ls="--", lw=0.8, label="thesis 7 % overshoot")
    ax.axvline(THESIS_SETTLING_MS / 1e3, color="tab:red", ls="-.", lw=0.8, label="thesis 455 ms settling")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("Δα / Δα_ref")
    ax.set_title(f"Inclination PI on Eq 6.18: Kp = {d.kp:.4f}, Ki = {d.ki:.4f} 1/s (±{100 * band:g} % band)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


def run(cfg: CONFIG, ctx) -> Result:
    """Design the PI, check its 100 Hz form, plot both step responses."""
    plant = controllers.SecondOrderPlant(cfg.gain, cfg.a2, cfg.a1)
    T, band = 1.0 / cfg.rate_hz, cfg.band_pct / 100
    d = controllers.design_inclination_pi(plant, cfg.overshoot_pct / 100, cfg.settling_ms / 1e3, band, T=T)
    os_pct, ts_ms = 100 * d.overshoot, 1e3 * d.settling_time
    dos_pct, dts = 100 * d.discrete_overshoot, d.discrete_settling_time
    os_bar = f"{THESIS_OVERSHOOT_PCT} ± {OVERSHOOT_TOL_PCT}"
    ts_bar = f"{THESIS_SETTLING_MS:g} ± {SETTLING_TOL_MS:g}"
    rows = [
        Row("plant ω_n", plant.omega_n, 15.25, "rad/s"),
        Row("plant ζ", plant.zeta, 0.79),
        Row("Kp", d.kp, None),
        Row("Ki", d.ki, None, "1/s"),
        Row("placed pair ζ", d.zeta, None),
        Row("placed pair ω", d.omega_n, None, "rad/s"),
        Row("third pole", d.third_pole, None, "rad/s"),
        Row(
            "overshoot (continuous)",
            os_pct,
            THESIS_OVERSHOOT_PCT,
            "%",
            os_bar,
            abs(os_pct - THESIS_OVERSHOOT_PCT) <= OVERSHOOT_TOL_PCT,
        ),
        Row(
            f"settling {cfg.band_pct:g} % (continuous)",
            ts_ms,
            THESIS_SETTLING_MS,
            "ms",
            ts_bar,
            abs(ts_ms - THESIS_SETTLING_MS) <= SETTLING_TOL_MS,
        ),
        Row(
            f"overshoot ({cfg.rate_hz:g} Hz PI)",
            dos_pct,
            None,
            "%",
            f"≤ {DISCRETE_MAX_OVERSHOOT_PCT:g}",
            dos_pct <= DISCRETE_MAX_OVERSHOOT_PCT,
        ),
        Row(
            f"settling ({cfg.rate_hz:g} Hz PI)",
            dts,
            None,
            "s",
            f"≤ {DISCRETE_MAX_SETTLING_S:g}",
            dts <= DISCRETE_MAX_SETTLING_S,
        ),
    ]
    sweep = {}
    if not cfg.quick:
        for k in cfg.delays:  # the same gains with k ticks of computation / transport delay in the loop
            t, y = controllers.pi_step_response(plant, d.kp, d.ki, 8 * d.settling_time, T=T, delay_ticks=k)
            info = controllers.step_info(t, y, final=1.0, band=band)
            sweep[k] = {"overshoot_pct": 100 * float(info.overshoot), "settling_s": float(info.settling_time)}
            rows.append(Row(f"{cfg.rate_hz:g} Hz PI, +{k} tick delay: overshoot / settling",
                            f"{sweep[k]['overshoot_pct']:.2f} % / {sweep[k]['settling_s']:.3f} s"))  # fmt: skip
    _plot(plant, d, T, band, ctx.path("step_response.png"))
    metrics = {
        "kp": d.kp,
        "ki": d.ki,
        "zeta": d.zeta,
        "omega_n": d.omega_n,
        "third_pole": d.third_pole,
        "poles": [[p.real, p.imag] for p in d.poles],
        "overshoot_pct": os_pct,
        "settling_s": d.settling_time,
        "band": band,
        "rate_hz": cfg.rate_hz,
        "discrete_overshoot_pct": dos_pct,
        "discrete_settling_s": dts,
        "discrete_poles": [[p.real, p.imag] for p in d.discrete_poles],
        "delay_sweep": sweep,
    }
    notes = (
        f"Settling into ±{cfg.band_pct:g} % (the thesis names no band). The PI has two gains for a third-order "
        "loop, so the pole sum stays -a1/a2; the pair is placed so that the actual loop (PI zero and third pole "
        f"included) meets the specs. The {cfg.rate_hz:g} Hz PI integrates by backward Euler on the ZOH plant, "
        "with no computation delay (the sweep rows show what extra ticks of delay cost)."
    )
    return Result(metrics, rows, ["step_response.png"], notes)
