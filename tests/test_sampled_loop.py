"""The sampled force loop (cycle, delay, servos) against an independent time-domain simulation.

Reference: a direct simulator of the hybrid loop written here from the physics — the controller law of
``ComplianceController`` along the normal (or the P force law of Eq 3.32) once per cycle, the command line
and the interpolator, the servo ODE (PT2 or the RSI PD of Eq 6.14 on Eq 6.7), the environment mass on its
spring–damper pressed through the sensor, the Butterworth in direct form II — integrated with fine fixed-step
RK4 (no matrix exponentials, no lifted maps). Its one-cycle map (monodromy) comes from simulating one cycle
from each basis state; its eigenvalues decide stability. ``K_f,max`` of the lifted model must be stable at
``(1 − 1 %)`` and unstable at ``(1 + 1 %)`` in the reference, on > 100 random parameter sets that include
the servo presets.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

import controllers as ctl

TOL = 0.01  # the bar: K_f,max within 1 % of the independent simulation
STEP = 0.1  # |λ h| of the reference's fine RK4 steps (local error ~ STEP⁵/120 ≈ 1e-7 on the fastest mode)


# ----------------------------------------------------------------------------------- reference simulator
class Reference:
    """Batched hybrid simulation of a loop over one cycle; ``monodromy(K)`` returns the one-cycle map."""

    def __init__(self, p: ctl.ContactParams, loop: ctl.SampledLoop):
        self.loop = loop
        B = int(np.prod(p.batch_shape))
        self.B = B
        self.p = {f: np.broadcast_to(getattr(p, f), p.batch_shape).reshape(B).astype(float) for f in
                  ("m_r", "K_r", "b_r", "m_s", "K_s", "b_s", "m_e", "K_e", "b_e", "b_1")}  # fmt: skip
        s = loop.servo
        self.sv = {k: np.broadcast_to(getattr(s, k), (B,)).astype(float) for k in ("omega", "zeta", "gain", "kp", "td")
                   if getattr(s, k) is not None}  # fmt: skip
        self.kd = np.broadcast_to(loop.kd, (B,)).astype(float)
        if loop.lowpass_cutoff is not None:
            self.fb, self.fa = scipy.signal.butter(
                loop.lowpass_order, loop.lowpass_cutoff, fs=loop.substeps / loop.cycle
            )
        else:
            self.fb, self.fa = np.array([1.0]), np.array([1.0])
        self.nfilt = len(self.fa) - 1
        self.L = loop.delay + 2
        kind = s.kind
        self.nsv = {"ideal": 0, "pt2": 2, "rsi": 3 if s.integrator else 2}[kind]
        self.nenv = {"three_mass": 6, "adjusted": 0 if loop.contact == "spring" else 2}[loop.structure]
        # layout: [x, v, F_prev] + history c_{k-1}..c_{k-L} + e_prev + servo + env + filter + y_meas
        self.n = 3 + self.L + 1 + self.nsv + self.nenv + self.nfilt + 1
        fast = np.sqrt((self.p["K_s"] + self.p["K_e"]) / self.p["m_e"]).max()
        if loop.structure == "three_mass":
            fast = max(fast, np.sqrt((self.p["K_s"] + self.p["K_r"]) / self.p["m_s"]).max())
        if kind == "pt2":
            fast = max(fast, self.sv["omega"].max() * 2 * max(1.0, self.sv["zeta"].max()))
        if kind == "rsi":
            w, z = self.sv["omega"], self.sv["zeta"]
            fast = max(fast, (w * (z + np.sqrt(np.maximum(z * z - 1, 0)))).max())
        h = loop.cycle / loop.substeps
        self.nf = max(4, int(math.ceil(h * fast / STEP)))  # fine RK4 steps per sensor sample: |λ h_f| <= STEP

    def _split(self, z):
        o = 0
        out = {}
        for name, k in (
            ("c", 3),
            ("hist", self.L),
            ("e", 1),
            ("sv", self.nsv),
            ("env", self.nenv),
            ("filt", self.nfilt),
            ("y", 1),
        ):
            out[name] = z[..., o : o + k]
            o += k
        return out

    def _rhs(self, sv, env, r, rdot, u):
        """Time derivatives of the servo and environment states (batched over the last-but-one axes)."""
        P, S, loop = self.p, self.sv, self.loop
        kind = loop.servo.kind
        dsv = np.zeros_like(sv)
        if kind == "pt2":
            w, z = S["omega"][:, None], S["zeta"][:, None]
            dsv[..., 0] = sv[..., 1]
            dsv[..., 1] = w**2 * (r - sv[..., 0]) - 2 * z * w * sv[..., 1]
            xr, vr = sv[..., 0], sv[..., 1]
        elif kind == "rsi":
            w, z, K = S["omega"][:, None], S["zeta"][:, None], S["gain"][:, None]
            if loop.servo.integrator:  # q' = w, w'' = ω²(K u − w) − 2ζω w'
                dsv[..., 0] = sv[..., 1]
                dsv[..., 1] = sv[..., 2]
                dsv[..., 2] = w**2 * (K * u - sv[..., 1]) - 2 * z * w * sv[..., 2]
                xr, vr = sv[..., 0], sv[..., 1]
            else:
                dsv[..., 0] = sv[..., 1]
                dsv[..., 1] = w**2 * (K * u - sv[..., 0]) - 2 * z * w * sv[..., 1]
                xr, vr = sv[..., 0], sv[..., 1]
        else:
            xr, vr = r, rdot
        denv = np.zeros_like(env)
        if loop.structure == "adjusted" and loop.contact == "spring":  # massless spring on a rigid sensor
            force = P["K_e"][:, None] * xr
        elif loop.structure == "adjusted":
            xe, ve = env[..., 0], env[..., 1]
            m_e, K_e, b_e, K_s, b_s = (P[k][:, None] for k in ("m_e", "K_e", "b_e", "K_s", "b_s"))
            denv[..., 0] = ve
            denv[..., 1] = (-K_e * xe - b_e * ve + K_s * (xr - xe) + b_s * (vr - ve)) / m_e
            force = K_s * (xr - xe)
        else:  # Eq 3.18–3.20 with the robot force F = r
            g = lambda k: P[k][:, None]  # noqa: E731
            x1, x2, x3, v1, v2, v3 = (env[..., i] for i in range(6))
            denv[..., 0], denv[..., 1], denv[..., 2] = v1, v2, v3
            denv[..., 3] = (-g("K_r") * (x1 - x2) - g("b_r") * (v1 - v2) - g("b_1") * v1 + r) / g("m_r")
            denv[..., 4] = (-g("K_r") * (x2 - x1) - g("K_s") * (x2 - x3) - g("b_r") * (v2 - v1)
                            - g("b_s") * (v2 - v3)) / g("m_s")  # fmt: skip
            denv[..., 5] = (-g("K_e") * x3 - g("K_s") * (x3 - x2) - g("b_e") * v3 - g("b_s") * (v3 - v2)) / g("m_e")
            force = g("K_s") * (x2 - x3)
        return dsv, denv, force

    def cycle(self, z, K, F_d=0.0):
        """One cycle from states ``z (B, M, n)`` at gain ``K (B,)`` and force reference ``F_d``."""
        loop, P = self.loop, self.p
        s = {k: v.copy() for k, v in self._split(z).items()}
        y = s["y"][..., 0]
        T, n = loop.cycle, loop.substeps
        Kc = K[:, None]
        if loop.structure == "adjusted":
            x, v, Fp = s["c"][..., 0], s["c"][..., 1], s["c"][..., 2]
            m, b = P["m_r"][:, None], (P["b_r"] + P["b_1"])[:, None]
            ksp = 0.0 if loop.force_substitution else P["K_r"][:, None]
            kd = self.kd[:, None]
            F0 = F_d - y - b * v - ksp * x
            D = kd * (F0 - Fp) / T
            a = lambda X, V: (Kc * (F_d - y - b * V - ksp * X) + D) / m - loop.joint_damping * V  # noqa: E731
            dt = loop.dt
            X, V = x, v
            for _ in range(loop.iterations):
                if loop.integrator == "semi_implicit_euler":
                    V = V + dt * a(X, V)
                    X = X + dt * V
                else:
                    k1x, k1v = V, a(X, V)
                    k2x, k2v = V + dt / 2 * k1v, a(X + dt / 2 * k1x, V + dt / 2 * k1v)
                    k3x, k3v = V + dt / 2 * k2v, a(X + dt / 2 * k2x, V + dt / 2 * k2v)
                    k4x, k4v = V + dt * k3v, a(X + dt * k3x, V + dt * k3v)
                    X = X + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
                    V = V + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            s["c"] = np.stack([X, V, F0], -1)
            cmd = X
        else:
            cmd = Kc * (F_d - y)
            s["c"] = 0.0 * s["c"]  # no controller state
        hist = np.concatenate([cmd[..., None], s["hist"][..., :-1]], -1)  # c_k, c_{k-1}, ...
        s["hist"] = hist
        d = loop.delay
        linear = loop.hold == "linear"
        r0 = hist[..., d + 1] if linear else hist[..., d]  # reference at t_k
        r1 = hist[..., d]
        kind = loop.servo.kind
        u = np.zeros_like(r0)
        if kind == "rsi":  # Eq 6.14: T u_k = (T + T_d) K_p e_k − K_p T_d e_{k−1}
            kp, td = self.sv["kp"][:, None], self.sv["td"][:, None]
            e = r0 - s["sv"][..., 0]
            u = ((T + td) * kp * e - kp * td * s["e"][..., 0]) / T
            s["e"] = e[..., None]
        else:
            s["e"] = 0.0 * s["e"]
        if kind == "ideal" and loop.structure == "adjusted" and loop.contact == "sensor":
            # the tcp jumps with a held reference: the sensor damper gives the environment an impulse
            prev_end = hist[..., d + 1] if not linear else r0
            jump = r0 - prev_end if not linear else 0.0 * r0
            s["env"][..., 1] += P["b_s"][:, None] / P["m_e"][:, None] * jump
        h = T / n
        hf = h / self.nf
        rdot = (r1 - r0) / T if linear else 0.0 * r0

        def ref(t):
            return r0 + (r1 - r0) * (t / T) if linear else r0

        sv, env = s["sv"], s["env"]
        filt = s["filt"]
        b_, a_ = self.fb, self.fa
        for j in range(n):
            for i in range(self.nf):
                t0 = (j + i / self.nf) * h

                def f(svv, envv, t):
                    return self._rhs(svv, envv, ref(t), rdot, u)

                k1 = f(sv, env, t0)
                k2 = f(sv + hf / 2 * k1[0], env + hf / 2 * k1[1], t0 + hf / 2)
                k3 = f(sv + hf / 2 * k2[0], env + hf / 2 * k2[1], t0 + hf / 2)
                k4 = f(sv + hf * k3[0], env + hf * k3[1], t0 + hf)
                sv = sv + hf / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
                env = env + hf / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            force = self._rhs(sv, env, ref((j + 1) * h), rdot, u)[2]
            # direct form II transposed: y = b0 x + z0; z_i = b_{i+1} x + z_{i+1} − a_{i+1} y
            yf = b_[0] * force + (filt[..., 0] if self.nfilt else 0.0)
            if self.nfilt:
                new = np.empty_like(filt)
                for i in range(self.nfilt):
                    nxt = filt[..., i + 1] if i + 1 < self.nfilt else 0.0
                    new[..., i] = b_[i + 1] * force + nxt - a_[i + 1] * yf
                filt = new
            y = yf
        s["sv"], s["env"], s["filt"], s["y"] = sv, env, filt, y[..., None]
        return np.concatenate([s[k] for k in ("c", "hist", "e", "sv", "env", "filt", "y")], -1)

    def rho(self, K):
        """Spectral radius of the simulated one-cycle map at gains ``K (B,)``."""
        E = np.broadcast_to(np.eye(self.n), (self.B, self.n, self.n)).copy()
        M = self.cycle(E, np.asarray(K, float))  # rows: images of the basis states
        return np.abs(np.linalg.eigvals(np.swapaxes(M, -1, -2))).max(-1)


# --------------------------------------------------------------------------------------- parameter sets
def _lag(loop: ctl.SampledLoop) -> float:
    """Rough total lag of a loop (s): cycles of delay and hold, plus the servo's."""
    s = loop.servo
    lag = loop.cycle * (loop.delay + 1)
    if s.kind == "pt2":
        lag += float(np.max(2 * s.zeta / s.omega))
    elif s.kind == "rsi":
        lag += 0.03
    return lag


def _params(rng, n, structure, lag=0.004):
    """Random sets; the controller damping of the adjusted loop is 3–30 × (K_e + K_r) × the loop's lag: a
    damping-dominated virtual mass is stable at small gains (below ~(K_e + K_r) × lag, at none)."""
    K_e = 10 ** rng.uniform(3, 5.5, n)
    m_e = rng.uniform(0.5, 5, n)
    K_s = 10 ** rng.uniform(5.5, 7, n)
    m_s = rng.uniform(0.1, 1, n)
    m_r = 10 ** rng.uniform(0, 1.5, n)
    K_r = 10 ** rng.uniform(2.5, 4.5, n)
    if structure == "three_mass":
        b_r = 2 * rng.uniform(0.3, 3, n) * np.sqrt(K_r * m_r)
    else:
        b_r = rng.uniform(3, 30, n) * (K_e + K_r) * lag
    return ctl.ContactParams(
        m_r=m_r, K_r=K_r, b_r=b_r, m_s=m_s, K_s=K_s,
        b_s=2 * rng.uniform(0.02, 0.2, n) * np.sqrt(K_s * (m_s if structure == "three_mass" else m_e)),
        m_e=m_e, K_e=K_e, b_e=2 * rng.uniform(0.05, 0.5, n) * np.sqrt(K_e * m_e), b_1=rng.uniform(0, 20, n),
    )  # fmt: skip


def _groups():
    rng = np.random.default_rng(37)
    thesis = ctl.ServoModel.from_spec(0.12, 0.05)
    groups = [
        (ctl.SampledLoop(structure="three_mass", delay=0, hold="zoh"), 12),
        (ctl.SampledLoop(structure="three_mass", delay=1, hold="linear", cycle=0.002), 8),
        (ctl.SampledLoop(servo=ctl.ServoModel.ideal(), delay=1, force_substitution=True), 10),
        (ctl.SampledLoop(servo=ctl.ServoModel.ideal(), delay=0, integrator="rk4"), 8),
        (ctl.SampledLoop(servo=thesis, delay=1, lowpass_cutoff=90.0, force_substitution=True), 12),
        (ctl.SampledLoop(servo=thesis, delay=2, hold="zoh", integrator="rk4", kd=2e-5), 8),
        (ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A3"), delay=1, force_substitution=True), 10),
        (ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A5"), delay=0, hold="zoh", integrator="rk4"), 8),
        (ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A2"), delay=1, lowpass_cutoff=90.0), 8),
        (ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A3", gains="table"), delay=1), 6),
        (
            ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A3", gains="table", integrator=False), delay=1, substeps=2),
            6,
        ),
        (ctl.SampledLoop(contact="spring", delay=0, hold="zoh", integrator="rk4", force_substitution=True), 8),
        (ctl.SampledLoop(servo=thesis, contact="spring", delay=0, hold="zoh", integrator="rk4"), 6),
    ]
    out = list(groups)
    # random PT2 servos, batched with the contact parameters
    w = 10 ** rng.uniform(1.3, 2.7, 12)
    out.append((ctl.SampledLoop(servo=ctl.ServoModel.pt2(w, rng.uniform(0.5, 1.2, 12)), delay=1,
                                iterations=2, substeps=4), 12))  # fmt: skip
    return out, rng


def test_kf_max_equals_an_independent_simulation_on_100_random_sets():
    groups, rng = _groups()
    verified = 0
    for loop, n in groups:
        p = _params(rng, n, loop.structure, _lag(loop))
        gm = ctl.kf_max(p, loop)
        ref = Reference(p, loop)
        K = gm.K_max
        assert np.all(np.isfinite(K)), (loop.servo.label, K)
        zero = K == 0  # unstable at the smallest gains: check that the reference agrees
        if zero.any():
            assert np.all(ref.rho(np.full(n, 1e-5))[zero] > 1), (loop.servo.label, K)
        ok = ~zero
        Ks = np.where(ok, K, 1.0)
        lo, hi = ref.rho(Ks * (1 - TOL))[ok], ref.rho(Ks * (1 + TOL))[ok]
        assert np.all(lo < 1), f"{loop.servo.label} {loop.structure}: not stable at 0.99 K_f,max: {lo}"
        assert np.all(hi > 1), f"{loop.servo.label} {loop.structure}: not unstable at 1.01 K_f,max: {hi}"
        for f in (0.1, 0.5, 0.9):  # the first loss of stability, not a later one
            assert np.all(ref.rho(Ks * f)[ok] < 1), f"{loop.servo.label}: unstable at {f} K_f,max"
        # every reported boundary (also of later intervals) flips stability in the reference
        for j in range(1, gm.boundaries.shape[1]):
            b = gm.boundaries[:, j]
            fin = np.isfinite(b)
            if fin.any():
                below = ref.rho(np.where(fin, b * (1 - TOL), 1.0))[fin] < 1
                above = ref.rho(np.where(fin, b * (1 + TOL), 1.0))[fin] < 1
                np.testing.assert_array_equal(below, gm.stable[fin, j], err_msg=f"{loop.servo.label} boundary {j}")
                np.testing.assert_array_equal(above, gm.stable[fin, j + 1], err_msg=f"{loop.servo.label}")
        # the lifted model's spectral radius equals the simulated one (the same poles)
        z = np.abs(ctl.closed_loop_poles(p, Ks * 0.5, loop)).max(-1)
        np.testing.assert_allclose(z, ref.rho(Ks * 0.5), rtol=0, atol=1e-5, err_msg=loop.servo.label)
        verified += int(ok.sum())
    assert verified >= 100, verified


def test_step_response_equals_the_reference_simulation():
    """Time domain: the lifted model's force step equals the simulator's (same loop, F_d = 20 N)."""
    rng = np.random.default_rng(5)
    loop = ctl.SampledLoop(servo=ctl.ServoModel.table_6_2("A3"), delay=1, lowpass_cutoff=90.0, force_substitution=True)
    p = _params(rng, 3, "adjusted", _lag(loop))
    K = 0.5 * ctl.kf_max(p, loop).K_max
    y = ctl.sampled_step_response(p, loop, K, 20.0, 25)
    ref = Reference(p, loop)
    z = np.zeros((3, 1, ref.n))
    z[:, 0, 2] = 20.0  # F_prev = F_d: no derivative kick
    out = []
    for _ in range(25):
        z = ref.cycle(z, K, 20.0)
        P = ref.p
        xr = z[..., 3 + ref.L + 1]
        xe = z[..., 3 + ref.L + 1 + ref.nsv]
        out.append((P["K_s"][:, None] * (xr - xe))[:, 0])
    np.testing.assert_allclose(y, np.stack(out, -1), rtol=0, atol=1e-6 * 20, err_msg="sampled step vs simulation")


def test_continuous_limit_and_sampling_lowers_kf_max():
    """At a 20 µs cycle without delay the sampled 3-mass loop is the thesis's continuous one (within 1 %)."""
    p = ctl.ContactParams.stack(list(ctl.thesis_contact_cases(2).values()))
    cont = ctl.kf_max(p).K_max
    fine = ctl.kf_max(p, ctl.SampledLoop(structure="three_mass", cycle=2e-5, delay=0, hold="zoh", substeps=1)).K_max
    np.testing.assert_allclose(fine, cont, rtol=0.01, err_msg="continuous limit of the sampled loop")
    rsi = ctl.kf_max(p, ctl.SampledLoop(structure="three_mass", delay=0, hold="zoh")).K_max
    assert np.all(rsi < cont / 1.5), (rsi, cont)


def test_ke_max_equals_the_reference_and_servo_lag_lowers_it():
    base = ctl.ContactParams(m_r=5.0, K_r=1000.0, b_r=400.0, m_s=0.25, K_s=1e7, b_s=158.0, m_e=2.0, K_e=1e4, b_e=28.0)
    loops = {
        "ideal": ctl.SampledLoop(delay=1, force_substitution=True, integrator="rk4"),
        "thesis": ctl.SampledLoop(
            servo=ctl.ServoModel.from_spec(0.12), delay=1, force_substitution=True, integrator="rk4"
        ),
    }
    ke = {k: float(ctl.ke_max(base, loop, 1.0, env_zeta=0.1)) for k, loop in loops.items()}
    for name, loop in loops.items():
        for f, want in ((1 - TOL, True), (1 + TOL, False)):
            K = ke[name] * f
            p = base.replace(K_e=K, b_e=2 * 0.1 * math.sqrt(K * 2.0))
            assert (Reference(p, loop).rho(np.ones(1))[0] < 1) == want, (name, f, ke)
    assert ke["thesis"] < ke["ideal"] / 5, ke


def test_bad_loops_raise():
    with pytest.raises(ValueError, match="SampledLoop.cycle"):
        ctl.SampledLoop(cycle=0.0)
    with pytest.raises(ValueError, match="SampledLoop.delay"):
        ctl.SampledLoop(delay=-1)
    with pytest.raises(ValueError, match="SampledLoop.hold"):
        ctl.SampledLoop(hold="cubic")
    with pytest.raises(ValueError, match="no position command"):
        ctl.SampledLoop(structure="three_mass", servo=ctl.ServoModel.from_spec(0.12))
    with pytest.raises(ValueError, match="lowpass_cutoff"):
        ctl.SampledLoop(lowpass_cutoff=600.0)
    with pytest.raises(ValueError, match="ServoModel.omega"):
        ctl.ServoModel.pt2(-1.0, 0.7)
    with pytest.raises(ValueError, match="joint"):
        ctl.ServoModel.table_6_2("A4")
    with pytest.raises(TypeError, match="SampledLoop"):
        ctl.kf_max(ctl.thesis_contact_cases(2)["matched"], loop="rsi")
    with pytest.raises(ValueError, match="K_f"):
        ctl.sampled_poles(ctl.thesis_contact_cases(2)["matched"], ctl.SampledLoop(), -1.0)
