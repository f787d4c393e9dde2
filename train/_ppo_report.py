"""The markdown report of ``cfw train ppo``: the policy against the best fixed parameters per held-out stiffness."""

from __future__ import annotations


def _table(ev: dict) -> str:
    lines = [
        "| K_e (N/m) held out | return PPO | return fixed | overshoot PPO / fixed | settling PPO / fixed (s) | "
        "ss error PPO / fixed (N) | contact loss PPO / fixed |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in ev["per_stiffness"]:
        p, f = r["policy"], r["fixed"]
        lines.append(
            f"| {r['env_stiffness']:.0e} | {p['return']:.1f} | {f['return']:.1f} | {100 * p['overshoot']:.1f} / "
            f"{100 * f['overshoot']:.1f} % | {p['settling_time']:.3f} / {f['settling_time']:.3f} | "
            f"{p['steady_state_error']:.2f} / {f['steady_state_error']:.2f} | {p['contact_losses']} / "
            f"{f['contact_losses']} |"
        )
    verdict = (
        "matches or beats"
        if ev["policy_matches_fixed"]
        else f"falls short by {100 * ev['shortfall_fraction']:.1f} % of"
    )
    lines += ["", f"Mean return: PPO {ev['mean_return_policy']:.1f}, fixed {ev['mean_return_fixed']:.1f} — the "
              f"policy {verdict} the best fixed parameters."]  # fmt: skip
    if "mean_return_schedule" in ev:
        sched = ev["mean_return_schedule"]
        lines.append(f"The gain schedule alone (zero residual, same episodes): mean return {sched:.1f}.")
    return "\n".join(lines) + "\n"
