"""Streamed synthetic knife data on the device: a family of blades, randomized scenes, a camera model — no host copy.

:class:`KnifeStream` simulates ``B`` worlds of one MuJoCo Warp model whose geometry is set **per world** from a
:class:`KnifeFamily` (free length, width, thickness, Young's modulus, dot pitch and diameter) through batched model
fields, so one batch holds many different knives:

* the blade is the hinge chain of :mod:`knife_net._sim` (``N`` links, stiffness ``E I / ℓ`` per hinge, the
  quasi-static settle with implicit damping), with the links' ``body_pos``, the boxes' ``geom_size``/``geom_pos``,
  ``jnt_stiffness`` and ``dof_damping`` written per world;
* the printed dots are *slots*: each link owns ``KX × NY`` dot geoms; a world's dot grid (pitch ``p``, diameter
  ``d``) is laid out on the undeformed back face, every dot goes to the slot of the link that holds it, and unused
  slots shrink to nothing inside the blade;
* the scene: blade/dot/plaster/clamp colours, plaster smudges over a fraction of the dots, a background plane at a
  random distance, plain or textured (builtin checker / gradient / noise textures with a random tint and scale), up
  to ``n_clutter`` boxes lying on it, a point light, and the mount camera's pose within its mounting tolerance;
* loads are dead tip forces whose tip angles spread over ``[0, phi_max]`` (the law of the datasets,
  drawn on the device); the settle runs a fixed number of steps (no host synchronization) and the labels are the
  simulator's tip pose;
* each settled state is rendered ``frames_per_state`` times, the scene and camera redrawn per frame; then a sensor
  model on the device (defocus blur, motion blur, exposure gain/offset/gamma, Gaussian noise, 8-bit
  quantization), and optionally :class:`knife_net.DevicePreprocess` (the runtime's exact preprocessing) straight
  into the network input.

Every draw comes from one ``torch.Generator`` on the device, seeded per batch as ``(seed, batch index)``, so a
stream is reproducible on a device (CPU and CUDA draw different numbers). Ranges are ``(lo, hi)`` uniform draws or
``(lo, a, b, hi)``: uniform over ``[lo, a] ∪ [b, hi]`` — the shells that out-of-distribution profiles use, so they
never overlap the training ranges (:func:`stream_profile`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any

import mujoco
import numpy as np
import torch

from cfw_learn import check, resolve_device, warp_module

from ._preprocess import PreprocessParams
from ._preprocess_device import DevicePreprocess
from ._sim import (
    _BACKGROUND_Z,
    _CLAMP_LEN,
    _CLAMP_TOP,
    _RELAX,
    _STEP_DT,
    CameraParams,
    KnifeParams,
    _alpha_max_table,
    _mj_cam_quat,
    _pack_kernel,
)
from ._stream_profiles import KnifeFamily, StreamProfile, _draw, _range_hi, stream_profile

log = logging.getLogger(__name__)

__all__ = ["KnifeStream"]

# ------------------------------------------------------------------------------------------------ the template
_N_TEXTURES = 4
_DOT_H = 2e-6  # m, dots stand this proud of the back face
_HIDE = 1e-7  # m, size of an unused slot (inside the blade)


@dataclasses.dataclass(frozen=True)
class _Slots:
    """Dot-slot layout of the template: ``KX`` slots along x and ``NY`` across, per link (link 0 = clamp side)."""

    kx: int
    ny: int
    nx: int  # most dots along the blade

    @classmethod
    def for_families(cls, families: list[KnifeFamily]) -> _Slots:
        kx = ny = nx = 1
        for f in families:
            L_max, p_min = _range_hi(f.length_mm), float(f.dot_pitch_mm[0])
            ell_max = L_max / f.n_segments
            kx = max(kx, int(math.floor(ell_max / p_min)) + 1)
            ny = max(ny, int(math.floor(_range_hi(f.width_mm) / p_min)) + 1)
            nx = max(nx, int(math.ceil(L_max / p_min)) + 1)
        return cls(kx, ny, nx)


def build_template_mjcf(family: KnifeFamily, camera: CameraParams, slots: _Slots, n_clutter: int) -> str:
    """MJCF of the family's template: the nominal blade chain, ``(N + 1)·KX·NY`` dot slots, clutter, textures.

    Geom names ``clamp``, ``blade_root``, ``blade_<j>``, ``background``, plus
    ``dot_<j>_<k>`` (slot ``k`` of link ``j``) and ``clutter_<i>``; materials ``bgmat_<i>``.
    """
    knife = family.nominal()
    N = family.n_segments
    L, b, t = knife.length_mm * 1e-3, knife.width_mm * 1e-3, knife.thickness_mm * 1e-3
    ell = L / N
    k = knife.ei_nm2 / ell
    damping = k * _STEP_DT / _RELAX
    gattr = 'contype="0" conaffinity="0"'
    n_slot = slots.kx * slots.ny

    def dots(j: int) -> str:
        return "\n".join(
            f'<geom name="dot_{j}_{s}" type="cylinder" size="{_HIDE} {_HIDE}" pos="0 0 0" rgba="0 0 0 1" '
            f'mass="0" {gattr}/>'
            for s in range(n_slot)
        )

    def link(j: int) -> str:
        x1x0 = ell if j < N else 0.5 * ell
        half = 0.5 * (x1x0 + 0.5 * t)
        child = (
            link(j + 1)
            if j < N
            else f'<body name="tip" pos="{0.5 * ell:.6g} 0 0"><inertial pos="0 0 0" mass="1e-6" '
            'diaginertia="1e-12 1e-12 1e-12"/></body>'
        )
        return (
            f'<body name="seg_{j}" pos="{(0.5 * ell if j == 1 else ell):.6g} 0 0">\n'
            f'<joint name="hinge_{j}" type="hinge" axis="0 -1 0" stiffness="{k:.9g}" damping="{damping:.9g}"/>\n'
            f'<geom name="blade_{j}" type="box" size="{half:.6g} {0.5 * b:.6g} {0.5 * t:.6g}" '
            f'pos="{x1x0 - half:.6g} 0 0" rgba="0.7 0.7 0.7 1" density="7850" {gattr}/>\n'
            f"{dots(j)}\n{child}\n</body>"
        )

    T = camera.T_mount_cam()
    cq, cp = _mj_cam_quat(T), T[:3, 3]
    W, H = camera.width, camera.height
    Kc = camera.intrinsics()
    clutter = "\n".join(
        f'<geom name="clutter_{i}" type="box" size="{_HIDE} {_HIDE} {_HIDE}" pos="0 0 -1" rgba="0.5 0.5 0.5 1" '
        f"{gattr}/>"
        for i in range(n_clutter)
    )
    builtin = [
        ("checker", 'rgb1="1 1 1" rgb2="0.45 0.45 0.45"'),
        ("gradient", 'rgb1="1 1 1" rgb2="0.3 0.3 0.3"'),
        ("flat", 'rgb1="0.8 0.8 0.8" mark="random" random="0.25" markrgb="0.3 0.3 0.3"'),
        ("checker", 'rgb1="0.9 0.9 0.9" rgb2="0.6 0.6 0.6" mark="edge" markrgb="0.2 0.2 0.2"'),
    ][:_N_TEXTURES]
    assets = "\n".join(
        f'<texture name="bgtex_{i}" type="2d" builtin="{kind}" {attrs} width="64" height="64"/>\n'
        f'<material name="bgmat_{i}" texture="bgtex_{i}" texrepeat="4 4" texuniform="true"/>'
        for i, (kind, attrs) in enumerate(builtin)
    )
    root_half = 0.25 * ell
    return f"""<mujoco model="knife_family">
  <compiler angle="radian"/>
  <option timestep="{_STEP_DT}" integrator="Euler" gravity="0 0 0" iterations="1" ls_iterations="1">
    <flag contact="disable" gravity="disable" constraint="disable" warmstart="disable"/>
  </option>
  <visual><map znear="0.01" zfar="5"/></visual>
  <asset>
{assets}
  </asset>
  <worldbody>
    <light name="key" pos="0.05 0.12 0.25" dir="0 -0.4 -1" directional="false" diffuse="0.7 0.7 0.7"
      ambient="0.25 0.25 0.25" specular="0.1 0.1 0.1" castshadow="false"/>
    <camera name="mount_cam" pos="{cp[0]:.6g} {cp[1]:.6g} {cp[2]:.6g}"
      quat="{cq[0]:.9g} {cq[1]:.9g} {cq[2]:.9g} {cq[3]:.9g}"
      resolution="{W} {H}" sensorsize="{W} {H}" focal="{Kc[0, 0]:.9g} {Kc[1, 1]:.9g}"
      principal="{0.5 * W - Kc[0, 2] - 0.5:.9g} {0.5 * H - Kc[1, 2] - 0.5:.9g}"/>
    <geom name="background" type="box" size="0.5 0.5 0.005" pos="0.05 0 {_BACKGROUND_Z - 0.005}"
      rgba="0.45 0.42 0.38 1" {gattr}/>
    {clutter}
    <geom name="clamp" type="box" size="{0.5 * _CLAMP_LEN} {0.5 * b + 0.005} {0.5 * (_CLAMP_TOP + 0.01)}"
      pos="{-0.5 * _CLAMP_LEN} 0 {0.5 * (_CLAMP_TOP - 0.01)}" rgba="0.15 0.15 0.17 1" {gattr}/>
    <geom name="blade_root" type="box" size="{root_half + 0.5 * t} {0.5 * b} {0.5 * t}" pos="{root_half} 0 0"
      rgba="0.7 0.7 0.7 1" {gattr}/>
    {dots(0)}
    {link(1)}
  </worldbody>
</mujoco>"""


_BATCHED = (
    "body_pos",
    "jnt_stiffness",
    "dof_damping",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "geom_rgba",
    "geom_matid",
    "mat_rgba",
    "mat_texrepeat",
    "light_pos",
    "light_dir",
    "light_diffuse",
    "light_ambient",
    "cam_pos",
    "cam_quat",
)


class KnifeStream:
    """Batches of simulated knife frames and labels on the device (see the module docstring).

    Args:
        profile: a :class:`StreamProfile` or a profile name (:func:`stream_profile`).
        camera: the mount camera (its nominal pose; the scene adds the mounting tolerance).
        batch: worlds ``B`` simulated together; a call of :meth:`next` returns ``B · frames_per_state`` frames.
        frames_per_state: renders of each settled state (scene and camera redrawn).
        device: ``cpu``/``cuda``/``auto``/``None`` (:func:`cfw_learn.resolve_device`).
        seed: base seed; batch ``k`` draws from ``torch.Generator`` seeded ``seed · 2**20 + k``.
        preprocess: if given, :meth:`next` also returns the network input (``DevicePreprocess`` on the frames).
        settle_steps: fixed quasi-static steps per state (32: labels within 2e-5 mm of a 200-step settle at
            the extreme force tilts).
        n_clutter: clutter boxes in the template (the scene draws how many show).
        extra_families: further families whose geometry the template must hold (e.g. an OOD profile's), so that
            :meth:`set_profile` can switch to them.
    """

    def __init__(
        self,
        profile: StreamProfile | str = "train",
        camera: CameraParams | None = None,
        batch: int = 256,
        frames_per_state: int = 1,
        device: str | None = None,
        seed: int = 0,
        preprocess: PreprocessParams | None = None,
        settle_steps: int = 32,
        n_clutter: int = 6,
        extra_families: list[KnifeFamily] | None = None,
    ) -> None:
        self._wp = wp = warp_module()
        import mujoco_warp as mjw

        self._mjw = mjw
        self.profile = stream_profile(profile) if isinstance(profile, str) else profile
        self.profile.validate()
        self.camera = camera or CameraParams()
        self.camera.validate()
        check(isinstance(batch, int) and batch >= 1, "batch", batch, "an int >= 1")
        check(isinstance(frames_per_state, int) and frames_per_state >= 1, "frames_per_state", frames_per_state, ">= 1")
        check(isinstance(settle_steps, int) and settle_steps >= 4, "settle_steps", settle_steps, "an int >= 4")
        check(isinstance(seed, int) and seed >= 0, "seed", seed, "an int >= 0")
        check(isinstance(n_clutter, int) and 0 <= n_clutter <= 32, "n_clutter", n_clutter, "an int in [0, 32]")
        self.B, self.F, self.seed, self.settle_steps = batch, frames_per_state, seed, settle_steps
        self.n_clutter = n_clutter
        self.device = resolve_device(device)
        self.tdev = self.device.torch
        fams = [self.profile.family, *(extra_families or [])]
        for f in fams:
            f.validate()
        self.slots = _Slots.for_families(fams)
        self.N = self.profile.family.n_segments
        if any(f.n_segments != self.N for f in fams):
            raise ValueError("all families of one stream must have the same n_segments")
        self.mjm = mujoco.MjModel.from_xml_string(build_template_mjcf(fams[0], self.camera, self.slots, n_clutter))
        self._index_model()
        mjd = mujoco.MjData(self.mjm)
        mujoco.mj_forward(self.mjm, mjd)
        with wp.ScopedDevice(self.device.warp):
            self.m = mjw.put_model(self.mjm, batch_sizes={f: batch for f in _BATCHED})
            self.d = mjw.put_data(self.mjm, mjd, nworld=batch)
            if hasattr(self.m.opt, "warn_overflow"):
                self.m.opt.warn_overflow = 0
            self.rc = mjw.create_render_context(
                self.mjm,
                nworld=batch,
                cam_res=(self.camera.width, self.camera.height),
                render_rgb=True,
                render_depth=True,
                use_textures=True,
                use_shadows=False,
                enable_specular=False,
                enable_emission=False,
                enable_backface_culling=False,
            )
            H, W = self.camera.height, self.camera.width
            self._rgb8 = wp.zeros((batch, H * W * 3), dtype=wp.uint8)
            self._depth16 = wp.zeros((batch, H * W), dtype=wp.uint16)
        t = lambda a: wp.to_torch(a)  # noqa: E731  (zero-copy views of the device arrays)
        self._f = {name: t(getattr(self.m, name)) for name in _BATCHED}
        self._xfrc, self._qpos, self._qvel = t(self.d.xfrc_applied), t(self.d.qpos), t(self.d.qvel)
        self._xpos, self._xquat = t(self.d.xpos), t(self.d.xquat)
        self._rgb_t = t(self._rgb8).view(batch, H, W, 3)
        self._depth_t = t(self._depth16).view(batch, H, W)
        self.gen = torch.Generator(device=self.tdev)
        self.k = 0
        self._graphs: dict[int, Any] = {}
        self.use_graph = True  # replay the settle from a Warp graph on CUDA (off while a caller captures)
        self.preprocess = preprocess
        self._pre = DevicePreprocess(preprocess, H, W).to(self.tdev) if preprocess is not None else None
        betas = tuple(np.linspace(-30.0, 45.0, 6).round(6))
        self._beta_tab = torch.as_tensor(betas, dtype=torch.float64, device=self.tdev)
        self._amax_tab = torch.as_tensor(_alpha_max_table(float(self.profile.phi_max_deg), betas), device=self.tdev)
        self.T_mount_cam = torch.as_tensor(self.camera.T_mount_cam(), dtype=torch.float64, device=self.tdev)
        self.geometry: dict[str, torch.Tensor] = {}
        self.timer: dict[str, float] | None = None
        wp.synchronize_device(self.device.warp)
        self.set_knife(self.profile.family.nominal())

    def _warp(self) -> Any:
        """Scope for Warp/MuJoCo Warp launches: this device and, on CUDA, torch's current stream.

        The model fields are written by torch ops and read by Warp kernels (and the other way round for the
        frames), so both must run on one stream, in order.
        """
        wp = self._wp
        if not self.device.is_cuda:
            return wp.ScopedDevice(self.device.warp)
        # inside a caller's graph capture, joining another stream would break it (CUDA error 905)
        sync = not torch.cuda.is_current_stream_capturing()
        return wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.tdev)), sync_enter=sync)

    # ------------------------------------------------------------------------------------------- set-up
    def _index_model(self) -> None:
        m = self.mjm
        name = lambda t, i: mujoco.mj_id2name(m, t, i) or ""  # noqa: E731
        g = {name(mujoco.mjtObj.mjOBJ_GEOM, i): i for i in range(m.ngeom)}
        b = {name(mujoco.mjtObj.mjOBJ_BODY, i): i for i in range(m.nbody)}
        N, n_slot = self.N, self.slots.kx * self.slots.ny
        dev = self.tdev
        idx = lambda names: torch.as_tensor([g[n] for n in names], dtype=torch.long, device=dev)  # noqa: E731
        self._gid = {
            "blade": idx([f"blade_{j}" for j in range(1, N + 1)]),
            "root": g["blade_root"],
            "clamp": g["clamp"],
            "background": g["background"],
            "dots": idx([f"dot_{j}_{s}" for j in range(N + 1) for s in range(n_slot)]),
            "clutter": idx([f"clutter_{i}" for i in range(self.n_clutter)]),
        }
        self._bid = {"segs": torch.as_tensor([b[f"seg_{j}"] for j in range(1, N + 1)], device=dev), "tip": b["tip"]}
        self.tip_body = b["tip"]

    def set_profile(self, profile: StreamProfile | str) -> None:
        """Switch what the next batches draw (the template must hold its family: ``extra_families``)."""
        p = stream_profile(profile) if isinstance(profile, str) else profile
        p.validate()
        need = _Slots.for_families([p.family])
        if need.kx > self.slots.kx or need.ny > self.slots.ny or need.nx > self.slots.nx:
            raise ValueError(f"profile's family needs dot slots {need}, the template has {self.slots}")
        if p.family.n_segments != self.N:
            raise ValueError(f"profile's n_segments {p.family.n_segments} != the template's {self.N}")
        self.profile = p
        if p.phi_max_deg != float(self._amax_phi):
            betas = tuple(self._beta_tab.tolist())
            self._amax_tab = torch.as_tensor(_alpha_max_table(float(p.phi_max_deg), betas), device=self.tdev)

    @property
    def _amax_phi(self) -> float:
        return self.profile.phi_max_deg

    # ------------------------------------------------------------------------------------------- geometry
    def _draw_geometry(self) -> dict[str, torch.Tensor]:
        f, B, g = self.profile.family, self.B, self.gen
        L, b, t = (_draw(r, (B,), g) for r in (f.length_mm, f.width_mm, f.thickness_mm))
        E = _draw(f.youngs_gpa, (B,), g)
        p = _draw(f.dot_pitch_mm, (B,), g)
        d = _draw(f.dot_frac, (B,), g) * p
        return {"length_mm": L, "width_mm": b, "thickness_mm": t, "youngs_gpa": E, "dot_pitch_mm": p, "dot_mm": d}

    def _apply_geometry(self, geo: dict[str, torch.Tensor]) -> None:
        """Write one knife per world into the batched model fields (blade chain, stiffness, damping, dot grid)."""
        N, B, f = self.N, self.B, self._f
        L, b, t = geo["length_mm"] * 1e-3, geo["width_mm"] * 1e-3, geo["thickness_mm"] * 1e-3
        ell = L / N
        EI = geo["youngs_gpa"] * 1e9 * b * t**3 / 12.0
        k = EI / ell
        f["jnt_stiffness"].copy_(k[:, None].expand(B, N))
        f["dof_damping"].copy_((k * _STEP_DT / _RELAX)[:, None].expand(B, N))
        bp = f["body_pos"]
        segs = self._bid["segs"]
        off = ell[:, None].expand(B, N).clone()
        off[:, 0] = 0.5 * ell
        bp[:, segs, 0] = off.to(bp.dtype)
        bp[:, self._bid["tip"], 0] = (0.5 * ell).to(bp.dtype)
        gs, gp = f["geom_size"], f["geom_pos"]
        span = ell[:, None].expand(B, N).clone()
        span[:, -1] = 0.5 * ell
        half = 0.5 * (span + 0.5 * t[:, None])
        bl = self._gid["blade"]
        gs[:, bl] = torch.stack([half, (0.5 * b)[:, None].expand(B, N), (0.5 * t)[:, None].expand(B, N)], -1).to(
            gs.dtype
        )
        gp[:, bl, 0] = (span - half).to(gp.dtype)
        rh = 0.25 * ell
        gs[:, self._gid["root"]] = torch.stack([rh + 0.5 * t, 0.5 * b, 0.5 * t], -1).to(gs.dtype)
        gp[:, self._gid["root"], 0] = rh.to(gp.dtype)
        gs[:, self._gid["clamp"], 1] = (0.5 * b + 0.005).to(gs.dtype)
        # Dot grid → slots. Dot (ix, iy) at x = (ix + ½)p, y = (iy − (ny − 1)/2)p; link j = round(x/ℓ) owns it.
        sl = self.slots
        p, r = geo["dot_pitch_mm"] * 1e-3, 0.5 * geo["dot_mm"] * 1e-3
        ix = torch.arange(sl.nx, device=self.tdev, dtype=torch.float64)
        x = (ix[None] + 0.5) * p[:, None]  # (B, NX)
        ok_x = x < (L - r - 1e-9)[:, None]
        j = torch.clamp(torch.floor(x / ell[:, None] + 0.5), 0, N).long()
        first = torch.ones_like(j, dtype=torch.bool)
        first[:, 1:] = j[:, 1:] != j[:, :-1]
        ar = torch.arange(sl.nx, device=self.tdev).expand(B, -1)
        start = torch.cummax(torch.where(first, ar, torch.zeros_like(ar)), 1).values
        kx = ar - start
        ny = torch.floor((b - 2 * r) / p + 1e-9).long() + 1  # (B,)
        iy = torch.arange(sl.ny, device=self.tdev)
        y = (iy[None].double() - 0.5 * (ny[:, None].double() - 1)) * p[:, None]  # (B, NY)
        ok = ok_x[:, :, None] & (kx < sl.kx)[:, :, None] & (iy[None, None] < ny[:, None, None])  # (B, NX, NY)
        x0 = torch.where(j == 0, torch.zeros_like(x), (j.double() - 0.5) * ell[:, None])
        slot = (j * sl.kx + kx.clamp_max(sl.kx - 1))[:, :, None] * sl.ny + iy[None, None]  # (B, NX, NY)
        n_tot = (N + 1) * sl.kx * sl.ny
        pos = torch.zeros(B, n_tot, 3, dtype=torch.float64, device=self.tdev)
        size = torch.full((B, n_tot, 3), _HIDE, dtype=torch.float64, device=self.tdev)
        lx = (x - x0)[:, :, None].expand(-1, -1, sl.ny)
        ly = y[:, None, :].expand(-1, sl.nx, -1)
        val = torch.stack([lx, ly, (0.5 * t)[:, None, None].expand_as(lx)], -1)
        flat = torch.where(ok, slot, torch.full_like(slot, n_tot)).reshape(B, -1)  # n_tot = dump slot
        pos_ext = torch.zeros(B, n_tot + 1, 3, dtype=torch.float64, device=self.tdev)
        pos_ext.scatter_(1, flat[..., None].expand(-1, -1, 3), val.reshape(B, -1, 3))
        pos = pos_ext[:, :n_tot]
        used = torch.zeros(B, n_tot + 1, dtype=torch.bool, device=self.tdev)
        used.scatter_(1, flat, True)
        used = used[:, :n_tot]
        size[..., 0] = torch.where(used, r[:, None], _HIDE)
        size[..., 1] = torch.where(used, _DOT_H, _HIDE)
        pos = torch.where(used[..., None], pos, 0.0)
        dots = self._gid["dots"]
        gs[:, dots] = size.to(gs.dtype)
        gp[:, dots] = pos.to(gp.dtype)
        self._dot_used = used
        self._dot_r = r
        self.geometry = geo

    # ------------------------------------------------------------------------------------------- loads, physics
    def _draw_loads(self, geo: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        B, g, pr = self.B, self.gen, self.profile
        beta = _draw(pr.beta_deg, (B,), g)
        amax = _interp(beta, self._beta_tab, self._amax_tab)
        alpha = _draw((0.0, 1.0), (B,), g) * amax
        mu = _draw((-1.0, 1.0), (B,), g) * pr.moment_frac * alpha
        L = geo["length_mm"] * 1e-3
        EI = geo["youngs_gpa"] * 1e9 * (geo["width_mm"] * 1e-3) * (geo["thickness_mm"] * 1e-3) ** 3 / 12.0
        F = alpha * EI / L**2
        br = torch.deg2rad(beta)
        return {
            "fx_n": -F * torch.sin(br),
            "fz_n": F * torch.cos(br),
            "moment_nm": mu * EI / L,
            "alpha": alpha,
            "beta_deg": beta,
            "mu": mu,
        }

    def _settle(self, loads: dict[str, torch.Tensor], steps: int | None = None, warm: bool = False) -> None:
        """Dead tip loads ``fx_n, fz_n, moment_nm`` ``(B,)`` → the quasi-static equilibrium in ``steps`` steps.

        ``warm`` starts from the current state (a load close to the last one needs few steps), else from the
        undeformed blade.
        """
        steps = steps or self.settle_steps
        xf = self._xfrc
        xf.zero_()
        xf[:, self.tip_body, 0] = loads["fx_n"].to(xf.dtype)
        xf[:, self.tip_body, 2] = loads["fz_n"].to(xf.dtype)
        xf[:, self.tip_body, 4] = (-loads["moment_nm"]).to(xf.dtype)
        if not warm:
            self._qpos.zero_()
            self._qvel.zero_()
        wp = self._wp
        graph = self._graphs.get(steps)
        if self.device.is_cuda and self.use_graph and graph is None:
            q0, v0 = self._qpos.clone(), self._qvel.clone()
            with self._warp():
                self._physics(steps)  # load every module first (its result is overwritten below)
            # capture on a side stream (not on torch's legacy default stream), then replay on the current one
            side = torch.cuda.Stream(self.tdev)
            side.wait_stream(torch.cuda.current_stream(self.tdev))
            with wp.ScopedStream(wp.stream_from_torch(side)), wp.ScopedCapture() as cap:
                self._physics(steps)
            torch.cuda.current_stream(self.tdev).wait_stream(side)
            graph = self._graphs[steps] = cap.graph
            self._qpos.copy_(q0)
            self._qvel.copy_(v0)
        with self._warp():
            if graph is not None and self.use_graph:
                wp.capture_launch(graph)
            else:
                self._physics(steps)

    def _physics(self, steps: int) -> None:
        mjw = self._mjw
        for _ in range(steps):
            mjw.step(self.m, self.d)
        mjw.kinematics(self.m, self.d)
        mjw.com_pos(self.m, self.d)

    def labels(self) -> torch.Tensor:
        """``(B, 3)`` float64 ``[dx_mm, dz_mm, dphi_deg]`` of the current state (the tip of the centreline)."""
        p = self._xpos[:, self.tip_body].double()
        q = self._xquat[:, self.tip_body].double()  # w x y z
        w, x, y, z = q.unbind(-1)
        r00 = 1 - 2 * (y * y + z * z)
        r20 = 2 * (x * z - w * y)
        L = self.geometry["length_mm"]
        return torch.stack([L - p[:, 0] * 1e3, p[:, 2] * 1e3, torch.rad2deg(torch.atan2(r20, r00))], -1)

    # ------------------------------------------------------------------------------------------- scene
    def _draw_scene(self) -> dict[str, torch.Tensor]:
        """Draw and write one scene per world (colours, smudges, background, clutter, light, camera)."""
        sc, B, g, f, dev = self.profile.scene, self.B, self.gen, self._f, self.tdev
        u = lambda r, shape=(B,): _draw(r, shape, g)  # noqa: E731
        sym = lambda r, shape=(B,): u(r, shape) * (2 * (torch.rand(shape, generator=g, device=dev) < 0.5) - 1)  # noqa: E731
        rgba = f["geom_rgba"]
        tint = u(sc.tint)
        grey = u(sc.blade_grey)
        blade = (grey[:, None] + tint[:, None] * (2 * torch.rand(B, 3, generator=g, device=dev) - 1)).clamp(0, 1)
        rgba[:, self._gid["blade"], :3] = blade[:, None].to(rgba.dtype)
        rgba[:, self._gid["root"], :3] = blade.to(rgba.dtype)
        contrast = u(sc.dot_contrast)
        dot_col = blade * (1 - contrast[:, None])
        plaster = (
            0.75
            + 0.17 * torch.rand(B, 1, generator=g, device=dev)
            + 0.03 * (2 * torch.rand(B, 3, generator=g, device=dev) - 1)
        ).clamp(0, 1)
        frac = u(sc.smudge_frac)
        hidden = torch.rand(self._dot_used.shape, generator=g, device=dev) < frac[:, None]
        rgba[:, self._gid["dots"], :3] = torch.where(hidden[..., None], plaster[:, None], dot_col[:, None]).to(
            rgba.dtype
        )
        scale = u(sc.dot_scale)
        gs = f["geom_size"]
        r = torch.where(self._dot_used, (self._dot_r * scale)[:, None], _HIDE)
        gs[:, self._gid["dots"], 0] = r.to(gs.dtype)
        rgba[:, self._gid["clamp"], :3] = u(sc.clamp_grey)[:, None].to(rgba.dtype)
        bg = (u(sc.background_grey)[:, None] + 0.05 * (2 * torch.rand(B, 3, generator=g, device=dev) - 1)).clamp(0, 1)
        rgba[:, self._gid["background"], :3] = bg.to(rgba.dtype)
        bgz = -u(sc.background_dist_mm) * 1e-3
        gp = f["geom_pos"]
        gp[:, self._gid["background"], 2] = (bgz - 0.005).to(gp.dtype)
        textured = torch.rand(B, generator=g, device=dev) < sc.texture_prob
        tex = torch.randint(0, _N_TEXTURES, (B,), generator=g, device=dev)
        f["geom_matid"][:, self._gid["background"]] = torch.where(textured, tex, -1).to(f["geom_matid"].dtype)
        mat = f["mat_rgba"]
        mat[:, :, :3] = bg[:, None].to(mat.dtype) * 1.4
        mat[:, :, 3] = 1.0
        rep = u(sc.texture_scale) * 10.0  # repeats per metre with texuniform
        f["mat_texrepeat"][:] = rep[:, None, None].to(f["mat_texrepeat"].dtype)
        # clutter boxes lying on the background, inside the camera's view of it
        nc = self.n_clutter
        if nc:
            cl = self._gid["clutter"]
            count = torch.floor(u(sc.clutter)).clamp(0, nc)
            show = torch.arange(nc, device=dev)[None] < count[:, None]
            half = 0.5e-3 * u(sc.clutter_size_mm, (B, nc, 3))
            half[..., 2] = half[..., 2] * 0.5
            cx = -0.03 + 0.19 * torch.rand(B, nc, generator=g, device=dev)
            cy = -0.08 + 0.16 * torch.rand(B, nc, generator=g, device=dev)
            pos = torch.stack([cx, cy, bgz[:, None] + half[..., 2]], -1)
            gs[:, cl] = torch.where(show[..., None], half, _HIDE).to(gs.dtype)
            away = torch.tensor([0.0, 0.0, -1.0], device=dev, dtype=torch.float64)
            gp[:, cl] = torch.where(show[..., None], pos, away).to(gp.dtype)
            yaw = math.pi * torch.rand(B, nc, generator=g, device=dev)
            quat = torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], -1)
            f["geom_quat"][:, cl] = quat.to(f["geom_quat"].dtype)
            col = torch.rand(B, nc, 3, generator=g, device=dev)
            rgba[:, cl, :3] = col.to(rgba.dtype)
        # light: a point light above the blade, aimed at its centre
        L = self.geometry["length_mm"] * 1e-3
        centre = torch.stack([0.5 * L, torch.zeros_like(L), torch.zeros_like(L)], -1)
        elev = torch.deg2rad(u(sc.light_elevation_deg))
        azim = 2 * math.pi * torch.rand(B, generator=g, device=dev)
        lpos = centre + 0.25 * torch.stack([elev.cos() * azim.cos(), elev.cos() * azim.sin(), elev.sin()], -1)
        flat = torch.tensor([1.0, 1.0, 0.3], device=dev, dtype=torch.float64)
        lpos = lpos + 1e-3 * sym(sc.light_offset_mm, (B, 3)) * flat
        ldir = centre - lpos
        ldir = ldir / ldir.norm(dim=-1, keepdim=True)
        jitter = 1 + tint[:, None] * (2 * torch.rand(B, 3, generator=g, device=dev) - 1)
        diffuse = u(sc.light_diffuse)[:, None] * jitter.clamp(0, 2)
        ambient = u(sc.light_ambient)[:, None].expand(B, 3)
        f["light_pos"][:, 0] = lpos.to(f["light_pos"].dtype)
        f["light_dir"][:, 0] = ldir.to(f["light_dir"].dtype)
        f["light_diffuse"][:, 0] = diffuse.to(f["light_diffuse"].dtype)
        f["light_ambient"][:, 0] = ambient.to(f["light_ambient"].dtype)
        # camera mount pose within the tolerance
        dp = 1e-3 * sym(sc.cam_pos_mm, (B, 3))
        axis = torch.randn(B, 3, generator=g, device=dev, dtype=torch.float64)
        axis = axis / axis.norm(dim=-1, keepdim=True)
        ang = torch.deg2rad(sym(sc.cam_rot_deg))
        Rj = _axis_angle(axis * ang[:, None])
        R = Rj @ self.T_mount_cam[:3, :3]
        pos = self.T_mount_cam[:3, 3] + dp
        f["cam_pos"][:, 0] = pos.to(f["cam_pos"].dtype)
        f["cam_quat"][:, 0] = _mj_cam_quat_t(R).to(f["cam_quat"].dtype)
        with self._warp():
            self._mjw.camlight(self.m, self.d)
        return {
            "blade_grey": grey,
            "dot_contrast": contrast,
            "smudge_frac": frac,
            "textured": textured.double(),
            "light_elev_deg": torch.rad2deg(elev),
            "cam_dx_mm": dp[:, 0] * 1e3,
            "cam_dy_mm": dp[:, 1] * 1e3,
            "cam_dz_mm": dp[:, 2] * 1e3,
            "cam_rot_deg": torch.rad2deg(ang),
            "cam_rx_deg": torch.rad2deg(ang) * axis[:, 0],
            "cam_ry_deg": torch.rad2deg(ang) * axis[:, 1],
            "cam_rz_deg": torch.rad2deg(ang) * axis[:, 2],
            "background_mm": -bgz * 1e3,
        }

    # ------------------------------------------------------------------------------------------- render + sensor
    def _render(self) -> None:
        wp, mjw = self._wp, self._mjw
        with self._warp():
            mjw.refit_bvh(self.m, self.d, self.rc)
            mjw.render(self.m, self.d, self.rc)
            wp.launch(
                _pack_kernel(),
                dim=(self.B, self.camera.height * self.camera.width),
                inputs=[self.rc.rgb_data, self.rc.depth_data, 1e3],
                outputs=[self._rgb8, self._depth16],
            )

    def _sensor(self, rgb: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Camera model on a uint8 ``(B, H, W, 3)`` batch → uint8 (see :class:`SensorParams`)."""
        from ._train import gaussian_blur_batch

        s, B, g, dev = self.profile.sensor, rgb.shape[0], self.gen, self.tdev
        u = lambda r: _draw(r, (B,), g, torch.float32)  # noqa: E731
        x = rgb.permute(0, 3, 1, 2).float() * (1.0 / 255.0)
        defocus, motion = u(s.defocus_px), u(s.motion_px)
        if float(_range_hi(s.defocus_px)) > 0.05:
            x = gaussian_blur_batch(x, defocus)
        if float(_range_hi(s.motion_px)) > 0.05:
            x = _motion_blur(x, motion, 2 * math.pi * torch.rand(B, generator=g, device=dev))
        gain, offset, gamma, noise = u(s.gain), u(s.offset), u(s.gamma), u(s.noise)
        x = (x * gain.view(B, 1, 1, 1) + (offset / 255.0).view(B, 1, 1, 1)).clamp(0, 1) ** gamma.view(B, 1, 1, 1)
        x = x * 255.0 + noise.view(B, 1, 1, 1) * torch.randn(x.shape, generator=g, device=dev)
        out = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
        return out, {
            "defocus_px": defocus,
            "motion_px": motion,
            "gain": gain,
            "offset": offset,
            "gamma": gamma,
            "noise": noise,
        }

    # ------------------------------------------------------------------------------------------- given loads
    def settle(self, force_m: Any, moment_nm: Any = None, steps: int | None = None) -> torch.Tensor:
        """Equilibrium of the current knives under given dead tip loads, from the undeformed blade.

        ``force_m`` ``(B, 2)``: N along ``x_M`` and ``z_M``; ``moment_nm`` ``(B,)``: N·m, positive bends toward
        ``+z_M``. The knives are those last set (the family's nominal knife at construction, :meth:`set_knife`,
        :meth:`begin_episode` or :meth:`next`). Returns :meth:`labels`.
        """
        f = torch.as_tensor(force_m, dtype=torch.float64, device=self.tdev)
        check(tuple(f.shape) == (self.B, 2) and bool(torch.isfinite(f).all()), "force_m", tuple(f.shape),
              f"a finite ({self.B}, 2) array")  # fmt: skip
        mo = torch.zeros(self.B, dtype=torch.float64, device=self.tdev) if moment_nm is None else torch.as_tensor(
            moment_nm, dtype=torch.float64, device=self.tdev)  # fmt: skip
        check(tuple(mo.shape) == (self.B,), "moment_nm", tuple(mo.shape), f"({self.B},)")
        self._settle({"fx_n": f[:, 0], "fz_n": f[:, 1], "moment_nm": mo}, steps=steps)
        return self.labels()

    def set_knife(self, knife: KnifeParams) -> None:
        """Every world's blade is ``knife`` (its geometry, stiffness and dot grid)."""
        knife.validate()
        v = lambda x: torch.full((self.B,), float(x), dtype=torch.float64, device=self.tdev)  # noqa: E731
        self._apply_geometry({"length_mm": v(knife.length_mm), "width_mm": v(knife.width_mm),
                              "thickness_mm": v(knife.thickness_mm), "youngs_gpa": v(knife.youngs_gpa),
                              "dot_pitch_mm": v(knife.dot_pitch_mm), "dot_mm": v(knife.dot_diameter_mm)})  # fmt: skip

    def render(self, scene: bool = True, sensor: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames of the current state: uint8 RGB ``(B, H, W, 3)`` and uint16 depth mm ``(B, H, W)`` (clean).

        ``scene`` draws a new scene (colours, light, camera mount error) from the profile first; ``sensor``
        applies the sensor model to the RGB frames.
        """
        if scene:
            self._draw_scene()
        self._render()
        rgb = self._sensor(self._rgb_t)[0] if sensor else self._rgb_t.clone()
        return rgb, self._depth_t.clone()

    # ------------------------------------------------------------------------------------------- closed-loop use
    def begin_episode(self) -> dict[str, torch.Tensor]:
        """One knife and one scene per world for a closed-loop episode (:meth:`render_loads` then keeps them).

        Draws from batch ``k`` of the seed like :meth:`next`; returns the geometry and scene columns.
        """
        self.gen.manual_seed(self.seed * (1 << 20) + self.k)
        self.k += 1
        geo = self._draw_geometry()
        self._apply_geometry(geo)
        self._qpos.zero_()
        self._qvel.zero_()
        self._episode_frames = 0
        return {**geo, **self._draw_scene()}

    def render_loads(self, force_m: torch.Tensor, warm_steps: int = 8) -> torch.Tensor:
        """Frames ``(B, H, W, 3)`` uint8 on the device of the blade under tip forces ``force_m`` ``(B, 2)``.

        Forces in N along the mount frame's ``x`` and ``z``; the episode's scene; through the sensor model. The
        settle starts from the previous frame's equilibrium (``warm_steps`` steps; the first frame of an episode
        takes the full ``settle_steps``). No host synchronization (capturable with ``use_graph = False``).
        """
        zero = torch.zeros_like(force_m[:, 0])
        loads = {"fx_n": force_m[:, 0], "fz_n": force_m[:, 1], "moment_nm": zero}
        first = getattr(self, "_episode_frames", 0) == 0
        self._settle(loads, steps=None if first else warm_steps, warm=not first)
        self._episode_frames = getattr(self, "_episode_frames", 0) + 1
        self._render()
        return self._sensor(self._rgb_t)[0]

    # ------------------------------------------------------------------------------------------- the stream
    def next(self, depth: bool = False) -> dict[str, Any]:
        """The next ``B · frames_per_state`` frames (state-major: frame ``f`` of state ``i`` is row ``f·B + i``).

        Returns a dict of device tensors: ``frames`` uint8 ``(n, H, W, 3)`` (after the sensor model), ``labels``
        float32 ``(n, 3)`` (mm, mm, deg), ``x`` (network input, when ``preprocess`` was given) float32
        ``(n, 3, S, S)``, ``depth`` uint16 ``(n, H, W)`` mm (clean, when ``depth``), ``state`` int64 ``(n,)`` (the
        index of the state within the stream: ``k·B + i``), ``params``: per-frame columns (geometry, loads,
        scene, sensor) as float64 tensors.
        """
        t = self._tick
        if self.timer is not None:
            t("_start")
        self.gen.manual_seed(self.seed * (1 << 20) + self.k)
        geo = self._draw_geometry()
        self._apply_geometry(geo)
        loads = self._draw_loads(geo)
        t("geometry")
        self._settle(loads)
        labels = self.labels().float()
        t("physics")
        frames, depths, xs, cols = [], [], [], []
        for _ in range(self.F):
            scene = self._draw_scene()
            t("scene")
            self._render()
            t("render")
            img, sens = self._sensor(self._rgb_t)
            frames.append(img)
            if depth:
                depths.append(self._depth_t.clone())
            if self._pre is not None:
                xs.append(self._pre(img))
            t("sensor+preprocess")
            cols.append({**scene, **{k: v.double() for k, v in sens.items()}})
        n = self.B * self.F
        state = (self.k * self.B + torch.arange(self.B, device=self.tdev)).repeat(self.F)
        base = {**geo, **{k: loads[k] for k in ("alpha", "beta_deg", "mu")}}
        params = {k: v.repeat(self.F) for k, v in base.items()}
        params.update({k: torch.cat([c[k] for c in cols]) for k in cols[0]})
        params["frame"] = torch.arange(self.F, device=self.tdev).repeat_interleave(self.B).double()
        out = {
            "frames": torch.cat(frames) if self.F > 1 else frames[0],
            "labels": labels.repeat(self.F, 1),
            "state": state,
            "params": params,
            "n": n,
        }
        if depth:
            out["depth"] = torch.cat(depths)
        if xs:
            out["x"] = torch.cat(xs) if self.F > 1 else xs[0]
        self.k += 1
        return out

    def _tick(self, stage: str) -> None:
        if self.timer is None:
            return
        if self.device.is_cuda:
            torch.cuda.synchronize(self.tdev)
        now = time.perf_counter()
        if stage != "_start":
            self.timer[stage] = self.timer.get(stage, 0.0) + now - self.timer.get("_t", now)
        self.timer["_t"] = now

    def label_ranges(self) -> dict[str, list[float]]:
        """Declared label ranges of this stream (normalization): those of the family's longest knife."""
        from ._streamdata import sim_label_ranges

        L = _range_hi(self.profile.family.length_mm)
        return sim_label_ranges(KnifeParams(length_mm=L), self.profile.phi_max_deg)


# ------------------------------------------------------------------------------------------------ helpers
def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """``np.interp`` on the device (``xp`` ascending, clamped at the ends)."""
    i = torch.searchsorted(xp, x.clamp(xp[0], xp[-1])).clamp(1, len(xp) - 1)
    x0, x1, y0, y1 = xp[i - 1], xp[i], fp[i - 1], fp[i]
    return y0 + (y1 - y0) * (x.clamp(xp[0], xp[-1]) - x0) / (x1 - x0)


def _axis_angle(v: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors ``(B, 3)`` → matrices ``(B, 3, 3)``."""
    th = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = v / th
    K = torch.zeros(*v.shape[:-1], 3, 3, dtype=v.dtype, device=v.device)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - K.mT
    s, c = torch.sin(th)[..., None], torch.cos(th)[..., None]
    return torch.eye(3, dtype=v.dtype, device=v.device) + s * K + (1 - c) * (K @ K)


def _mj_cam_quat_t(R: torch.Tensor) -> torch.Tensor:
    """MuJoCo camera quaternions ``[w x y z]`` of OpenCV rotations ``R_mount_cam`` ``(B, 3, 3)``."""
    M = R @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=R.dtype, device=R.device))
    return _matrix_to_wxyz(M)


def _matrix_to_wxyz(M: torch.Tensor) -> torch.Tensor:
    """Rotation matrices → unit quaternions ``[w x y z]`` (Shepperd's method, batched, sign w >= 0)."""
    m00, m11, m22 = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack([tr, m00, m11, m22], -1)
    i = cand.argmax(-1)
    q = torch.zeros(*M.shape[:-2], 4, dtype=M.dtype, device=M.device)
    # w-major
    s0 = torch.sqrt((1 + tr).clamp_min(1e-12)) * 2
    q0 = torch.stack(
        [
            0.25 * s0,
            (M[..., 2, 1] - M[..., 1, 2]) / s0,
            (M[..., 0, 2] - M[..., 2, 0]) / s0,
            (M[..., 1, 0] - M[..., 0, 1]) / s0,
        ],
        -1,
    )
    s1 = torch.sqrt((1 + m00 - m11 - m22).clamp_min(1e-12)) * 2
    q1 = torch.stack(
        [
            (M[..., 2, 1] - M[..., 1, 2]) / s1,
            0.25 * s1,
            (M[..., 0, 1] + M[..., 1, 0]) / s1,
            (M[..., 0, 2] + M[..., 2, 0]) / s1,
        ],
        -1,
    )
    s2 = torch.sqrt((1 + m11 - m00 - m22).clamp_min(1e-12)) * 2
    q2 = torch.stack(
        [
            (M[..., 0, 2] - M[..., 2, 0]) / s2,
            (M[..., 0, 1] + M[..., 1, 0]) / s2,
            0.25 * s2,
            (M[..., 1, 2] + M[..., 2, 1]) / s2,
        ],
        -1,
    )
    s3 = torch.sqrt((1 + m22 - m00 - m11).clamp_min(1e-12)) * 2
    q3 = torch.stack(
        [
            (M[..., 1, 0] - M[..., 0, 1]) / s3,
            (M[..., 0, 2] + M[..., 2, 0]) / s3,
            (M[..., 1, 2] + M[..., 2, 1]) / s3,
            0.25 * s3,
        ],
        -1,
    )
    q = torch.where((i == 2)[..., None], q2, q3)
    q = torch.where((i == 1)[..., None], q1, q)
    q = torch.where((i == 0)[..., None], q0, q)
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)
    return q / q.norm(dim=-1, keepdim=True)


def _motion_blur(x: torch.Tensor, length: torch.Tensor, angle: torch.Tensor, taps: int = 7) -> torch.Tensor:
    """Box motion blur of ``(B, C, H, W)`` over ``length`` px ``(B,)`` along ``angle`` (bilinear taps, border clamp)."""
    B, _, H, W = x.shape
    ys, xs = torch.meshgrid(
        torch.linspace(-1, 1, H, device=x.device), torch.linspace(-1, 1, W, device=x.device), indexing="ij"
    )
    base = torch.stack([xs, ys], -1)[None].expand(B, H, W, 2)
    dx = (length * torch.cos(angle) * 2 / max(W - 1, 1)).float()
    dy = (length * torch.sin(angle) * 2 / max(H - 1, 1)).float()
    acc = torch.zeros_like(x)
    for s in torch.linspace(-0.5, 0.5, taps).tolist():
        grid = base + torch.stack([dx * s, dy * s], -1).view(B, 1, 1, 2)
        acc = acc + torch.nn.functional.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return acc / taps
