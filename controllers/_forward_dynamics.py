"""Batched forward dynamics of the virtual arm, Eq 3.7–3.8: ``q̈ = D(q)⁻¹ (Jᵀ F − C(q, q̇) q̇)``.

The compliance controller simulates a *virtual* copy of the KR10 (thesis §3.2.2): gravity is dropped (the
stiff joint servos reject it), the chain is driven only by the control wrench on the end effector, all mass
is concentrated in the end effector, and the other links carry small, configurable masses and rotational
inertias so that ``D(q)`` stays positive definite at and near singularities. :func:`virtual_model` builds
that model as an ordinary :class:`~cfw_learn.RobotModel`, so the same object feeds this kernel and the
MuJoCo reference (:func:`cfw_learn._mjcf.to_mjcf`).

One Warp thread per world. The link frames come from :class:`cfw_learn.Kinematics` (the one FK of the
project); the kernel then

1. accumulates composite rigid bodies from the wrist to the base, each about its own centre of mass (so
   float32 keeps the small wrist terms: no large lever arms about the base origin), and fills the
   joint-space inertia ``D_ij = z_i · (Ī_j z_j + (g_j − p_i) × M_j (z_j × (g_j − p_j)))`` (CRBA);
2. runs a Newton–Euler pass with ``q̈ = 0`` in base coordinates for the velocity-product torques
   ``C(q, q̇) q̇``;
3. maps the wrench at the tcp, ``τ = Jᵀ F`` with ``J = J_base_tcp`` (rows ``[v; ω]``), and solves
   ``D q̈ = τ − C q̇`` with a written-out 6×6 Cholesky factorization.

Frames: the wrench ``F = [f; τ]`` acts at the tcp origin with components in the base frame. The end-effector
body (mass ``m``, inertia ``I`` about its centre of mass, in tcp axes) can be overridden per world.
"""

import dataclasses
import logging
from functools import cache
from types import SimpleNamespace

import numpy as np
import torch

from cfw_learn import Device, Inertial, Kinematics, RobotModel, Tool, resolve_device, warp_module

__all__ = [
    "DEFAULT_LINK_INERTIA",
    "DEFAULT_LINK_MASS",
    "ForwardDynamics",
    "forward_dynamics",
    "virtual_model",
]

log = logging.getLogger(__name__)

DEFAULT_LINK_MASS = 1e-3
"""kg per link (link_1 … link_6), at the link frame origin (on the joint axis)."""
DEFAULT_LINK_INERTIA = 1e-5
"""kg·m², isotropic per link: keeps ``D(q)`` positive definite at every singularity (every joint rotates
some link), while the default end effector (5 kg, 0.05 kg·m²) dominates the Cartesian inertia: the links
add < 0.1 % to the translational and ~0.3 % to the rotational inertia at the tcp. Smaller values raise
``cond(D)`` (~1e6 near singular poses at this value) and speed up null-space motion (thesis §3.2.2)."""

_DTYPES = {torch.float32: "float32", torch.float64: "float64"}
_TCP = 10  # index of the tcp frame in cfw_learn.FRAMES


@cache
def _fd_funcs(precision: str) -> SimpleNamespace:
    """The Warp functions of the one forward dynamics (cached per precision), used by every FD kernel.

    * ``world_body(R, p, m, com, I) -> (m, c, Iw)``: a body in base coordinates;
    * ``merge(m1, c1, I1, m2, c2, I2)``: two bodies as one (mass, centre of mass, inertia about it);
    * ``add_link(j, T_j, axis_j, link arrays…, Z, P, M, C, Iw)``: record link ``j`` of a chain walk;
    * ``terms(Z, P, M, C, Iw, p_tcp, qd, wrench) -> (D, bias, tau)``: CRBA + Newton–Euler + ``τ = Jᵀ F``;
    * ``chol_solve(D, rhs) -> x``: the written-out 6×6 Cholesky solve;
    * types ``scalar, vec3, vec6, mat33, mat44, mat63, mat66, mat69`` (rows of ``mat69``: a row-major 3×3).
    """
    wp = warp_module()
    scalar = wp.float32 if precision == "float32" else wp.float64
    vec3 = wp.types.vector(length=3, dtype=scalar)
    vec6 = wp.types.vector(length=6, dtype=scalar)
    mat33 = wp.types.matrix(shape=(3, 3), dtype=scalar)
    mat44 = wp.types.matrix(shape=(4, 4), dtype=scalar)
    mat63 = wp.types.matrix(shape=(6, 3), dtype=scalar)
    mat66 = wp.types.matrix(shape=(6, 6), dtype=scalar)
    mat69 = wp.types.matrix(shape=(6, 9), dtype=scalar)
    zero = scalar(0.0)

    @wp.func
    def rot(T: mat44):
        return mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])

    @wp.func
    def pos(T: mat44):
        return vec3(T[0, 3], T[1, 3], T[2, 3])

    @wp.func
    def parallel_axis(m: scalar, r: vec3):
        # m ((r·r) 1 − r rᵀ): inertia of a point mass m at offset r.
        return m * (wp.dot(r, r) * wp.identity(n=3, dtype=scalar) - wp.outer(r, r))

    @wp.func
    def merge(m1: scalar, c1: vec3, I1: mat33, m2: scalar, c2: vec3, I2: mat33):
        # Two rigid bodies as one: mass, centre of mass, inertia about that centre (world axes).
        m = m1 + m2
        g = (m1 * c1 + m2 * c2) / m
        return m, g, I1 + parallel_axis(m1, c1 - g) + I2 + parallel_axis(m2, c2 - g)

    @wp.func
    def world_body(R: mat33, p: vec3, m: scalar, com: vec3, I: mat33):  # noqa: E741
        return m, R * com + p, R * I * wp.transpose(R)

    @wp.func
    def get_I(Iw: mat69, j: int):
        return mat33(Iw[j, 0], Iw[j, 1], Iw[j, 2], Iw[j, 3], Iw[j, 4], Iw[j, 5], Iw[j, 6], Iw[j, 7], Iw[j, 8])

    @wp.func
    def put_I(Iw: mat69, j: int, I: mat33):  # noqa: E741
        out = Iw
        for a in range(3):
            for b in range(3):
                out[j, 3 * a + b] = I[a, b]
        return out

    @wp.func
    def terms(Z: mat63, P: mat63, M: vec6, C: mat63, Iw: mat69, p_tcp: vec3, qd: vec6, wrench: vec6):
        # Joint axes Z_j, axis points P_j (link frame origins), bodies (M_j, C_j, Iw_j; the end effector merged
        # into body 5), all in base coordinates.
        # (1) CRBA: composite bodies j..5 about their own centre of mass, wrist to base.
        D = mat66()
        Mc = zero
        gc = vec3()
        Ic = mat33()
        for jj in range(6):
            j = 5 - jj
            if j == 5:
                Mc = M[j]
                gc = C[j]
                Ic = get_I(Iw, j)
            else:
                Mc, gc, Ic = merge(M[j], C[j], get_I(Iw, j), Mc, gc, Ic)
            zj = Z[j]
            lin = Mc * wp.cross(zj, gc - P[j])  # linear momentum of the composite for q̇_j = 1
            ang = Ic * zj  # angular momentum about gc
            for i in range(6):  # i <= j; constant bounds so Warp unrolls every loop (registers on GPU)
                if i <= j:
                    Dij = wp.dot(Z[i], ang + wp.cross(gc - P[i], lin))
                    D[i, j] = Dij
                    D[j, i] = Dij
        # (2) Newton–Euler with q̈ = 0: body forces f_j (at the CoM) and moments n_j (about the CoM).
        F = mat63()
        N = mat63()
        om = vec3()
        omd = vec3()
        ap = vec3()  # acceleration of the axis point p_j
        for j in range(6):
            zq = Z[j] * qd[j]
            if j > 0:
                r = P[j] - P[j - 1]
                ap = ap + wp.cross(omd, r) + wp.cross(om, wp.cross(om, r))
            omd = omd + wp.cross(om, zq)
            om = om + zq
            Ij = get_I(Iw, j)
            rc = C[j] - P[j]
            ac = ap + wp.cross(omd, rc) + wp.cross(om, wp.cross(om, rc))
            F[j] = M[j] * ac
            N[j] = Ij * omd + wp.cross(om, Ij * om)
        # Backward: force and moment (about p_j) transmitted through joint j; tau = Jᵀ F.
        f_tcp = vec3(wrench[0], wrench[1], wrench[2])
        t_tcp = vec3(wrench[3], wrench[4], wrench[5])
        bias = vec6()
        tau = vec6()
        fs = vec3()
        ns = vec3()
        for jj in range(6):
            j = 5 - jj
            if j < 5:
                ns = ns + wp.cross(P[j + 1] - P[j], fs)
            ns = ns + N[j] + wp.cross(C[j] - P[j], F[j])
            fs = fs + F[j]
            bias[j] = wp.dot(Z[j], ns)
            tau[j] = wp.dot(Z[j], t_tcp + wp.cross(p_tcp - P[j], f_tcp))
        return D, bias, tau

    @wp.func
    def chol_solve(D: mat66, rhs: vec6):
        # D = L Lᵀ (written out; D is SPD by construction), then forward/back substitution.
        L = mat66()
        for j in range(6):
            s = D[j, j]
            for k in range(6):
                if k < j:
                    s -= L[j, k] * L[j, k]
            d = wp.sqrt(s)
            L[j, j] = d
            for i in range(6):
                if i > j:
                    s2 = D[i, j]
                    for k in range(6):
                        if k < j:
                            s2 -= L[i, k] * L[j, k]
                    L[i, j] = s2 / d
        y = rhs
        for i in range(6):
            s3 = y[i]
            for k in range(6):
                if k < i:
                    s3 -= L[i, k] * y[k]
            y[i] = s3 / L[i, i]
        for ii in range(6):
            i = 5 - ii
            s4 = y[i]
            for k in range(6):
                if k > i:
                    s4 -= L[k, i] * y[k]
            y[i] = s4 / L[i, i]
        return y

    link_step = _kinematics_funcs(precision).link_step

    @wp.struct
    class Bodies:
        link_mass: wp.array(dtype=scalar)  # link_1 … link_6, at their frame origins' offsets link_com
        link_com: wp.array(dtype=vec3)
        link_inertia: wp.array(dtype=mat33)
        ee_com: wp.array(dtype=vec3)  # the end effector's centre of mass in tcp axes (1,)

    @wp.func
    def accelerations(
        Z: mat63,
        P: mat63,
        M: vec6,
        C: mat63,
        Iw: mat69,
        p_tcp: vec3,
        qd_in: wp.array2d(dtype=scalar),
        wrench_in: wp.array2d(dtype=scalar),
        w: int,
    ):
        qd = vec6()
        wr = vec6()
        for i in range(6):
            qd[i] = qd_in[w, i]
            wr[i] = wrench_in[w, i]
        D, bias, tau = terms(Z, P, M, C, Iw, p_tcp, qd, wr)
        return chol_solve(D, tau - bias), D, bias

    @wp.func
    def chain(
        joint_origin: wp.array(dtype=mat44),
        joint_axis: wp.array(dtype=vec3),
        fixed_chain: wp.array(dtype=mat44),
        b: Bodies,
        q: vec6,
    ):
        # The FK walk with the bodies of the links: (Z, P, C, M, Iw, T_link6, T_tcp), body 5 without the tool.
        Z = mat63()
        P = mat63()
        C = mat63()
        M = vec6()
        Iw = mat69()
        T = wp.identity(n=4, dtype=scalar)
        T6 = T
        for j in range(6):
            T = link_step(T, joint_origin[j], joint_axis[j], q[j])
            R = rot(T)
            Z[j] = R * joint_axis[j]
            P[j] = pos(T)
            m, c, I = world_body(R, pos(T), b.link_mass[j], b.link_com[j], b.link_inertia[j])  # noqa: E741
            M[j] = m
            C[j] = c
            Iw = put_I(Iw, j, I)
            T6 = T
        for kk in range(4):
            T = T * fixed_chain[kk]
        return Z, P, C, M, Iw, T6, T

    @wp.func
    def with_tool(M: vec6, C: mat63, Iw: mat69, T6: mat44, T: mat44, b: Bodies, ee_mass: scalar, ee_inertia: mat33):
        # Body 5 = link_6 + the end effector welded to it (tcp pose T).
        me, ce, Ie = world_body(rot(T), pos(T), ee_mass, b.ee_com[0], ee_inertia)
        m5, c5, I5 = world_body(rot(T6), pos(T6), b.link_mass[5], b.link_com[5], b.link_inertia[5])
        m5, c5, I5 = merge(m5, c5, I5, me, ce, Ie)
        M5 = M
        C5 = C
        M5[5] = m5
        C5[5] = c5
        return M5, C5, put_I(Iw, 5, I5)

    return SimpleNamespace(
        scalar=scalar, vec3=vec3, vec6=vec6, mat33=mat33, mat44=mat44, mat63=mat63, mat66=mat66, mat69=mat69,
        rot=rot, pos=pos, merge=merge, world_body=world_body, get_I=get_I, put_I=put_I, terms=terms,
        chol_solve=chol_solve, chain=chain, with_tool=with_tool, Bodies=Bodies, accelerations=accelerations,
    )  # fmt: skip


@cache
def _fd_kernel(precision: str, with_terms: bool):
    """FD kernel on prepared link frames for ``float32``/``float64``; ``with_terms`` also writes ``D`` and ``C q̇``."""
    wp = warp_module()
    f = _fd_funcs(precision)
    scalar, vec3, vec6, mat33, mat44, mat63, mat66, mat69 = (
        f.scalar, f.vec3, f.vec6, f.mat33, f.mat44, f.mat63, f.mat66, f.mat69,
    )  # fmt: skip
    rot, pos, world_body, put_I, with_tool, accelerations, Bodies = (
        f.rot, f.pos, f.world_body, f.put_I, f.with_tool, f.accelerations, f.Bodies,
    )  # fmt: skip

    def forward_dynamics(
        # Model:
        joint_axis: wp.array(dtype=vec3),
        bodies: Bodies,
        # Data in:
        frames_in: wp.array2d(dtype=mat44),
        qd_in: wp.array2d(dtype=scalar),
        wrench_in: wp.array2d(dtype=scalar),
        ee_mass_in: wp.array(dtype=scalar),
        ee_inertia_in: wp.array(dtype=mat33),
        ee_per_world: int,
        # Data out:
        qdd_out: wp.array2d(dtype=scalar),
        mass_out: wp.array(dtype=mat66),
        bias_out: wp.array2d(dtype=scalar),
    ):
        w = wp.tid()
        Z = mat63()
        P = mat63()
        C = mat63()
        M = vec6()
        Iw = mat69()
        for j in range(6):
            T = frames_in[w, j + 1]
            R = rot(T)
            Z[j] = R * joint_axis[j]
            P[j] = pos(T)
            m, c, I = world_body(R, pos(T), bodies.link_mass[j], bodies.link_com[j], bodies.link_inertia[j])  # noqa: E741
            M[j] = m
            C[j] = c
            Iw = put_I(Iw, j, I)
        e = w * ee_per_world
        M, C, Iw = with_tool(M, C, Iw, frames_in[w, 6], frames_in[w, _TCP], bodies, ee_mass_in[e], ee_inertia_in[e])
        qdd, D, bias = accelerations(Z, P, M, C, Iw, pos(frames_in[w, _TCP]), qd_in, wrench_in, w)
        for i in range(6):
            qdd_out[w, i] = qdd[i]
            if wp.static(with_terms):
                bias_out[w, i] = bias[i]
        if wp.static(with_terms):
            mass_out[w] = D

    name = f"forward_dynamics_{precision}{'_terms' if with_terms else ''}"
    forward_dynamics.__name__ = name
    forward_dynamics.__qualname__ = name
    types = {"vec3": vec3, "mat33": mat33, "mat44": mat44, "mat66": mat66}
    return wp.kernel(forward_dynamics, module="unique", enable_backward=False), types


@cache
def _fk_fd_kernel(precision: str):
    """``q̈ = f_FD(q, q̇, F)`` with the FK fused in (no link frames in memory): the public path's kernel."""
    wp = warp_module()
    f = _fd_funcs(precision)
    scalar, vec3, vec6, mat33, mat44 = f.scalar, f.vec3, f.vec6, f.mat33, f.mat44
    pos, chain, with_tool, accelerations, Bodies = f.pos, f.chain, f.with_tool, f.accelerations, f.Bodies

    def fk_forward_dynamics(
        # Model:
        joint_origin: wp.array(dtype=mat44),
        joint_axis: wp.array(dtype=vec3),
        fixed_chain: wp.array(dtype=mat44),
        bodies: Bodies,
        # Data in:
        q_in: wp.array2d(dtype=scalar),
        qd_in: wp.array2d(dtype=scalar),
        wrench_in: wp.array2d(dtype=scalar),
        ee_mass_in: wp.array(dtype=scalar),
        ee_inertia_in: wp.array(dtype=mat33),
        ee_per_world: int,
        # Data out:
        qdd_out: wp.array2d(dtype=scalar),
    ):
        w = wp.tid()
        q = vec6()
        for i in range(6):
            q[i] = q_in[w, i]
        Z, P, C, M, Iw, T6, T = chain(joint_origin, joint_axis, fixed_chain, bodies, q)
        e = w * ee_per_world
        M, C, Iw = with_tool(M, C, Iw, T6, T, bodies, ee_mass_in[e], ee_inertia_in[e])
        qdd, _D, _bias = accelerations(Z, P, M, C, Iw, pos(T), qd_in, wrench_in, w)
        for i in range(6):
            qdd_out[w, i] = qdd[i]

    name = f"fk_forward_dynamics_{precision}"
    fk_forward_dynamics.__name__ = name
    fk_forward_dynamics.__qualname__ = name
    return wp.kernel(fk_forward_dynamics, module="unique", enable_backward=False)


def _kinematics_funcs(precision: str):
    from cfw_learn import Kinematics

    return Kinematics.warp_funcs(precision)


def _inertia33(value, name: str) -> np.ndarray:
    """A 3×3 inertia from a scalar (isotropic), 3 diagonal entries or a 3×3 matrix; checked SPD."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = np.eye(3) * float(a)
    elif a.shape == (3,):
        a = np.diag(a)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be a finite scalar, (3,) diagonal or (3, 3) matrix, got {np.shape(value)}")
    if not np.allclose(a, a.T, atol=1e-12) or np.linalg.eigvalsh(a).min() <= 0:
        raise ValueError(f"{name} must be symmetric positive definite (kg·m²), got {a.tolist()}")
    return a


def virtual_model(
    model: RobotModel,
    ee_mass: float = 5.0,
    ee_inertia=0.05,
    link_mass: float = DEFAULT_LINK_MASS,
    link_inertia: float = DEFAULT_LINK_INERTIA,
) -> RobotModel:
    """The concentrated-mass model of §3.2.2 as a :class:`~cfw_learn.RobotModel` (same kinematics).

    Args:
        model: The real arm (kinematics and tool geometry are kept).
        ee_mass: End-effector mass ``m`` of ``I_r`` (kg), centre of mass at the tcp.
        ee_inertia: End-effector rotational inertia about the tcp in tcp axes (kg·m²): scalar, ``(3,)``
            diagonal or ``(3, 3)``.
        link_mass: Mass of each of link_1 … link_6 at its frame origin (kg, > 0).
        link_inertia: Isotropic rotational inertia of each link (kg·m², > 0).

    Returns:
        A copy of ``model`` whose link inertials are the small link masses and whose tool inertial is the
        virtual end effector (expressed in the ``ft_sensor`` frame, as :class:`~cfw_learn.Tool` expects).

    Raises:
        ValueError: a mass or inertia is not finite and positive.
    """
    for name, v in (("ee_mass", ee_mass), ("link_mass", link_mass), ("link_inertia", link_inertia)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v}")
    I_tcp = _inertia33(ee_inertia, "ee_inertia")
    T_ft_tcp = model.tool.T_ft_tcp
    R = T_ft_tcp[:3, :3]
    I_ft = R @ I_tcp @ R.T
    ee = Inertial(float(ee_mass), tuple(T_ft_tcp[:3, 3].tolist()), tuple(tuple(r) for r in I_ft.tolist()))
    link = Inertial(float(link_mass), (0.0, 0.0, 0.0), tuple(tuple(r) for r in (np.eye(3) * link_inertia).tolist()))
    inertials = dict(model.inertials)
    for name in list(inertials)[1:]:  # link_1 … link_6 (base_link is fixed)
        inertials[name] = link
    tool = Tool(f"{model.tool.name}_virtual", ee, model.tool.tcp_xyz, model.tool.tcp_rpy, model.tool.capsule)
    return dataclasses.replace(model, inertials=inertials, tool=tool)


class ForwardDynamics:
    """``q̈ = f_FD(model, q, q̇, F)`` for a batch of worlds on one device (Warp kernel, float32/float64).

    Args:
        model: The dynamic model; usually :func:`virtual_model` of the arm. Link inertials come from
            ``model.inertials`` (link_1 … link_6), the end effector from ``model.tool.inertial``.
        device: ``auto|cpu|cuda[:N]`` or a resolved :class:`~cfw_learn.Device`.
        dtype: ``torch.float64`` (default) or ``torch.float32``: the dtype of inputs and results.
        compute_dtype: Precision of the FK and FD kernels (default ``float64`` for either ``dtype``): with
            ``dtype=float32`` the tensors at the interface are float32 and ``q̈`` keeps float64 accuracy
            (within 1e-5 relative of MuJoCo, tested). ``compute_dtype=float32`` is the opt-in speed mode:
            pure float32 arithmetic loses up to about ``cond(D)·2⁻²⁴`` in ``q̈``, and ``cond(D)`` reaches ~1e6
            near singular poses with the default small link inertias (median ~3e3), so it cannot meet 1e-5
            there (measured max 1e-2, median below 1e-5).

    Attributes:
        kinematics: The :class:`~cfw_learn.Kinematics` that provides the link frames.
        ee_mass: Default end-effector mass (kg) from the model's tool.
        ee_inertia: Default end-effector inertia ``(3, 3)`` about its CoM in tcp axes (kg·m²).
    """

    def __init__(
        self,
        model: RobotModel,
        device: str | Device | None = "cpu",
        dtype: torch.dtype = torch.float64,
        compute_dtype: torch.dtype | None = None,
    ):
        compute_dtype = torch.float64 if compute_dtype is None else compute_dtype
        for name, dt in (("dtype", dtype), ("compute_dtype", compute_dtype)):
            if dt not in _DTYPES:
                raise ValueError(f"{name} must be torch.float32 or torch.float64, got {dt}")
        self.model = model
        self.device = resolve_device(device)
        self.dtype = dtype
        self.compute_dtype = compute_dtype
        self.kinematics = Kinematics(model, self.device, compute_dtype)
        wp = warp_module()
        self._precision = _DTYPES[compute_dtype]
        _, t = _fd_kernel(self._precision, False)
        self._types = t
        np_dt = np.float32 if compute_dtype == torch.float32 else np.float64
        links = [model.inertials[n] for n in list(model.inertials)[1:7]]
        if len(links) != 6:
            raise ValueError(f"model.inertials must hold base_link and 6 links, got {list(model.inertials)}")
        dev = self.device.warp
        self._axis = wp.array(np.array([j.axis for j in model.joints], np_dt), dtype=t["vec3"], device=dev)
        self._link_mass = wp.array(np.array([i.mass for i in links], np_dt), device=dev)
        self._link_com = wp.array(np.array([i.com for i in links], np_dt), dtype=t["vec3"], device=dev)
        self._link_inertia = wp.array(np.stack([i.I for i in links]).astype(np_dt), dtype=t["mat33"], device=dev)
        # End effector: the tool inertial re-expressed in the tcp frame.
        T_tcp_ft = np.linalg.inv(model.tool.T_ft_tcp)
        ti = model.tool.inertial
        com_tcp = (T_tcp_ft @ np.r_[np.asarray(ti.com, float), 1.0])[:3]
        self.ee_mass = float(ti.mass)
        self.ee_inertia = T_tcp_ft[:3, :3] @ ti.I @ T_tcp_ft[:3, :3].T
        self._ee_com = wp.array(com_tcp[None].astype(np_dt), dtype=t["vec3"], device=dev)
        self.bodies = _fd_funcs(self._precision).Bodies()  # the model's inertials, one kernel argument
        self.bodies.link_mass, self.bodies.link_com = self._link_mass, self._link_com
        self.bodies.link_inertia, self.bodies.ee_com = self._link_inertia, self._ee_com
        self._ee_default = (
            torch.tensor([self.ee_mass], dtype=compute_dtype, device=self.device.torch),
            torch.as_tensor(self.ee_inertia[None], dtype=compute_dtype, device=self.device.torch).contiguous(),
        )
        self._empty_mass = wp.zeros(0, dtype=t["mat66"], device=dev)
        self._empty_bias = wp.zeros((0, 6), dtype=wp.float32 if np_dt == np.float32 else wp.float64, device=dev)
        log.debug(
            "ForwardDynamics on %s (%s compute): link masses %s kg", dev, self._precision, [i.mass for i in links]
        )

    # -- helpers -----------------------------------------------------------------------------------
    def _tensor(self, x, name: str, shape: tuple[int, ...], B: int, validate: bool = True) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            t = x.detach()
        else:
            try:
                t = torch.as_tensor(np.asarray(x, dtype=np.float64))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{name} must be a numeric array of shape (B, {', '.join(map(str, shape))})") from e
        if t.ndim == len(shape) and B >= 0:
            t = t.expand(B, *shape)
        if B >= 0 and tuple(t.shape) != (B, *shape):
            want = f"({B}, {', '.join(map(str, shape))})"
            raise ValueError(f"{name} must have shape {want} (or {shape} to broadcast), got {tuple(t.shape)}")
        t = t.to(device=self.device.torch, dtype=self.compute_dtype)
        if validate and not bool(torch.isfinite(t).all()):
            bad = torch.nonzero(~torch.isfinite(t))[0].tolist()
            raise ValueError(f"{name} must be finite; {name}{bad} = {t[tuple(bad)].item()}")
        return t.contiguous()

    def _ee(self, B: int, ee_mass, ee_inertia, validate: bool) -> tuple[torch.Tensor, torch.Tensor, int]:
        """``(mass (B,) | (1,), inertia (B, 3, 3) | (1, 3, 3), per_world)``: the model's one when ``None``."""
        if ee_mass is None and ee_inertia is None:
            return self._ee_default[0], self._ee_default[1], 0
        m, I = self.ee_tensors(B, ee_mass, ee_inertia, validate)  # noqa: E741
        return m, I, 1

    def ee_tensors(self, B: int, ee_mass=None, ee_inertia=None, validate: bool = True):
        """Per-world end-effector mass ``(B,)`` and inertia ``(B, 3, 3)`` (model defaults where ``None``).

        Raises:
            ValueError: (with ``validate``) non-finite values, a mass <= 0 or an inertia that is not symmetric
                positive definite (Sylvester's criterion on the leading minors).
        """
        m = self._tensor(self.ee_mass if ee_mass is None else ee_mass, "ee_mass", (), B, validate)
        I = self._tensor(self.ee_inertia if ee_inertia is None else ee_inertia, "ee_inertia", (3, 3), B, validate)  # noqa: E741
        if validate:
            if bool((m <= 0).any()):
                raise ValueError(f"ee_mass must be > 0 kg, got min {m.min().item()}")
            if not _spd3(I):
                raise ValueError("ee_inertia must be symmetric positive definite (kg·m²) in every world")
        return m, I

    # -- API ---------------------------------------------------------------------------------------
    def __call__(self, q, qd, wrench, ee_mass=None, ee_inertia=None, validate: bool = True) -> torch.Tensor:
        """Joint accelerations ``(B, 6)`` (rad/s²): one fused FK + FD kernel (no link frames in memory).

        Args:
            q: Joint positions ``(B, 6)`` (rad).
            qd: Joint velocities ``(B, 6)`` (rad/s).
            wrench: ``F = [f; τ]`` ``(B, 6)`` at the tcp, base-frame components (N, N·m).
            ee_mass: Optional per-world end-effector mass ``(B,)`` or scalar (kg).
            ee_inertia: Optional per-world end-effector inertia ``(B, 3, 3)`` or ``(3, 3)`` (tcp axes).
            validate: Check shapes and values (one host synchronization per input on CUDA). ``False`` keeps the
                shape checks and skips the value checks: the caller guarantees finite inputs (e.g. inside a
                captured CUDA graph).

        Raises:
            ValueError: wrong shapes, non-finite values or non-positive masses (with ``validate``).
        """
        qt, single = self._q(q, validate)
        B = qt.shape[0]
        qd_t = self._tensor(_batched(qd, single), "qd", (6,), B, validate)
        w_t = self._tensor(_batched(wrench, single), "wrench", (6,), B, validate)
        m, I, per_world = self._ee(B, ee_mass, ee_inertia, validate)  # noqa: E741
        qdd = torch.empty((B, 6), dtype=self.compute_dtype, device=self.device.torch)
        if B:
            wp = warp_module()
            t = self._types
            origin, axis, fixed = self.kinematics.warp_arrays
            wp.launch(
                _fk_fd_kernel(self._precision),
                dim=B,
                inputs=[origin, axis, fixed, self.bodies, _arr(qt), _arr(qd_t), _arr(w_t), _arr(m), _arr(I, t["mat33"]),
                        per_world],
                outputs=[_arr(qdd)],
                device=self.device.warp,
            )  # fmt: skip
        qdd = qdd.to(self.dtype)
        return qdd[0] if single else qdd

    def terms(self, q, qd, wrench, ee_mass=None, ee_inertia=None, with_terms: bool = True):
        """``(q̈, D, C q̇)``: accelerations ``(B, 6)``, mass matrix ``(B, 6, 6)``, bias torques ``(B, 6)``.

        ``D`` and ``C q̇`` are ``None`` unless ``with_terms``. Arguments as in :meth:`__call__`.
        """
        if not with_terms:
            return self(q, qd, wrench, ee_mass, ee_inertia), None, None
        qt, single = self._q(q, True)
        B = qt.shape[0]
        qd_t = self._tensor(_batched(qd, single), "qd", (6,), B)
        w_t = self._tensor(_batched(wrench, single), "wrench", (6,), B)
        m, I, _ = self._ee(B, ee_mass, ee_inertia, True)  # noqa: E741
        frames = self.kinematics.fk_jacobian(qt, validate=False)[0]
        out = self.from_frames(frames, qd_t, w_t, m, I, with_terms=with_terms)
        out = tuple(None if o is None else o.to(self.dtype) for o in out)
        if single:
            return tuple(None if o is None else o[0] for o in out)
        return out

    def _q(self, q, validate: bool) -> tuple[torch.Tensor, bool]:
        if isinstance(q, torch.Tensor):
            single = q.ndim == 1
            arr = q
        else:
            arr = np.asarray(q, dtype=np.float64)
            single = arr.ndim == 1
        if single:
            arr = arr[None]
        if arr.ndim != 2:
            raise ValueError(f"q must have shape (B, 6) or (6,), got {tuple(arr.shape)}")
        return self._tensor(arr, "q", (6,), arr.shape[0], validate), single

    def from_frames(
        self,
        frames: torch.Tensor,
        qd: torch.Tensor,
        wrench: torch.Tensor,
        ee_mass: torch.Tensor,
        ee_inertia: torch.Tensor,
        out: torch.Tensor | None = None,
        with_terms: bool = False,
    ):
        """The kernel launch on prepared link frames (no validation).

        All tensors contiguous, on this device, in :attr:`compute_dtype`; results are in :attr:`compute_dtype`.

        Args:
            frames: ``T_base_frames`` ``(B, 11, 4, 4)`` from :attr:`kinematics` for the same ``q``.
            qd: Joint velocities ``(B, 6)``.
            wrench: Wrench at the tcp, base axes ``(B, 6)``.
            ee_mass: End-effector mass ``(B,)``, or ``(1,)`` for every world.
            ee_inertia: End-effector inertia about its CoM, tcp axes ``(B, 3, 3)``, or ``(1, 3, 3)``.
            out: Optional ``(B, 6)`` output tensor.
            with_terms: Also return ``D`` ``(B, 6, 6)`` and ``C q̇`` ``(B, 6)``.

        Returns:
            ``(q̈, D, C q̇)`` with ``None`` for the terms unless ``with_terms``.
        """
        wp = warp_module()
        B = frames.shape[0]
        dev = self.device.torch
        cdt = self.compute_dtype
        qdd = torch.empty((B, 6), dtype=cdt, device=dev) if out is None else out
        D = bias = None
        if B == 0:
            return qdd, D, bias
        t = self._types
        if with_terms:
            D = torch.empty((B, 6, 6), dtype=cdt, device=dev)
            bias = torch.empty((B, 6), dtype=cdt, device=dev)
            mass_w, bias_w = _arr(D, t["mat66"]), _arr(bias)
        else:
            mass_w, bias_w = self._empty_mass, self._empty_bias
        kernel, _ = _fd_kernel(self._precision, with_terms)
        per_world = int(ee_mass.shape[0] == B)
        wp.launch(
            kernel,
            dim=B,
            inputs=[
                self._axis,
                self.bodies,
                _arr(frames, t["mat44"]),
                _arr(qd),
                _arr(wrench),
                _arr(ee_mass),
                _arr(ee_inertia, t["mat33"]),
                per_world,
            ],
            outputs=[_arr(qdd), mass_w, bias_w],
            device=self.device.warp,
        )
        return qdd, D, bias


def _arr(x: torch.Tensor, dtype=None):
    """A Warp array descriptor of a torch tensor (no Warp array object: low launch overhead)."""
    return warp_module().from_torch(x, dtype=dtype, return_ctype=True)


def _spd3(I: torch.Tensor) -> bool:  # noqa: E741
    """Whether every ``(…, 3, 3)`` matrix is symmetric positive definite (Sylvester: leading minors > 0)."""
    if not torch.allclose(I, I.mT):
        return False
    a, b, d = I[..., 0, 0], I[..., 0, 1], I[..., 1, 1]
    return bool(((a > 0) & (a * d - b * b > 0) & (torch.linalg.det(I) > 0)).all())


def _batched(x, single: bool):
    if not single:
        return x
    return x[None] if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)[None]


def forward_dynamics(
    model: RobotModel,
    q,
    qd,
    wrench,
    device: str | Device | None = "cpu",
    dtype: torch.dtype = torch.float64,
    compute_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """One-shot ``q̈ = f_FD(model, q, q̇, F)``; build a :class:`ForwardDynamics` once for repeated calls."""
    return ForwardDynamics(model, device, dtype, compute_dtype)(q, qd, wrench)
