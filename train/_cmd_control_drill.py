"""``cfw control servo | dmp``: the drilling side of THESIS_MAP §6.2.3 and §4.4 (see :mod:`train._cmd_control`)."""

from __future__ import annotations

import dataclasses

import numpy as np

import controllers as ctl
from cfw_learn import Config, check

from ._command import RunContext, command


# -------------------------------------------------------------------------------------------- servo
@dataclasses.dataclass
class ServoConfig(Config):
    """``cfw control servo`` options.

    Attributes:
        quick: Shorter chirp and tip simulation.
        chirp_duration: Identification chirp length [s].
        chirp_f0: Chirp start frequency [Hz].
        chirp_f1: Chirp end frequency [Hz].
        noise: Measurement noise as a fraction of the response RMS.
        overshoot: PD design overshoot limit (fraction).
        seed: RNG seed.
    """

    quick: bool = False
    chirp_duration: float = 20.0
    chirp_f0: float = 0.1
    chirp_f1: float = 10.0
    noise: float = 0.01
    overshoot: float = 0.05
    seed: int = 0

    def validate(self) -> None:
        """Check ranges."""
        check(self.chirp_duration > 1, "chirp_duration", self.chirp_duration, "> 1 s")
        check(
            0 < self.chirp_f0 < self.chirp_f1 < 125,
            "chirp_f0/chirp_f1",
            (self.chirp_f0, self.chirp_f1),
            "0 < f0 < f1 < 125 Hz",
        )
        check(self.noise > 0, "noise", self.noise, "> 0")
        check(0 <= self.overshoot < 1, "overshoot", self.overshoot, "a fraction in [0, 1)")


@command("control servo", ServoConfig)
def servo(cfg: ServoConfig, ctx: RunContext) -> dict:
    """Run the §6.2.3 analysis."""
    rng = np.random.default_rng(cfg.seed)
    dur = min(cfg.chirp_duration, 10.0) if cfg.quick else cfg.chirp_duration
    _, u = ctl.chirp_signal(ctl.T_RSI, dur, cfg.chirp_f0, cfg.chirp_f1)
    joints: dict = {}
    steps, labels = [], []
    for name, (model, table_gains) in ctl.TABLE_6_2.items():
        y0 = ctl.simulate_joint(model, u)
        sigma = cfg.noise * float(np.sqrt(np.mean(y0**2)))
        y = y0 + sigma * rng.standard_normal(y0.shape)
        fit = ctl.identify_joint(u, y)
        crb = ctl.identifiability(model, u, sigma)
        design = ctl.design_pd(fit.model, ctl.JOINT_SETTLING_TARGETS[name], cfg.overshoot)
        t, ys = ctl.closed_loop_step(model, design.gains, duration=0.6)
        _, yt = ctl.closed_loop_step(model, table_gains, duration=0.6)
        steps += [ys, yt]
        labels += [f"{name} designed", f"{name} Table 6.2 gains"]
        tinfo = ctl.step_info(*ctl.closed_loop_step(model, table_gains, duration=20.0))
        rel = lambda a, b: abs(a - b) / b  # noqa: E731
        joints[name] = {
            "identified": dataclasses.asdict(fit.model),
            "rel_error": {
                "K": rel(fit.model.K, model.K),
                "2zeta/omega_n": rel(fit.model.slow_time_constant_sum, model.slow_time_constant_sum),
                "omega_n": rel(fit.model.omega_n, model.omega_n),
                "zeta": rel(fit.model.zeta, model.zeta),
            },
            "crb_rel_std": crb.rel_std,
            "tau_fast_over_T": crb.tau_fast_over_T,
            "design": {
                "Kp": design.gains.Kp,
                "Td": design.gains.Td,
                "overshoot": design.overshoot,
                "t_1pct_s": design.settling_time,
                "method": design.method,
            },
            "table_gains_on_G_o": {"overshoot": float(tinfo.overshoot), "t_1pct_s": float(tinfo.settling_time)},
        }
    f1 = ctl.plot_step_responses(
        t, np.stack(steps), labels, ctx.path("servo_steps.png"), "Joint closed loops (Eq 6.13)", "q / q_ref"
    )

    tt, d = ctl.depth_chirp(duration=4.0 if cfg.quick else 10.0)
    M = ctl.second_order_model(0.120, cfg.overshoot)
    Ms = ctl.second_order_model(0.121, cfg.overshoot)
    tip = {"equal": ctl.simulate_tip_deviation(tt, d, [M, M, M])}
    for i, n in enumerate(("A2", "A3", "A5")):
        loops = [M, M, M]
        loops[i] = Ms
        tip[f"{n}_slowed_1ms"] = ctl.simulate_tip_deviation(tt, d, loops)
    f2 = ctl.plot_step_responses(
        tt,
        np.stack([r.lateral * 1e6 for r in tip.values()]),
        list(tip),
        ctx.path("tip_deviation.png"),
        "Lateral tip deviation (Fig 6.11)",
        "Δx [µm]",
    )
    return {
        "joints": joints,
        "tip_max_lateral_um": {k: r.max_lateral * 1e6 for k, r in tip.items()},
        "files": [f1.name, f2.name],
    }


# ---------------------------------------------------------------------------------------------- dmp
@dataclasses.dataclass
class DMPConfig(Config):
    """``cfw control dmp`` options.

    Attributes:
        quick: Fewer rollout samples.
        stiffness: K_D.
        damping: D_D.
        n_basis: N_b.
        targets_mm: Target depths of the rollouts [mm] (5 mm steps in the thesis).
    """

    quick: bool = False
    stiffness: float = 10_000.0
    damping: float = 400.0
    n_basis: int = 4
    targets_mm: tuple[float, ...] = (10.0, 15.0, 20.0)

    def validate(self) -> None:
        """Check ranges."""
        check(self.stiffness > 0, "stiffness", self.stiffness, "> 0")
        check(self.damping > 0, "damping", self.damping, "> 0")
        check(self.n_basis >= 1, "n_basis", self.n_basis, "an integer >= 1")
        check(
            len(self.targets_mm) >= 1 and all(x > 0 for x in self.targets_mm),
            "targets_mm",
            self.targets_mm,
            "positive depths",
        )


@command("control dmp", DMPConfig)
def dmp(cfg: DMPConfig, ctx: RunContext) -> dict:
    """Fit the drilling DMP and roll it out to the target depths."""
    t, d = ctl.peck_drilling_demo(n=801 if cfg.quick else 2001)
    m = ctl.fit_dmp(t, d, n_basis=cfg.n_basis, stiffness=cfg.stiffness, damping=cfg.damping)
    goals = np.asarray(cfg.targets_mm, float)[:, None] * 1e-3
    n = 601 if cfg.quick else 3001
    r = ctl.dmp_rollout(m, goal=goals, n_samples=n, t_end=1.5)
    own = ctl.dmp_rollout(m, n_samples=t.size)
    at_tau = np.argmin(np.abs(r.t[0] - m.tau))
    out = {
        "reproduction_rms_over_range": float(np.sqrt(np.mean((own.y[0, :, 0] - d) ** 2)) / np.ptp(d)),
        "targets": {},
    }
    for k, gmm in enumerate(cfg.targets_mm):
        g = gmm * 1e-3
        out["targets"][f"{gmm:g}mm"] = {
            "final_rel_error": float(abs(r.y[k, -1, 0] - g) / g),
            "rel_error_at_tau": float(abs(r.y[k, at_tau, 0] - g) / g),
            "max_depth_over_target": float(r.y[k, :, 0].max() / g - 1),
            "min_depth_mm": float(r.y[k, :, 0].min() * 1e3),
        }
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5), dpi=110)
    ax = fig.add_subplot()
    ax.plot(t, d * 1e3, "k--", lw=1.5, label="demonstration")
    for k, gmm in enumerate(cfg.targets_mm):
        ax.plot(r.t[k], r.y[k, :, 0] * 1e3, lw=1.2, label=f"DMP target {gmm:g} mm")
    ax.invert_yaxis()
    ax.set_xlabel("t [s]")
    ax.set_ylabel("depth [mm]")
    ax.set_title(f"Drilling DMP, K={cfg.stiffness:g}, D={cfg.damping:g}, N_b={cfg.n_basis}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.path("dmp_drilling.png"))
    out["files"] = ["dmp_drilling.png"]
    return out
