"""Material changes within an episode (``environment.changes``): when each world's stiffness jumps, and to what.

Per episode and world, from the world's counter-based stream (:mod:`envs._rng`): ``changes`` boundaries at equal
fractions of the episode, each moved by up to ``change_jitter`` of a segment, and for each new segment a stiffness
level drawn log-uniformly over ``environment.stiffness`` (the analytic plant's precomputed levels). At the start of
a boundary's cycle the plant switches (:meth:`envs._analytic_plant.AnalyticPlant.switch`: the force continuous),
the world's ``env_stiffness`` (observed with ``observe_stiffness``) and, in the ``residual`` mode, the gain
schedule's row follow. Everything is masked tensor arithmetic on the device (no host sync; capturable).
"""

from __future__ import annotations

import torch

from . import _rng

__all__ = ["MaterialChanges"]

_C_LEVEL, _C_JITTER = 8, 64  # RNG counter offsets (below the noise counters of envs._core)


class MaterialChanges:
    """The change schedule of ``B`` worlds (see the module docstring).

    Args:
        batch: The :class:`~envs._core.ContactBatch` that owns it (its config, plant and tensors).
    """

    def __init__(self, batch):
        cfg = batch.cfg
        self.n = cfg.environment.changes
        self.jitter = cfg.environment.change_jitter
        self.steps = cfg.max_steps
        dev = batch.device.torch
        self.index = torch.zeros(batch.B, self.n, dtype=torch.int64, device=dev)
        self.at = torch.full((batch.B, self.n), -1, dtype=torch.int64, device=dev)

    def draw(self, key: torch.Tensor, mask: torch.Tensor, n_levels: int) -> None:
        """New boundaries and levels for the worlds of ``mask`` (at reset)."""
        seg = self.steps / (self.n + 1)
        for j in range(self.n):
            u = _rng.uniform_k(key, _C_LEVEL + j)
            idx = (u * n_levels).long().clamp_max(n_levels - 1)
            shift = (2.0 * _rng.uniform_k(key, _C_JITTER + j) - 1.0) * self.jitter * seg
            at = torch.round((j + 1) * seg + shift).long().clamp(1, self.steps - 1)
            self.index[:, j] = torch.where(mask, idx, self.index[:, j])
            self.at[:, j] = torch.where(mask, at, self.at[:, j])

    def apply(self, batch) -> None:
        """Switch the worlds whose boundary is this cycle (called at the start of every step)."""
        for j in range(self.n):
            hit = batch.t == self.at[:, j]
            idx = self.index[:, j]
            batch.plant.switch(idx, hit)
            batch.env_stiffness.copy_(torch.where(hit, batch.plant.levels[idx], batch.env_stiffness))
        if batch.cfg.action_mode == "residual" and self.n:
            batch.update_schedule((batch.t[:, None] == self.at).any(-1))
