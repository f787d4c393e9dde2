"""``render_mode="rgb_array"``: the MuJoCo scene of a world (arm, tool tip, plate on its slide) as an image.

Both plants render the MJCF of the ``mujoco`` plant (:func:`envs._mujoco_plant.build_mjcf`) through
``mujoco.Renderer``: with ``plant="mujoco"`` the joint positions of the simulated world, with
``plant="analytic"`` the controller's joint command and the environment's displacement along the normal
(the analytic plant has no arm of its own; the servo lag between command and tcp is well below a pixel).

``mujoco.Renderer`` needs an OpenGL context, chosen by MuJoCo when it is first imported from the ``MUJOCO_GL``
environment variable: ``egl`` (headless, libEGL; Mesa's software driver where there is no GPU), ``osmesa``
(headless, libOSMesa) or ``glfw`` (the default; needs a display). Without a working backend the env raises
``RuntimeError`` naming the backend it tried and what to set.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["SceneRenderer", "gl_backend"]


def gl_backend() -> str:
    """The OpenGL backend MuJoCo uses in this process (``MUJOCO_GL`` as MuJoCo read it; ``glfw`` if unset)."""
    try:
        from mujoco.rendering.classic import gl_context

        value = getattr(gl_context, "_MUJOCO_GL", None)
    except ImportError:  # pragma: no cover - older MuJoCo
        value = None
    if value is None:
        value = os.environ.get("MUJOCO_GL", "").lower().strip()
    return value if value not in ("", "enable", "enabled", "on", "true", "1") else "glfw"


class SceneRenderer:
    """Offscreen images of the worlds of a :class:`~envs.ContactBatch` (see the module docstring).

    Args:
        batch: The worlds to render.
        width: Image width (pixels).
        height: Image height (pixels).

    Raises:
        RuntimeError: no OpenGL context could be made (the message names the backend and the alternatives).
    """

    def __init__(self, batch, width: int = 480, height: int = 480):
        import mujoco

        for name, v in (("width", width), ("height", height)):
            if not (isinstance(v, int) and not isinstance(v, bool) and 16 <= v <= 4096):
                raise ValueError(f"render {name} = {v!r}: expected an integer in [16, 4096] pixels")
        self.batch = batch
        plant = batch.plant
        if hasattr(plant, "mjm"):
            self.model = plant.mjm
        else:
            from ._mujoco_plant import build_mjcf

            xml, _ = build_mjcf(batch.cfg, batch.ctrl.model, batch.q0.cpu().numpy())
            self.model = mujoco.MjModel.from_xml_string(xml)
        m = self.model
        m.vis.global_.offwidth, m.vis.global_.offheight = max(width, 640), max(height, 480)
        self.data = mujoco.MjData(m)
        self._q_plate = int(m.jnt_qposadr[m.joint("plate_slide").id])
        backend = gl_backend()
        try:
            self.renderer = mujoco.Renderer(m, height, width)
        except Exception as e:  # noqa: BLE001 - every backend failure becomes one clear error
            raise RuntimeError(
                f"render_mode='rgb_array' needs an OpenGL context for mujoco.Renderer, and the backend MuJoCo "
                f"loaded, MUJOCO_GL={backend!r}, failed ({type(e).__name__}: {e}). Without a display set "
                "MUJOCO_GL=egl (libEGL; Debian: libegl1 + libegl-mesa0 for software rendering) or "
                "MUJOCO_GL=osmesa (libOSMesa; Debian: libosmesa6) before mujoco is first imported."
            ) from e
        m.vis.headlight.ambient[:] = 0.35
        m.vis.headlight.diffuse[:] = 0.75
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.data.qpos[:] = self.qpos(0)
        mujoco.mj_kinematics(m, self.data)
        # the whole arm in view: look between the base and the tcp, from the front left, slightly above
        self.camera.lookat[:] = 0.5 * (self.data.site("tcp").xpos + self.data.body("base_link").xpos)
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 2.4, 135.0, -15.0

    def qpos(self, world: int) -> np.ndarray:
        """Joint positions of the scene for ``world`` (arm, then the plate slide)."""
        b = self.batch
        q = np.zeros(self.model.nq)
        if hasattr(b.plant, "mjm"):
            q[:] = b.plant.qpos[world].double().cpu().numpy()
        else:
            q[:6] = b.state.q[world].cpu().numpy()
            q[self._q_plate] = -float(b.plant.state_dict()["x_e"][world])  # x_e along the normal (down); slide up
        return q

    def render(self, world: int = 0) -> np.ndarray:
        """Image ``(height, width, 3)`` uint8 of ``world``."""
        import mujoco

        if not (0 <= world < self.batch.B):
            raise ValueError(f"world = {world}: expected 0 <= world < {self.batch.B}")
        self.data.qpos[:] = self.qpos(world)
        mujoco.mj_kinematics(self.model, self.data)
        self.renderer.update_scene(self.data, self.camera)
        return self.renderer.render().copy()

    def close(self) -> None:
        """Release the OpenGL context."""
        self.renderer.close()
