"""Independent re-simulation of tuned impedance sets: the env's normal-axis loop written from the physics.

Used by ``tests/test_tune_reference.py`` and as a script on any ``cfw tune impedance`` output::

    python tests/reference_loop.py runs/tune_impedance/<stamp>/results.json

It imports nothing from ``envs`` or ``controllers`` (only the config's numbers are read, as plain data from
``results.json`` or a :class:`envs.ContactEnvConfig` dict). The loop, as the env runs it along the contact normal
with force substitution, noise-free and without the lateral path:

* once per cycle ``T`` at ``t_k`` the controller reads the last filtered force sample ``y`` and computes
  ``F_net = F_d − y − b v``, ``F_ctrl = k_p F_net + k_d (F_net − F_net,prev) / T`` (no derivative in the first
  cycle), ``a = F_ctrl / m`` and integrates ``x, v`` over ``T`` (semi-implicit Euler, or RK4 of the same law);
  its command is ``c_k = x``;
* during ``[t_k, t_{k+1})`` the servo reference moves linearly from ``c_{k−2}`` to ``c_{k−1}`` (one cycle of
  transport delay, the fine interpolator), and the tcp ``x_r`` follows it through the servo ODE: a PT2
  ``ẍ_r = ω² (r − x_r) − 2 ζ ω ẋ_r``, or the RSI PD of Eq 6.14 (``T u_k = (T + T_d) K_p e_k − K_p T_d e_{k−1}``,
  ``e_k = r(t_k) − x_r(t_k)``, held) on the joint model of Eq 6.7 (``q̇ = w``, ``ẅ = ω_n² (K u − w) − 2 ζ ω_n ẇ``);
* the tcp presses the sensor spring–damper ``K_s, b_s`` onto the environment mass ``m_e`` on its spring–damper
  ``K_e, b_e``; the sensor reads ``F_s = K_s (x_r − x_e)`` at ``substeps`` samples per cycle, filtered by a
  Butterworth in transposed direct form II (coefficients from ``scipy.signal.butter``);
* the ODEs are integrated with fixed-step RK4, ``|λ_max h| <= 0.15`` (no matrix exponentials, no lifted maps).

Stability comes from the one-cycle map of this simulation (every basis state simulated over one cycle); the gain
margin is checked by that map's spectral radius at ``k_p × (1/g, 1/√g, 1, √g, 0.99 g)``.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass

import numpy as np
import scipy.signal

STEP = 0.15  # |λ_max h| of the RK4 steps


@dataclass
class Plant:
    """The numbers of the loop (SI units), read from an env config dict."""

    cycle: float
    substeps: int
    integrator: str
    K_s: float
    b_s: float
    m_e: float
    zeta_e: float
    servo: dict
    fb: np.ndarray
    fa: np.ndarray

    @classmethod
    def from_env(cls, env: dict) -> Plant:
        """From ``ContactEnvConfig.to_dict()`` (what ``results.json`` stores under ``config.env``)."""
        s, e, sv, c = env["sensor"], env["environment"], env["servo"], env["controller"]
        n = round(c["cycle"] * s["rate"])
        if s["lowpass"]:
            fb, fa = scipy.signal.butter(s["order"], s["cutoff"], fs=s["rate"])
        else:
            fb, fa = np.array([1.0]), np.array([1.0])
        servo = {"kind": "pt2", "omega": sv["omega"], "zeta": sv["zeta"]}
        if sv["preset"] != "pt2":
            from controllers import ServoModel  # only to read the preset's numbers (Table 6.2, designed PD)

            m = ServoModel.table_6_2(sv["preset"])
            servo = {"kind": "rsi", **{k: float(getattr(m, k)) for k in ("omega", "zeta", "gain", "kp", "td")}}
        return cls(
            cycle=c["cycle"], substeps=n, integrator=c["integrator"], K_s=s["stiffness"],
            b_s=2 * s["damping_ratio"] * math.sqrt(s["stiffness"] * s["mass"]), m_e=e["mass"],
            zeta_e=e["damping_ratio"], servo=servo, fb=np.asarray(fb, float), fa=np.asarray(fa, float),
        )  # fmt: skip


class Loop:
    """A batch of parameter sets ``(K_e, b, m, k_p, k_d)`` of the normal loop (arrays ``(N,)``)."""

    def __init__(self, plant: Plant, K_e, b, m, kp, kd):
        self.p = plant
        self.K_e, self.b, self.m, self.kp, self.kd = (np.asarray(v, float) for v in (K_e, b, m, kp, kd))
        self.N = len(self.K_e)
        self.b_e = 2 * plant.zeta_e * np.sqrt(self.K_e * plant.m_e)
        self.rsi = plant.servo["kind"] == "rsi"
        self.ns = 3 if self.rsi else 2
        self.nf = len(plant.fa) - 1
        # state: [x, v, F_prev, c_{k-1}, c_{k-2}, e_prev, u_hold, servo (ns), x_e, v_e, filter (nf), y]
        self.i_sv = 7
        self.i_env = 7 + self.ns
        self.i_f = self.i_env + 2
        self.n = self.i_f + self.nf + 1
        lam = self._fastest()
        h = plant.cycle / plant.substeps
        self.n_rk = max(2, int(math.ceil(h * lam / STEP)))

    def _fastest(self) -> float:
        """Largest |eigenvalue| of the continuous servo + contact ODE (for the RK4 step)."""
        p, sv = self.p, self.p.servo
        lam = 0.0
        for i in range(self.N):
            A = np.zeros((self.ns + 2, self.ns + 2))
            if self.rsi:
                w, z = sv["omega"], sv["zeta"]
                A[0, 1], A[1, 2], A[2, 1], A[2, 2] = 1.0, 1.0, -(w**2), -2 * z * w
            else:
                w, z = sv["omega"], sv["zeta"]
                A[0, 1], A[1, 0], A[1, 1] = 1.0, -(w**2), -2 * z * w
            ie = self.ns
            A[ie, ie + 1] = 1.0
            A[ie + 1, 0], A[ie + 1, 1] = p.K_s / p.m_e, p.b_s / p.m_e
            A[ie + 1, ie], A[ie + 1, ie + 1] = -(self.K_e[i] + p.K_s) / p.m_e, -(self.b_e[i] + p.b_s) / p.m_e
            lam = max(lam, float(np.abs(np.linalg.eigvals(A)).max()))
        return lam

    def _rhs(self, sv, env, r, rdot, u):
        p, S = self.p, self.p.servo
        dsv = np.zeros_like(sv)
        if self.rsi:
            w, z, K = S["omega"], S["zeta"], S["gain"]
            dsv[..., 0] = sv[..., 1]
            dsv[..., 1] = sv[..., 2]
            dsv[..., 2] = w**2 * (K * u - sv[..., 1]) - 2 * z * w * sv[..., 2]
        else:
            w, z = S["omega"], S["zeta"]
            dsv[..., 0] = sv[..., 1]
            dsv[..., 1] = w**2 * (r - sv[..., 0]) - 2 * z * w * sv[..., 1]
        xr, vr, xe, ve = sv[..., 0], sv[..., 1], env[..., 0], env[..., 1]
        denv = np.empty_like(env)
        denv[..., 0] = ve
        denv[..., 1] = (-self.K_e * xe - self.b_e * ve + p.K_s * (xr - xe) + p.b_s * (vr - ve)) / p.m_e
        return dsv, denv

    def cycle(self, z: np.ndarray, F_d, kp_scale=1.0, first: bool = False):
        """One cycle of states ``z (…, N, n)``; returns ``(z_next, force samples (…, N, substeps))``."""
        p = self.p
        T, n = p.cycle, p.substeps
        z = z.copy()
        x, v, Fp, c1, c2, ep = (z[..., i] for i in range(6))
        y = z[..., -1]
        kp = self.kp * kp_scale
        F0 = F_d - y - self.b * v
        D = 0.0 * F0 if first else self.kd * (F0 - Fp) / T
        if p.integrator == "semi_implicit_euler":
            v = v + T * (kp * F0 + D) / self.m
            x = x + T * v
        else:

            def acc(V):
                return (kp * (F_d - y - self.b * V) + D) / self.m

            k1x, k1v = v, acc(v)
            k2x, k2v = v + T / 2 * k1v, acc(v + T / 2 * k1v)
            k3x, k3v = v + T / 2 * k2v, acc(v + T / 2 * k2v)
            k4x, k4v = v + T * k3v, acc(v + T * k3v)
            x = x + T / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            v = v + T / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        r0, r1 = c2, c1  # the reference moves from c_{k-2} to c_{k-1} over this cycle
        sv = z[..., self.i_sv : self.i_sv + self.ns]
        env = z[..., self.i_env : self.i_env + 2]
        filt = z[..., self.i_f : self.i_f + self.nf]
        u = 0.0 * x  # the held RSI PD output (no state of its own: recomputed every cycle)
        if not self.rsi:
            ep = 0.0 * x
        else:
            S = p.servo
            e = r0 - sv[..., 0]
            u = ((T + S["td"]) * S["kp"] * e - S["kp"] * S["td"] * ep) / T
            ep = e
        rdot = (r1 - r0) / T
        h = T / n
        hf = h / self.n_rk
        samples = np.empty((*z.shape[:-1], n))
        fb, fa = p.fb, p.fa
        for j in range(n):
            for i in range(self.n_rk):
                t0 = (j + i / self.n_rk) * h

                def f(s_, e_, t):
                    return self._rhs(s_, e_, r0 + rdot * t, rdot, u)

                k1 = f(sv, env, t0)
                k2 = f(sv + hf / 2 * k1[0], env + hf / 2 * k1[1], t0 + hf / 2)
                k3 = f(sv + hf / 2 * k2[0], env + hf / 2 * k2[1], t0 + hf / 2)
                k4 = f(sv + hf * k3[0], env + hf * k3[1], t0 + hf)
                sv = sv + hf / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
                env = env + hf / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            F = p.K_s * (sv[..., 0] - env[..., 0])
            samples[..., j] = F
            yf = fb[0] * F + (filt[..., 0] if self.nf else 0.0)  # transposed direct form II
            if self.nf:
                new = np.empty_like(filt)
                for i in range(self.nf):
                    nxt = filt[..., i + 1] if i + 1 < self.nf else 0.0
                    new[..., i] = fb[i + 1] * F + nxt - fa[i + 1] * yf
                filt = new
            y = yf
        out = np.concatenate([np.stack([x, v, F0, x, c1, ep, u], -1), sv, env, filt, np.asarray(y)[..., None]], -1)
        return out, samples

    def step_response(self, F_d: float, steps: int) -> np.ndarray:
        """Force samples ``(N, steps, substeps)`` after a step of ``F_d`` from rest (touching, zero force)."""
        z = np.zeros((self.N, self.n))
        z[:, 2] = F_d
        out = np.empty((self.N, steps, self.p.substeps))
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(steps):
                z, out[:, k] = self.cycle(z, F_d, first=k == 0)
        return out

    def spectral_radius(self, kp_scale: float = 1.0) -> np.ndarray:
        """Spectral radius ``(N,)`` of the simulated one-cycle map (``F_d = 0``) at ``k_p × kp_scale``."""
        E = np.broadcast_to(np.eye(self.n)[:, None, :], (self.n, self.N, self.n)).copy()  # basis states
        M, _ = self.cycle(E, 0.0, kp_scale)  # M[i] = image of basis state i
        A = np.transpose(M, (1, 2, 0))  # (N, n, n): columns are the images
        return np.abs(np.linalg.eigvals(A)).max(-1)


def metrics(samples: np.ndarray, target: float, cycle: float) -> dict[str, np.ndarray]:
    """Step-response metrics of force samples ``(N, steps, substeps)`` (the env's definitions, recomputed here)."""
    N, steps, n = samples.shape
    F = samples.reshape(N, -1)
    ok = np.isfinite(F).all(1) & (np.abs(np.nan_to_num(F, nan=1e9)).max(1) <= 100.0)
    out_cycle = (np.abs(samples - target) > 0.02 * target).any(2)  # (N, steps)
    last = np.where(out_cycle.any(1), steps - np.argmax(out_cycle[:, ::-1], 1), 0)
    seen = np.cumsum(F > 0.1 * target, 1) > 0
    half = np.cumsum(F > 0.5 * target, 1) > 0
    end = samples[:, int(math.floor(0.8 * steps)) :, -1]
    return {
        "overshoot": np.where(ok, np.maximum(F.max(1) - target, 0.0) / target, np.inf),
        "settling_time": np.where(ok & (last < steps), last * cycle, np.inf),
        "steady_state_error": np.where(ok, np.abs(end.mean(1) - target), np.inf),
        "contact_losses": (seen.reshape(N, steps, n) & (samples <= 0)).any(2).sum(1),
        "impact_dip": np.where(half, F, np.inf).min(1) / target,
        "unstable": ~ok,
    }


def check_rows(rows: list[dict], env: dict, target: float, seconds: float, spec: dict) -> list[dict]:
    """Re-simulate each tuned row; returns per row the reference metrics and the margin check."""
    plant = Plant.from_env(env)
    P = np.array([[r["env_stiffness"], r["params"]["damping"], r["params"]["mass"], r["params"]["kp"],
                   r["params"]["kd"]] for r in rows])  # fmt: skip
    loop = Loop(plant, *P.T)
    steps = max(1, round(seconds / plant.cycle))
    m = metrics(loop.step_response(target, steps), target, plant.cycle)
    g = 10 ** (spec.get("gain_margin_db", 6.0) / 20)
    factors = (1 / g, 1 / math.sqrt(g), 1.0, math.sqrt(g), 0.99 * g)
    rho = np.stack([loop.spectral_radius(f) for f in factors], -1)
    out = []
    for i, r in enumerate(rows):
        ref = {k: (float(v[i]) if k != "contact_losses" else int(v[i])) for k, v in m.items()}
        ref["unstable"] = bool(m["unstable"][i])
        meets = (
            not ref["unstable"]
            and ref["overshoot"] <= spec["overshoot"]
            and ref["settling_time"] <= spec["settling_time_s"]
            and ref["steady_state_error"] <= spec["ss_error_N"]
            and ref["contact_losses"] == 0
            and ref["impact_dip"] >= spec.get("impact_dip", 0.0)
        )
        out.append({"env_stiffness": r["env_stiffness"], "reference": ref, "spectral_radius": rho[i].tolist(),
                    "margin_ok": bool(np.all(rho[i] < 1.0)), "meets_spec": bool(meets)})  # fmt: skip
    return out


def agree(row: dict, ref: dict, tol_overshoot: float = 0.015, tol_settling: float = 0.03) -> list[str]:
    """Where the reference disagrees with a reported row (empty: it agrees).

    The reported metrics are the worst case over noisy seeds with the lateral path moving; the reference is
    noise-free on the normal axis alone, so it must meet the spec wherever the row does, with overshoot within
    ``tol_overshoot`` and settling no later than the reported one plus ``tol_settling``.
    """
    w, rf = row["metrics_worst_of_seeds"], ref["reference"]
    bad = []
    if not ref["margin_ok"]:
        bad.append(f"unstable within the gain margin: spectral radii {ref['spectral_radius']}")
    if row["meets_spec"] and not ref["meets_spec"]:
        bad.append(f"meets the spec in the env, not in the reference: {rf}")
    if abs(rf["overshoot"] - w["overshoot"]) > tol_overshoot:
        bad.append(f"overshoot {rf['overshoot']:.4f} vs {w['overshoot']:.4f}")
    if not rf["settling_time"] <= w["settling_time"] + tol_settling:
        bad.append(f"settling {rf['settling_time']:.3f} vs {w['settling_time']:.3f} s")
    if rf["unstable"] != w["unstable"]:
        bad.append(f"unstable {rf['unstable']} vs {w['unstable']}")
    return bad


def main(path: str) -> int:
    """Check a ``results.json`` of ``cfw tune impedance``; prints a table, returns 1 on any disagreement."""
    data = json.loads(open(path).read())
    tune, env = data["tune"], data["config"]["env"]
    seconds = data["config"]["episode_seconds"]
    refs = check_rows(tune["per_stiffness"], env, tune["target_force_N"], seconds, tune["spec"])
    fails = 0
    print("| K_e (N/m) | overshoot env / ref | settling env / ref (s) | dip ref | max ρ (gain range) | agrees |")
    print("|---|---|---|---|---|---|")
    for row, ref in zip(tune["per_stiffness"], refs, strict=True):
        bad = agree(row, ref)
        fails += bool(bad)
        w, rf = row["metrics_worst_of_seeds"], ref["reference"]
        print(f"| {row['env_stiffness']:.0e} | {100 * w['overshoot']:.2f} / {100 * rf['overshoot']:.2f} % | "
              f"{w['settling_time']:.3f} / {rf['settling_time']:.3f} | {100 * rf['impact_dip']:.0f} % | "
              f"{max(ref['spectral_radius']):.4f} | {'yes' if not bad else 'NO: ' + '; '.join(bad)} |")  # fmt: skip
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
