"""One compliance step as a CUDA graph, through the controller's public API: :class:`CapturedStep`.

A loop that owns a :class:`~controllers.ComplianceController` built with ``capturable=True`` writes its inputs
into three static tensors and replays the graph each cycle: one graph launch instead of the ~100–400 kernel
launches of an eager step (FK, pose error, PD, the FD or DLS kernels, the integrator, the limits). The state
is written in place by the step, so the replayed graph and the caller see the same tensors. On the CPU (or with
``graph=False``) the same object steps eagerly, so one loop serves both devices.

A loop that captures more than the controller (the ``envs`` capture controller + plant + sensor + reward in
one graph) does the same with its own ``torch.cuda.graph``: the capturable step needs nothing else.
"""

from __future__ import annotations

import logging
from dataclasses import fields

import torch

from cfw_learn import warp_module

__all__ = ["CapturedStep"]

log = logging.getLogger(__name__)


class CapturedStep:
    """A :meth:`ComplianceController.step` captured with static inputs (see the module docstring).

    Args:
        controller: A controller with ``config.capturable`` (``on_bad_input="hold"``).
        state: Its state (from :meth:`~controllers.ComplianceController.reset`).
        graph: Capture on CUDA (default); ``False`` steps eagerly (the reference for tests).
        warmup: Eager steps before the capture (kernels compiled, memory pools formed); the state is restored
            afterwards, so capturing has no effect on it.

    Attributes:
        X_d: Static desired pose ``(B, 4, 4)``; write into it (``copy_``) before each call.
        F_sens: Static measured wrench ``(B, 6)``.
        F_d: Static desired wrench ``(B, 6)``.
        q_cmd: Static output ``(B, 6)`` of the last call.
        captured: Whether a CUDA graph is in use.

    Raises:
        ValueError: the controller is not capturable.
    """

    def __init__(self, controller, state, graph: bool = True, warmup: int = 2):
        if not controller.config.capturable:
            raise ValueError(
                "CapturedStep needs a controller with ComplianceConfig(capturable=True, on_bad_input='hold')"
            )
        self.controller, self.state = controller, state
        B, tk = controller.n_envs, {"dtype": controller.dtype, "device": controller.device.torch}
        self.X_d = state.T_base_tcp.clone()
        self.F_sens = torch.zeros(B, 6, **tk)
        self.F_d = torch.zeros(B, 6, **tk)
        self.q_cmd = state.q.clone()
        self._graph = None
        if graph and controller.device.is_cuda:
            self._capture(max(1, int(warmup)))

    @property
    def captured(self) -> bool:
        """Whether the step replays a CUDA graph."""
        return self._graph is not None

    def _eager(self) -> torch.Tensor:
        return self.controller.step(self.state, self.X_d, self.F_sens, self.F_d)

    def _capture(self, warmup: int) -> None:
        wp = warp_module()
        c, st = self.controller, self.state
        dev = c.device.torch
        saved = {f.name: getattr(st, f.name).clone() for f in fields(st)}
        pd_reset = c._pd_reset.clone()
        side = torch.cuda.Stream(dev)
        side.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.stream(side), wp.ScopedStream(wp.stream_from_torch(side)):
            for _ in range(warmup):
                self._eager()
        torch.cuda.current_stream(dev).wait_stream(side)
        for name, t in saved.items():
            getattr(st, name).copy_(t)
        c._pd_reset.copy_(pd_reset)
        g = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(g):
                # sync_enter=False: joining Warp's previous stream from inside a capture is CUDA error 905
                with wp.ScopedStream(wp.stream_from_torch(dev), sync_enter=False):
                    self._out = self._eager()
        except RuntimeError as e:  # pragma: no cover - depends on the CUDA stack
            log.warning("CUDA graph capture of the compliance step failed (%s): stepping eagerly", e)
            return
        self._graph = g

    def __call__(self) -> torch.Tensor:
        """One cycle with the current static inputs; returns :attr:`q_cmd` (written in place)."""
        if self._graph is None:
            self.q_cmd.copy_(self._eager())
        else:
            self._graph.replay()
            self.q_cmd.copy_(self._out)
        return self.q_cmd
