"""``cfw tune impedance``: batch impedance tuning over thousands of worlds, and the stability map.

Per environment stiffness, a grid search then CEM over the identifiable normal-axis parameters (damping
``b``, effective mass ``M = m / k_p``, derivative time ``T_d``) of the one ComplianceController on the analytic
plant (or the MuJoCo plant with ``--set env.plant=mujoco``), every candidate one world of one batch; every
winner checked on the sampled loop model with the env's servo model (stable, gain margin ≥ 6 dB). Writes
``results.json`` (winners, their loop-model check, worst-case metrics over fresh seeds, spec verdicts, the
stability map), ``results.md`` (the tables), ``stability_map.png``, ``responses.png`` and ``cem_history.png``.
With ``--scale`` the candidate worlds run in shards on Ray actors (:mod:`train._scale`, same numbers) and
``scale.json`` is written too.
"""

from __future__ import annotations

import logging
import math

from cfw_learn import atomic_write_json, atomic_write_text
from envs._plots import plot_history, plot_responses, plot_stability_map
from envs._tuning import TuneConfig, stability_map, tune_impedance

from ._command import RunContext, command
from ._scale import add_scale_arguments, sharded_evaluate

log = logging.getLogger(__name__)


def _args(p) -> None:
    p.add_argument("--quick", dest="cfg_quick", action="store_const", const=True, default=None,
                   help="small CPU profile (3 stiffnesses, 3-point grid, short CEM, 8x8 map)")  # fmt: skip
    add_scale_arguments(p)


def _num(v, fmt: str) -> str:
    return v if isinstance(v, str) else format(v, fmt)


def results_table(tune: dict) -> str:
    """Markdown tables of the tuned sets: what an engineer reads, then the env's five parameters."""
    spec = tune["spec"]
    lines = [
        f"Spec: overshoot ≤ {100 * spec['overshoot']:.0f} %, settling (±2 %) ≤ {spec['settling_time_s']} s, "
        f"steady-state error ≤ {spec['ss_error_N']} N, no contact loss, impact dip ≥ {100 * spec['impact_dip']:.0f} % "
        f"of the target; loop model ({tune['servo']} servo) stable with a gain margin ≥ {spec['gain_margin_db']:g} dB. "
        f"0→{tune['target_force_N']:g} N step, worst case over fresh noise seeds.",
        "",
        "| K_e (N/m) | b (N·s/m) | M = m/k_p (kg) | T_d (ms) | ζ_c | ω_c (rad/s) | gain margin (dB) | K_e,max (N/m) "
        "| overshoot | settling (s) | ss error (N) | impact dip | contact loss | meets spec |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in tune["per_stiffness"]:
        i, c, lm, m = r["identifiable"], r["contact_loop"], r["loop_model"], r["metrics_worst_of_seeds"]
        verdict = "yes" if r["meets_spec"] else "no: " + "; ".join(r["fails"])
        ts = m["settling_time"]
        lines.append(
            f"| {r['env_stiffness']:.0e} | {i['damping']:.3g} | {i['eff_mass']:.3g} | {1e3 * i['deriv_time']:.2g} | "
            f"{c['zeta']:.2f} | {c['omega']:.3g} | {_num(lm['gain_margin_db'], '.1f')} | {_num(lm['ke_max'], '.2g')} | "
            f"{100 * m['overshoot']:.1f} % | {ts:.3f} | {m['steady_state_error']:.3f} | "
            f"{100 * m['impact_dip']:.0f} % | {m['contact_losses']} | {verdict} |"
            if math.isfinite(ts)
            else f"| {r['env_stiffness']:.0e} | {i['damping']:.3g} | {i['eff_mass']:.3g} | | | | "
            f"{_num(lm['gain_margin_db'], '.1f')} | | {100 * m['overshoot']:.1f} % | never | "
            f"{m['steady_state_error']:.3f} | | {m['contact_losses']} | {verdict} |"
        )
    lines += [
        "",
        "The env's parameters of the same sets (virtual mass m ≥ "
        f"{tune['search']['min_mass']:g} kg; with force substitution K_r and ζ act only through b = 2ζ√(K_r m)):",
        "",
        "| K_e (N/m) | K_r (N/m) | ζ | m (kg) | k_p = K_f | k_d (s) | K_f,max (loop model) | candidates rejected by "
        "the loop model |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in tune["per_stiffness"]:
        p = r["params"]
        lines.append(
            f"| {r['env_stiffness']:.0e} | {p['stiffness']:.3g} | {p['damping_ratio']:.3g} | {p['mass']:.3g} | "
            f"{p['kp']:.3g} | {p['kd']:.2g} | {_num(r['loop_model_kf_max'], '.3g')} | {r['rejected_by_loop_model']} |"
        )
    return "\n".join(lines) + "\n"


@command(
    "tune impedance",
    TuneConfig,
    add_arguments=_args,
)
def tune(cfg: TuneConfig, ctx: RunContext) -> dict:
    """Run the tuning and the stability map; returns the summary metrics."""
    with sharded_evaluate(ctx) as evaluate:  # envs.evaluate_params itself without --scale
        res = tune_impedance(cfg, ctx.device, progress=not ctx.json, evaluate=evaluate)
        smap = stability_map(cfg, ctx.device, progress=not ctx.json, evaluate=evaluate)
    files = [
        plot_stability_map(smap, ctx.path("stability_map.png")).name,
        plot_responses(res, ctx.path("responses.png")).name,
        plot_history(res, ctx.path("cem_history.png")).name,
    ]
    table = results_table(res)
    atomic_write_text(ctx.path("results.md"), table)
    atomic_write_json(ctx.path("results.json"), {"tune": res, "stability_map": smap, "config": cfg.to_dict()})
    log.info("tuned impedance:\n%s", table)
    return {
        "per_stiffness": [
            {
                "env_stiffness": r["env_stiffness"],
                "meets_spec": r["meets_spec"],
                "fails": r["fails"],
                "params": r["params"],
                "identifiable": r["identifiable"],
                "loop_model": r["loop_model"],
                "metrics": r["metrics_worst_of_seeds"],
            }
            for r in res["per_stiffness"]
        ],
        "all_meet_spec": all(r["meets_spec"] for r in res["per_stiffness"]),
        "worlds_evaluated": res["worlds_evaluated"],
        "map_agreement": smap["agreement"],
        "files": sorted([*files, "results.json", "results.md"]),
    }
