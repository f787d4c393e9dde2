"""``cfw control stability | servo | dmp``: the analysis of THESIS_MAP §3.3, §6.2.3 and §4.4 as artifacts.

* ``control stability`` — root loci and step responses (PNG) of the 3-mass contact model for the
  thesis's scenarios (robot stiffer / matched / softer than the environment, slower / faster, sensor
  stiffness, 2- and 4-spring environments), ``kf_max.json`` with ``K_f,max`` per case, and a batched
  ``K_r/K_e × ω_r/ω_e`` grid of ``K_f,max``.
* ``control servo`` — Table 6.2: chirp identification with its identifiability analysis, the PD design
  per joint, closed-loop steps, and the drill-tip deviation study of Fig 6.11.
* ``control dmp`` — the drilling DMP (K = 10 000, D = 400, N_b = 4) on a peck-drilling demonstration,
  rolled out to 5 mm-step target depths.

``stability`` is here; ``servo`` and ``dmp`` are in :mod:`train._cmd_control_drill`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.signal

import controllers as ctl
from cfw_learn import Config, atomic_write_json, check

from ._command import RunContext, command


def _num(x: float) -> float | str:
    x = float(x)
    return x if math.isfinite(x) else ("inf" if x > 0 else "nan")


# ------------------------------------------------------------------------------------------ stability
@dataclasses.dataclass
class StabilityConfig(Config):
    """``cfw control stability`` options.

    Attributes:
        quick: Small grids for a smoke run.
        n_springs: Environment-simulator spring counts to analyse (Fig 3.13: 2 and 4).
        stiffness_ratio: Robot stiffness factor of the stiffer/softer cases.
        speed_ratio: Robot response-speed factor of the faster/slower cases.
        sensor_stiffness: F/T sensor stiffness [N/m].
        n_gains: Gains per root locus.
        step_gain: Force gain K_f of the compared step responses (same for every case).
        step_duration: Step-response length [s].
        grid: Points per axis of the batched ``K_r/K_e × ω_r/ω_e`` K_f,max map.
    """

    quick: bool = False
    n_springs: tuple[int, ...] = (2, 4)
    stiffness_ratio: float = 2.0
    speed_ratio: float = 2.0
    sensor_stiffness: float = 1.0e7
    n_gains: int = 400
    step_gain: float = 5.0
    step_duration: float = 1.0
    grid: int = 64

    def validate(self) -> None:
        """Check ranges."""
        check(
            len(self.n_springs) >= 1 and all(int(n) >= 1 for n in self.n_springs),
            "n_springs",
            self.n_springs,
            "spring counts >= 1",
        )
        check(self.stiffness_ratio > 1, "stiffness_ratio", self.stiffness_ratio, "a factor > 1")
        check(self.speed_ratio > 1, "speed_ratio", self.speed_ratio, "a factor > 1")
        check(self.sensor_stiffness > 0, "sensor_stiffness", self.sensor_stiffness, "> 0 N/m")
        check(self.n_gains >= 10, "n_gains", self.n_gains, "an integer >= 10")
        check(self.step_gain > 0, "step_gain", self.step_gain, "> 0")
        check(self.step_duration > 0, "step_duration", self.step_duration, "> 0 s")
        check(self.grid >= 2, "grid", self.grid, "an integer >= 2")


def _step_responses(p: ctl.ContactParams, K_f: float, duration: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, duration, n)
    tr = ctl.simulate_contact(p, t, 1.0, K_f=K_f)
    return t, tr.F_s


@command("control stability", StabilityConfig)
def stability(cfg: StabilityConfig, ctx: RunContext) -> dict:
    """Run the §3.3 analysis; returns K_f,max per case and the §3.3 claims as numbers."""
    n_gains = 60 if cfg.quick else cfg.n_gains
    n_t = 2001 if cfg.quick else 20001
    grid = 8 if cfg.quick else cfg.grid
    cases_out: dict = {}
    claims: dict = {}
    files: list[str] = []
    for ns in cfg.n_springs:
        cases = ctl.thesis_contact_cases(int(ns), cfg.stiffness_ratio, cfg.speed_ratio, cfg.sensor_stiffness)
        names = list(cases)
        batch = ctl.ContactParams.stack(list(cases.values()))
        gm = ctl.kf_max(batch)
        poles_ref = ctl.closed_loop_poles(batch, cfg.step_gain)
        dom = ctl.dominant_pair(poles_ref)
        for i, name in enumerate(names):
            cases_out[f"{ns}springs/{name}"] = {
                "K_f_max": _num(gm.K_max[i]),
                "omega_at_K_f_max": _num(gm.omega[i]),
                "dominant_pair_at_step_gain": [float(dom[i].real), float(abs(dom[i].imag))],
                "conditionally_stable": bool(gm.conditional[i]),
                "params": cases[name].as_dict(),
            }
        k = dict(zip(names, gm.K_max.tolist(), strict=True))
        claims[f"{ns}springs"] = {
            "stiffer_gt_matched_gt_softer": bool(k["stiffer"] > k["matched"] > k["softer"]),
            "slower_gt_matched_gt_faster": bool(k["slower"] > k["matched"] > k["faster"]),
        }
        for group, members in (
            ("stiffness", ["softer", "matched", "stiffer"]),
            ("response", ["faster", "matched", "slower"]),
        ):
            idx = [names.index(m) for m in members]
            loc = ctl.root_locus(batch[np.array(idx)], n=n_gains)
            f = ctl.plot_root_locus(
                loc,
                members,
                ctx.path(f"root_locus_{ns}springs_{group}.png"),
                f"{ns} springs: robot {group} vs environment",
                zoom=150.0,
            )
            files.append(f.name)
        t, ys = _step_responses(batch, cfg.step_gain, cfg.step_duration, n_t)
        f = ctl.plot_step_responses(
            t, ys, names, ctx.path(f"step_{ns}springs.png"), f"F_s / F_d, K_f = {cfg.step_gain}", "F_s / F_d"
        )
        files.append(f.name)
        adj = ctl.adjusted_loop_tf(batch, 1.0)
        ya = np.stack([scipy.signal.step(adj.item(i), T=t)[1] for i in range(len(names))])
        f = ctl.plot_step_responses(
            t,
            ya,
            names,
            ctx.path(f"adjusted_step_{ns}springs.png"),
            f"{ns} springs: adjusted model (Eq 3.35-3.37), contact force per F_d",
            "F_c / F_d",
        )
        files.append(f.name)

    sens = ctl.sensor_stiffness_cases(int(cfg.n_springs[0]), cfg.sensor_stiffness)
    sb = ctl.ContactParams.stack(list(sens.values()))
    loc = ctl.root_locus(sb, n=n_gains)
    files.append(
        ctl.plot_root_locus(
            loc, list(sens), ctx.path("root_locus_sensor.png"), "Sensor stiffness (Fig 3.9)", zoom=150.0
        ).name
    )
    dom = ctl.dominant_pair(ctl.closed_loop_poles(sb, 1.0))
    sensor_out = {
        n: {"K_s": float(sens[n].K_s), "dominant_pair_at_K_f_1": [float(d.real), float(abs(d.imag))]}
        for n, d in zip(sens, dom, strict=True)
    }
    claims["sensor_stiffer_moves_dominant_pair_left_and_up"] = bool(
        np.all(np.diff(dom.real) < 0) and np.all(np.diff(np.abs(dom.imag)) > 0)
    )

    # Batched grid: K_f,max over robot stiffness and response-speed ratios (one vectorized call).
    base = ctl.thesis_contact_cases(int(cfg.n_springs[0]), sensor_stiffness=cfg.sensor_stiffness)["matched"]
    rk = np.geomspace(1 / 4, 4, grid)
    rw = np.geomspace(1 / 4, 4, grid)
    RK, RW = np.meshgrid(rk, rw, indexing="ij")
    K_e, m_e, b_e = float(base.K_e), float(base.m_e), float(base.b_e)
    w_e, z_e = math.sqrt(K_e / m_e), b_e / (2 * math.sqrt(K_e * m_e))
    gp = ctl.ContactParams.from_impedance(RK * K_e, RW * w_e, z_e, m_e, K_e, b_e, sensor_stiffness=cfg.sensor_stiffness)
    gk = ctl.kf_max(gp).K_max
    files.append(_plot_grid(rk, rw, gk, ctx.path("kf_max_grid.png")).name)
    mono_k = float(np.mean(np.diff(gk, axis=0) > 0))
    mono_w = float(np.mean(np.diff(gk, axis=1) < 0))

    result = {
        "cases": cases_out,
        "sensor_cases": sensor_out,
        "claims": claims,
        "grid": {"points": int(gk.size), "frac_increasing_with_K_r": mono_k, "frac_decreasing_with_omega_r": mono_w},
        "files": sorted(files + ["kf_max.json"]),
    }
    atomic_write_json(ctx.path("kf_max.json"), {k: v["K_f_max"] for k, v in cases_out.items()})
    return result


def _plot_grid(rk: np.ndarray, rw: np.ndarray, K: np.ndarray, path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 5), dpi=110)
    ax = fig.add_subplot()
    im = ax.pcolormesh(rw, rk, np.log10(np.where(np.isfinite(K), K, np.nan)), shading="auto")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("robot ω_r / ω_e (response speed)")
    ax.set_ylabel("robot K_r / K_e (stiffness)")
    ax.set_title("log10 K_f,max")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path)
    return path
