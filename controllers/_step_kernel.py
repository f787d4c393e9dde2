"""The compliance step as one fused Warp kernel per cycle: the real-time path for one robot (and any batch).

The same law as the batched torch step of :class:`~controllers.ComplianceController` — input checks, pose error
(Eq 3.11–3.15), net wrench with force substitution, PD on it, the FD mapping (the Warp functions of
:mod:`controllers._forward_dynamics` on the FK of :class:`cfw_learn.Kinematics`) or the Jacobian mapping (damped
least squares of :mod:`controllers._dls`), RK4 or semi-implicit Euler, joint limits, fault holding — in one thread
per world. Warp compiles it to native code on the CPU, so one robot's cycle costs one launch instead of the
~400 small torch operations of the batched path (which are what dominate at ``n = 1``). Mapping, integrator,
frames and the other options are runtime arguments: one kernel per precision.

:class:`FusedStep` owns the launch: persistent Warp views of the controller's gain tensors and of a state's
tensors (written in place), staging buffers for the inputs, and a recorded launch replayed every cycle.
"""

from functools import cache
from types import SimpleNamespace

import numpy as np
import torch

from cfw_learn import warp_module

from ._dls import _dls_funcs
from ._forward_dynamics import _fd_funcs

_PREC = {torch.float32: "float32", torch.float64: "float64"}
BAD_X_D, BAD_F_SENS, BAD_F_D, NONFINITE = 1, 2, 4, 8


@cache
def _step_kernel(precision: str):
    wp = warp_module()
    f = _fd_funcs(precision)
    d = _dls_funcs(precision)
    scalar, vec3, vec6, mat33, mat44, mat66 = f.scalar, f.vec3, f.vec6, f.mat33, f.mat44, f.mat66
    rot, pos, terms, chol_solve, chain, with_tool = f.rot, f.pos, f.terms, f.chol_solve, f.chain, f.with_tool
    dls_inverse = d.dls_inverse
    zero, one, half = scalar(0.0), scalar(1.0), scalar(0.5)

    @wp.func
    def rotvec_of(M: mat33):
        # Shepperd (the best-conditioned of four candidates, first maximum on ties), w >= 0, then the rotation
        # vector with its series below |v| = 1e-6 — the arithmetic of cfw_learn.pose_error.
        m00 = M[0, 0]
        m01 = M[0, 1]
        m02 = M[0, 2]
        m10 = M[1, 0]
        m11 = M[1, 1]
        m12 = M[1, 2]
        m20 = M[2, 0]
        m21 = M[2, 1]
        m22 = M[2, 2]
        d0 = one + m00 + m11 + m22
        d1 = one + m00 - m11 - m22
        d2 = one - m00 + m11 - m22
        d3 = one - m00 - m11 + m22
        qx = m21 - m12
        qy = m02 - m20
        qz = m10 - m01
        qw = d0
        best = d0
        if d1 > best:
            best = d1
            qx = d1
            qy = m01 + m10
            qz = m02 + m20
            qw = m21 - m12
        if d2 > best:
            best = d2
            qx = m01 + m10
            qy = d2
            qz = m12 + m21
            qw = m02 - m20
        if d3 > best:
            best = d3
            qx = m02 + m20
            qy = m12 + m21
            qz = d3
            qw = m10 - m01
        s = half / wp.sqrt(wp.max(best, scalar(1e-300)))
        qx = qx * s
        qy = qy * s
        qz = qz * s
        qw = qw * s
        if qw < zero:
            qx = -qx
            qy = -qy
            qz = -qz
            qw = -qw
        n = wp.sqrt(qx * qx + qy * qy + qz * qz)
        sc = zero
        if n < scalar(1e-6):
            sc = scalar(2.0) / qw - scalar(2.0) * n * n / (scalar(3.0) * qw * qw * qw)
        else:
            sc = scalar(2.0) * wp.atan2(n, qw) / wp.max(n, scalar(1e-300))
        return vec3(qx * sc, qy * sc, qz * sc)

    @wp.func
    def top(v: vec6):
        return vec3(v[0], v[1], v[2])

    @wp.func
    def bot(v: vec6):
        return vec3(v[3], v[4], v[5])

    @wp.func
    def join(a: vec3, b: vec3):
        return vec6(a[0], a[1], a[2], b[0], b[1], b[2])

    @wp.func
    def rot6(R: mat33, v: vec6):
        return join(R * top(v), R * bot(v))

    @wp.func
    def substitute(sp: vec3, fd: vec3):
        # remove the spring component co-linear with the desired force (§3.2.1)
        n = wp.length(fd)
        nh = vec3()
        if n > scalar(1e-9):
            nh = fd / wp.max(n, scalar(1e-300))
        return sp - wp.dot(sp, nh) * nh

    @wp.func
    def row(A: wp.array2d(dtype=scalar), w: int):
        return vec6(A[w, 0], A[w, 1], A[w, 2], A[w, 3], A[w, 4], A[w, 5])

    @wp.struct
    class Model:
        joint_origin: wp.array(dtype=mat44)
        joint_axis: wp.array(dtype=vec3)
        fixed_chain: wp.array(dtype=mat44)
        bodies: f.Bodies
        q_lo: wp.array(dtype=vec6)
        q_hi: wp.array(dtype=vec6)
        qd_max: wp.array(dtype=vec6)
        opts: wp.array(dtype=wp.int32)  # mode, mapping_fd, rk4, iterations, tool_gains, tool_wrench, subst, hold
        nums: wp.array(dtype=scalar)  # dt, cycle, joint_damping, dls_threshold, dls_lambda

    @wp.struct
    class Gains:
        stiffness: wp.array2d(dtype=scalar)
        damping: wp.array2d(dtype=scalar)
        kp: wp.array2d(dtype=scalar)
        kd: wp.array2d(dtype=scalar)
        mass: wp.array(dtype=scalar)
        inertia: wp.array(dtype=mat33)
        inertia_inv: wp.array(dtype=mat33)

    @wp.struct
    class State:
        q: wp.array2d(dtype=scalar)
        u: wp.array2d(dtype=scalar)
        qd: wp.array2d(dtype=scalar)
        T: wp.array(dtype=mat44)
        twist: wp.array2d(dtype=scalar)
        F_net: wp.array2d(dtype=scalar)
        F_ctrl: wp.array2d(dtype=scalar)
        has_prev: wp.array(dtype=wp.bool)
        fault: wp.array(dtype=wp.bool)
        limited: wp.array(dtype=wp.bool)
        pd_reset: wp.array(dtype=wp.bool)
        steps: wp.array(dtype=wp.int64)

    @wp.struct
    class IO:
        X_d: wp.array(dtype=mat44)
        F_sens: wp.array2d(dtype=scalar)
        F_d: wp.array2d(dtype=scalar)
        flags: wp.array(dtype=wp.int32)
        q_cmd: wp.array2d(dtype=scalar)

    def compliance_step(
        # Model:
        md: Model,
        g: Gains,
        # Data in/out:
        io: IO,
        st: State,
    ):
        w = wp.tid()
        mode = md.opts[0]
        fd_map = md.opts[1]
        rk4 = md.opts[2]
        iterations = md.opts[3]
        tool_g = md.opts[4]
        tool_w = md.opts[5]
        subst = md.opts[6]
        hold = md.opts[7]
        dt = md.nums[0]
        cycle = md.nums[1]
        cdamp = md.nums[2]
        th = md.nums[3]
        lam = md.nums[4]
        Xd = io.X_d[w]
        Fs = row(io.F_sens, w)
        Fd = row(io.F_d, w)
        # -- input checks (the same tests as ComplianceController.check_inputs) --------------------------
        flags = wp.int32(0)
        finite = True
        Rz = mat33()
        for ia in range(4):
            for ib in range(4):
                xv = Xd[ia, ib]
                if not wp.isfinite(xv):
                    finite = False
                elif ia < 3 and ib < 3:
                    Rz[ia, ib] = xv
        RtR = wp.transpose(Rz) * Rz
        dev = zero
        for ia in range(3):
            for ib in range(3):
                ev = RtR[ia, ib]
                if ia == ib:
                    ev = ev - one
                dev = wp.max(dev, wp.abs(ev))
        rdev = zero
        for ib in range(4):
            xv = Xd[3, ib]
            if not wp.isfinite(xv):
                xv = zero
            if ib == 3:
                xv = xv - one
            rdev = wp.max(rdev, wp.abs(xv))
        if (not finite) or dev > scalar(1e-5) or rdev > scalar(1e-9):
            flags = flags | 1
        for i in range(6):
            if not wp.isfinite(Fs[i]):
                flags = flags | 2
            if not wp.isfinite(Fd[i]):
                flags = flags | 4
        if mode == 0 or (flags != 0 and hold == 0):
            io.flags[w] = flags  # check only, or bad input that the host raises on: nothing written
            return
        fault = st.fault[w]
        if flags != 0:
            fault = True
            Xd = wp.identity(n=4, dtype=scalar)
            Fs = vec6()
            Fd = vec6()
        Kw = row(g.stiffness, w)
        bw = row(g.damping, w)
        kpw = row(g.kp, w)
        kdw = row(g.kd, w)
        mw = g.mass[w]
        Iinv = g.inertia_inv[w]
        use_prev = st.has_prev[w] and not st.pd_reset[w]
        F_prev = row(st.F_net, w)
        Rd = rot(Xd)
        pd = pos(Xd)
        q0 = row(st.q, w)
        u0 = row(st.u, w)
        # -- the virtual step -----------------------------------------------------------------------------
        D = vec6()
        T_first = mat44()
        tw_first = vec6()
        Fn_first = vec6()
        Fc_first = vec6()
        J_first = mat66()
        have_first = wp.int32(0)
        x = q0
        u = u0
        n_stages = 1
        if rk4 != 0:
            n_stages = 4
        for _it in range(iterations):
            kq = vec6()
            ku = vec6()
            acc_q = vec6()
            acc_u = vec6()
            for s in range(n_stages):
                a = zero
                wgt = one
                if s == 1 or s == 2:
                    a = half
                    wgt = scalar(2.0)
                if s == 3:
                    a = one
                xs = x
                us = u
                if s > 0:
                    xs = x + (a * dt) * kq
                    us = u + (a * dt) * ku
                # FK, link bodies and Jacobian at xs
                Z, P, C, M, Iw, T6, T = chain(md.joint_origin, md.joint_axis, md.fixed_chain, md.bodies, xs)
                p_tcp = pos(T)
                J = mat66()
                for j in range(6):  # the columns of jacobian_column: [z_j × (p_tcp − p_j); z_j]
                    vj = wp.cross(Z[j], p_tcp - P[j])
                    for r in range(3):
                        J[r, j] = vj[r]
                        J[r + 3, j] = Z[j][r]
                R = rot(T)
                Rt = wp.transpose(R)
                twist = us
                if fd_map != 0:
                    twist = J * us
                # pose error (Eq 3.11–3.15) and the net wrench (Fig 3.3) in the gains frame
                dp = Rt * (pd - p_tcp)
                dr = rotvec_of(Rt * Rd)
                twist_g = twist
                Fs_g = Fs
                Fd_g = Fd
                if tool_g != 0:
                    twist_g = rot6(Rt, twist)
                    if tool_w == 0:
                        Fs_g = rot6(Rt, Fs)
                        Fd_g = rot6(Rt, Fd)
                else:
                    dp = R * dp
                    dr = R * dr
                    if tool_w != 0:
                        Fs_g = rot6(R, Fs)
                        Fd_g = rot6(R, Fd)
                sp = vec6()
                for i in range(6):
                    if i < 3:
                        sp[i] = Kw[i] * dp[i]
                    else:
                        sp[i] = Kw[i] * dr[i - 3]
                if subst != 0:
                    sp = join(substitute(top(sp), top(Fd_g)), substitute(bot(sp), bot(Fd_g)))
                Fn = vec6()
                Fc = vec6()
                for i in range(6):
                    Fn[i] = sp[i] - bw[i] * twist_g[i] + Fs_g[i] + Fd_g[i]
                if have_first == 0:
                    if use_prev:
                        for i in range(6):
                            D[i] = kdw[i] * (Fn[i] - F_prev[i]) / cycle
                for i in range(6):
                    Fc[i] = kpw[i] * Fn[i] + D[i]
                Fb = Fc
                if tool_g != 0:
                    Fb = rot6(R, Fc)
                if have_first == 0:
                    T_first = T
                    tw_first = twist
                    Fn_first = Fn
                    Fc_first = Fc
                    J_first = J
                    have_first = wp.int32(1)
                # the mapping
                udot = vec6()
                qdot_s = us
                Jp = mat66()
                if fd_map != 0:
                    M, C, Iw = with_tool(M, C, Iw, T6, T, md.bodies, mw, g.inertia[w])
                    Dm, bias, tau = terms(Z, P, M, C, Iw, p_tcp, us, Fb)
                    udot = chol_solve(Dm, tau - bias)
                else:
                    udot = join(top(Fb) / mw, R * Iinv * Rt * bot(Fb))
                    Jp = dls_inverse(J, th, lam)
                if cdamp > zero:
                    udot = udot - cdamp * us
                if rk4 != 0:
                    if fd_map == 0:
                        qdot_s = Jp * us
                    kq = qdot_s
                    ku = udot
                    acc_q = acc_q + wgt * kq
                    acc_u = acc_u + wgt * ku
                else:
                    u = u + dt * udot
                    qn = u
                    if fd_map == 0:
                        qn = Jp * u
                    x = x + dt * qn
            if rk4 != 0:
                x = x + (dt / scalar(6.0)) * acc_q
                u = u + (dt / scalar(6.0)) * acc_u
        # -- limits, settling, faults, the state ------------------------------------------------------
        lo = md.q_lo[0]
        hi = md.q_hi[0]
        vmax = md.qd_max[0]
        q_new = vec6()
        limited = False
        for i in range(6):
            stp = vmax[i] * cycle
            dq_raw = x[i] - q0[i]
            dq = wp.max(wp.min(dq_raw, stp), -stp)
            q1 = q0[i] + dq
            qi = wp.max(wp.min(q1, hi[i]), lo[i])
            if dq != dq_raw or qi != q1:
                limited = True
            q_new[i] = qi
        if fd_map != 0:
            for i in range(6):
                ui = wp.max(wp.min(u[i], vmax[i]), -vmax[i])
                if (q_new[i] >= hi[i] and ui > zero) or (q_new[i] <= lo[i] and ui < zero):
                    ui = zero
                u[i] = ui
        elif limited:
            u = J_first * ((q_new - q0) / cycle)
        nonfinite = False
        for i in range(6):
            if not (wp.isfinite(q_new[i]) and wp.isfinite(u[i])):
                nonfinite = True
        if nonfinite:
            flags = flags | 8
            fault = True
        if fault:
            q_new = q0
            u = vec6()
        for i in range(6):
            st.qd[w, i] = (q_new[i] - q0[i]) / cycle
            st.q[w, i] = q_new[i]
            io.q_cmd[w, i] = q_new[i]
            st.u[w, i] = u[i]
            st.twist[w, i] = tw_first[i]
            st.F_ctrl[w, i] = Fc_first[i]
            if fault:
                st.F_net[w, i] = zero
            else:
                st.F_net[w, i] = Fn_first[i]
        st.T[w] = T_first
        st.has_prev[w] = not fault
        st.limited[w] = limited and not fault
        st.fault[w] = fault
        st.pd_reset[w] = False
        io.flags[w] = flags
        if w == 0:
            st.steps[0] = st.steps[0] + wp.int64(1)

    compliance_step.__name__ = f"compliance_step_{precision}"
    compliance_step.__qualname__ = compliance_step.__name__
    kernel = wp.kernel(compliance_step, module="unique", enable_backward=False)
    return kernel, SimpleNamespace(f=f, Model=Model, Gains=Gains, State=State, IO=IO)


class FusedStep:
    """The fused kernel bound to one controller (see the module docstring); used by ``ComplianceController.step``.

    The kernel takes four Warp structs (model, gains, inputs/outputs, state) built once: a recorded launch then
    costs a few microseconds whatever the number of arrays.

    Args:
        controller: The controller whose gains, limits and options the kernel reads.
    """

    def __init__(self, controller):
        wp = warp_module()
        c = controller
        cfg = c.config
        self.c = c
        self.precision = _PREC[c.dtype]
        self.kernel, t = _step_kernel(self.precision)
        self.t = t
        f = t.f
        dev = c.device.warp
        np_dt = np.float32 if c.dtype == torch.float32 else np.float64
        origin, axis, fixed = c.kinematics.warp_arrays
        if cfg.mapping == "fd":
            bodies = c.mapping.fd.bodies
        else:  # the jacobian mapping reads no bodies
            bodies = f.Bodies()
            bodies.link_mass = wp.zeros(6, dtype=f.scalar, device=dev)
            bodies.link_com = wp.zeros(6, dtype=f.vec3, device=dev)
            bodies.link_inertia = wp.zeros(6, dtype=f.mat33, device=dev)
            bodies.ee_com = wp.zeros(1, dtype=f.vec3, device=dev)
        lim = [
            wp.array(x.cpu().numpy().astype(np_dt)[None], dtype=f.vec6, device=dev) for x in (c.q_lo, c.q_hi, c.qd_max)
        ]
        opts = [1, cfg.mapping == "fd", cfg.integrator == "rk4", cfg.iterations, cfg.gains_frame == "tool",
                cfg.wrench_frame == "tool", cfg.force_substitution, cfg.on_bad_input == "hold"]  # fmt: skip
        nums = np.array([cfg.dt, cfg.cycle, cfg.joint_damping, cfg.dls_threshold, cfg.dls_lambda], np_dt)
        self.models = []
        for mode in (1, 0):  # the step, and the check-only pass of raise mode with several worlds
            md = t.Model()
            md.joint_origin, md.joint_axis, md.fixed_chain, md.bodies = origin, axis, fixed, bodies
            md.q_lo, md.q_hi, md.qd_max = lim
            md.opts = wp.array(np.array([mode, *opts[1:]], np.int32), dtype=wp.int32, device=dev)
            md.nums = wp.array(nums, dtype=f.scalar, device=dev)
            self.models.append(md)
        W = lambda x, dtype=None: wp.from_torch(x, dtype=dtype)  # noqa: E731
        g = t.Gains()
        g.stiffness, g.damping, g.kp, g.kd, g.mass = (W(x) for x in (c.stiffness, c.damping, c.kp, c.kd, c.mass))
        g.inertia, g.inertia_inv = W(c.inertia, f.mat33), W(c.inertia_inv, f.mat33)
        self.gains = g
        B, tk = c.n_envs, {"dtype": c.dtype, "device": c.device.torch}
        self.X_d = torch.zeros(B, 4, 4, **tk)
        self.F_sens = torch.zeros(B, 6, **tk)
        self.F_d = torch.zeros(B, 6, **tk)
        self.flags = torch.zeros(B, dtype=torch.int32, device=c.device.torch)
        self.q_cmd = torch.zeros(B, 6, **tk)
        io = t.IO()
        io.X_d, io.F_sens, io.F_d = W(self.X_d, f.mat44), W(self.F_sens), W(self.F_d)
        io.flags, io.q_cmd = W(self.flags), W(self.q_cmd)
        self.io = io
        self._flags_np = None if c.device.is_cuda else self.flags.numpy()
        self._bound: tuple | None = None
        self._raise = cfg.on_bad_input == "raise"

    def _launches(self, state):
        """Recorded launches (step, check-only) bound to ``state``'s tensors (rebuilt when the state changes)."""
        b = self._bound
        if b is not None and b[0] is state:
            return b[1], b[2]
        wp = warp_module()
        c, t = self.c, self.t
        W = lambda x, dtype=None: wp.from_torch(x, dtype=dtype)  # noqa: E731
        s = t.State()
        s.q, s.u, s.qd, s.twist, s.F_net, s.F_ctrl = (W(x) for x in (state.q, state.u, state.qd, state.twist,
                                                                     state.F_net, state.F_ctrl))  # fmt: skip
        s.T = W(state.T_base_tcp, t.f.mat44)
        s.has_prev, s.fault, s.limited, s.pd_reset = (W(x) for x in (state.has_prev, state.fault, state.limited,
                                                                     c._pd_reset))  # fmt: skip
        s.steps = W(state.steps.reshape(1))
        launches = [
            wp.launch(self.kernel, dim=c.n_envs, inputs=[md, self.gains, self.io, s], device=c.device.warp,
                      record_cmd=True)
            for md in self.models
        ]  # fmt: skip
        self._bound = (state, launches[0], launches[1], s)
        return launches[0], launches[1]

    def bad_flags(self) -> np.ndarray:
        """The per-world flags of the last launch (host copy on CUDA)."""
        return self._flags_np if self._flags_np is not None else self.flags.cpu().numpy()

    def __call__(self, state, X_d: torch.Tensor, F_sens: torch.Tensor, F_d: torch.Tensor | None) -> int:
        """Stage the inputs (broadcast) and run the cycle; returns the OR of the flags in raise mode, else 0."""
        self.X_d.copy_(X_d)
        self.F_sens.copy_(F_sens)
        if F_d is None:
            self.F_d.zero_()
        else:
            self.F_d.copy_(F_d)
        step, check = self._launches(state)
        if not self._raise:
            step.launch()
            return 0
        if self.c.n_envs > 1:  # all worlds stay untouched when one is bad: check first
            check.launch()
            bad = int(np.bitwise_or.reduce(self.bad_flags()))
            if bad:
                return bad
        step.launch()
        return int(np.bitwise_or.reduce(self.bad_flags())) if self.c.n_envs > 1 else int(self.bad_flags()[0])
