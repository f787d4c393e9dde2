"""``cfw tune impedance``: batch impedance tuning over thousands of worlds, and the stability map.

Per environment stiffness, a grid search then CEM over the normal-axis impedance (stiffness, damping
ratio, virtual mass, PD gains) of the one ComplianceController on the analytic plant (or the MuJoCo plant
with ``--set env.plant=mujoco``), every candidate one world of one batch. Writes ``results.json`` (best
parameters, their worst-case metrics over fresh seeds, spec verdicts, the stability map), ``results.md``
(the table), ``stability_map.png``, ``responses.png`` and ``cem_history.png``. With ``--scale`` the candidate
worlds run in shards on Ray actors (:mod:`train._scale`, same numbers) and ``scale.json`` is written too.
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


def results_table(tune: dict) -> str:
    """Markdown table of the tuned parameters and their worst-case metrics per stiffness."""
    spec = tune["spec"]
    lines = [
        f"Spec: overshoot ≤ {100 * spec['overshoot']:.0f} %, settling (±2 %) ≤ {spec['settling_time_s']} s, "
        f"steady-state error ≤ {spec['ss_error_N']} N, no contact loss; 0→{tune['target_force_N']:g} N step, "
        "worst case over fresh noise seeds.",
        "",
        "| K_e (N/m) | K_r (N/m) | ζ | m (kg) | b (N·s/m) | K_f = k_p | k_d (s) | overshoot | settling (s) "
        "| ss error (N) | contact loss | K_f,max (loop model) | meets spec |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in tune["per_stiffness"]:
        p, m = r["params"], r["metrics_worst_of_seeds"]
        kfm = r["loop_model_kf_max"]
        kfm_s = kfm if isinstance(kfm, str) else f"{kfm:.3g}"
        ts = m["settling_time"]
        verdict = "yes" if r["meets_spec"] else "no: " + "; ".join(r["fails"])
        lines.append(
            f"| {r['env_stiffness']:.0e} | {p['stiffness']:.3g} | {p['damping_ratio']:.3g} | {p['mass']:.3g} | "
            f"{p['damping']:.3g} | {p['kp']:.3g} | {p['kd']:.2g} | {100 * m['overshoot']:.1f} % | "
            f"{ts:.3f} | {m['steady_state_error']:.3f} | {m['contact_losses']} | {kfm_s} | {verdict} |"
            if math.isfinite(ts)
            else f"| {r['env_stiffness']:.0e} | … | | | | | | {100 * m['overshoot']:.1f} % | never | "
            f"{m['steady_state_error']:.3f} | {m['contact_losses']} | {kfm_s} | {verdict} |"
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
                "metrics": r["metrics_worst_of_seeds"],
            }
            for r in res["per_stiffness"]
        ],
        "all_meet_spec": all(r["meets_spec"] for r in res["per_stiffness"]),
        "worlds_evaluated": res["worlds_evaluated"],
        "map_agreement": smap["agreement"],
        "files": sorted([*files, "results.json", "results.md"]),
    }
