"""Rerun recording of the Table 5.2 runs: obstacle, cameras, robot, sensed voxels, reserved window, hits.

Entities (per run ``runs/x<scale>/…``, timeline ``sim_time``):

* ``world/obstacle`` — the obstacle boxes; ``world/cameras/<i>`` — camera positions;
* ``runs/x<scale>/robot`` — the robot's capsules (:func:`cfw_learn.viz.log_robot`);
* ``runs/x<scale>/sensed_voxels`` — occupied voxels (all sensors), every ``every``-th frame;
* ``runs/x<scale>/reserved`` — the dynamic swept window at the start and at detection;
* ``runs/x<scale>/static_reserved`` — the static swept volume at the start (for comparison);
* ``runs/x<scale>/colliding`` — the voxels that triggered the stop (red);
* ``runs/x<scale>/metrics/*`` — ``S_v``, ``v_R``, hit distance per check.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

SENSED = (60, 200, 60, 255)
RESERVED = (60, 110, 255, 90)
STATIC = (255, 200, 60, 40)
HIT = (255, 30, 30, 255)


class Recorder:
    """Writes one ``.rrd`` for an :class:`~safety_gpu._table52.Experiment` (rerun-sdk needed).

    Args:
        exp: The experiment (grid, cameras, obstacle, monitor, model).
        path: Output ``.rrd`` file.
        every: Log the sensed voxels every this many delivered frames.
        robot_every: Log the robot every this many checks.
    """

    def __init__(self, exp, path, every: int = 6, robot_every: int = 10):
        from cfw_learn import viz

        self.viz, self.exp = viz, exp
        self.rec = viz.recording("cfw_safety_table52", path)
        self.every, self.robot_every = max(1, int(every)), max(1, int(robot_every))
        self.prefix, self.n_frames, self.n_states, self.started = "runs/x", 0, 0, False
        import rerun as rr

        self.rr = rr
        boxes = exp.obstacle
        viz.set_time(self.rec, "sim_time", seconds=0.0)
        self.rec.log(
            "world/obstacle",
            rr.Boxes3D(
                centers=[b.center for b in boxes],
                half_sizes=[b.half_size for b in boxes],
                colors=[(150, 150, 150, 255)],
                fill_mode=rr.components.FillMode.MajorWireframe,
            ),
            static=True,
        )
        eyes = np.array([c.pose[:3, 3] for c in exp.cameras])
        self.rec.log("world/cameras", rr.Points3D(eyes, radii=0.03, colors=[(0, 0, 0, 255)]), static=True)

    def _voxels(self, name: str, index: np.ndarray, color) -> None:
        g = self.exp.grid
        centers = g.centers(index) if len(index) else np.zeros((0, 3))
        self.viz.log_voxels(self.rec, f"{self.prefix}/{name}", centers, g.voxel_size, colors=color)

    def begin_run(self, scale: float) -> None:
        """Start the entities of the run at ``scale``."""
        self.prefix = f"runs/x{scale:.1f}"
        self.n_frames, self.n_states, self.started = 0, 0, False

    def frame(self, t: float, sensor: int, q_capture: np.ndarray) -> None:
        """A frame was delivered to the monitor at ``t``."""
        self.n_frames += 1
        if self.n_frames % self.every == 1 or self.every == 1:
            self.viz.set_time(self.rec, "sim_time", seconds=float(t))
            self._voxels("sensed_voxels", self.exp.monitor.occ.occupied(), SENSED)

    def state(self, t: float, q: np.ndarray, res) -> None:
        """One check at ``t`` (robot moving or about to)."""
        viz, rec = self.viz, self.rec
        viz.set_time(rec, "sim_time", seconds=float(t))
        if not self.started and res.window is not None:
            self.started = True
            k0, k1 = res.window
            sweep = self.exp.sweep
            self._voxels("reserved", sweep.reserved_voxels(k0, k1 - 1), RESERVED)
            self._voxels("static_reserved", sweep.reserved_voxels(k0, sweep.n_segments - 1), STATIC)
        if self.n_states % self.robot_every == 0:
            viz.log_robot(rec, f"{self.prefix}/robot", self.exp.model, self.exp.volume.kin.fk(q).cpu().numpy(),
                          axis_length=0.0, frames=())  # fmt: skip
        self.n_states += 1
        if np.isfinite(res.S_v):
            viz.log_scalars(rec, f"{self.prefix}/metrics/S_v_m", res.S_v)
            viz.log_scalars(rec, f"{self.prefix}/metrics/v_R_mps", res.v_R)

    def detect(self, t: float, res, q: np.ndarray) -> None:
        """The stop was decided at ``t``."""
        viz, rec = self.viz, self.rec
        viz.set_time(rec, "sim_time", seconds=float(t))
        k0, k1 = res.window if res.window is not None else (0, 0)
        self._voxels("reserved", self.exp.sweep.reserved_voxels(k0, k1 - 1), RESERVED)
        self._voxels("colliding", self.exp.monitor.hit_voxels(), HIT)
        self._voxels("sensed_voxels", self.exp.monitor.occ.occupied(), SENSED)
        viz.log_robot(rec, f"{self.prefix}/robot", self.exp.model, self.exp.volume.kin.fk(q).cpu().numpy(),
                      axis_length=0.0, frames=())  # fmt: skip
        viz.log_text(rec, f"{self.prefix}/events", f"STOP at t={t:.3f} s: {res.reason.value} {res.detail}")

    def close(self) -> None:
        """Finish the file."""
        self.viz.close(self.rec)
