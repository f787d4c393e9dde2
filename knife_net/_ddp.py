"""Data-parallel training of :func:`knife_net.train` with ``torch.distributed`` (DDP): the hook's helpers.

Under ``torchrun`` (or any launcher that sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``) :func:`setup` joins the process group — NCCL on CUDA, gloo on the CPU — and moves a CUDA run to
``cuda:LOCAL_RANK``; a group that the launcher initialized itself (Ray Train's ``TorchTrainer``) is used as it is.
Without either (or with one rank) everything here is a no-op and the single-process path is unchanged.

What :func:`knife_net.train` does with it (``batch_size`` stays the *global* batch):

* one seeded permutation per epoch, the same on every rank; rank ``r`` of ``W`` takes rows ``r, r + W, …`` of each
  global batch (rank-strided), so one step of ``W`` ranks sees exactly the global batch of one process;
* a streamed run gives every rank its own :class:`knife_net.KnifeStream` seed, :func:`rank_seed` (disjoint
  streams, each rendering ``batch_size / W`` frames a step);
* the model is wrapped in ``DistributedDataParallel`` (gradients averaged over the ranks); with ``sync_bn`` the
  trainable BatchNorm layers normalize over the global batch (torch's ``SyncBatchNorm`` on CUDA,
  :class:`GlobalBatchNorm2d` on the CPU, where ``SyncBatchNorm`` does not run), so a step equals the one-process
  step on the same global batch up to float summation order;
* on-device augmentation draws from a per-rank generator (disjoint jitter), the permutation from the shared one;
* evaluation, checkpoints, ``config.yaml``, ``metrics.json`` and the loss plot on rank 0 only; the epoch count of a
  time budget is rank 0's.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import os

import torch
from torch import nn

log = logging.getLogger(__name__)

__all__ = ["DistInfo", "GlobalBatchNorm2d", "broadcast_int", "mean_scalar", "rank_seed", "setup", "wrap"]

_STREAM_SEED_STRIDE = 1 << 16  # rank r streams with seed + r * 2**16: disjoint from every other rank's seeds


@dataclasses.dataclass(frozen=True)
class DistInfo:
    """This process's place in the run: ``rank`` of ``world`` (``local_rank`` on its node)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that evaluates and writes."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """More than one rank."""
        return self.world > 1


def setup(device: torch.device) -> tuple[DistInfo, torch.device]:
    """Join the launcher's process group (module docstring); returns this rank's info and training device.

    Raises:
        ValueError: ``WORLD_SIZE``/``RANK``/``LOCAL_RANK`` are not integers in range.
    """
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():  # a launcher that made the group itself (Ray Train)
        rank, world = dist.get_rank(), dist.get_world_size()
        local = int(os.environ.get("LOCAL_RANK") or rank)
        if world > 1 and device.type == "cuda":
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
        return DistInfo(rank, world, local), device
    env = {k: os.environ.get(k) for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    try:
        world = int(env["WORLD_SIZE"] or 1)
        rank = int(env["RANK"] or 0)
        local = int(env["LOCAL_RANK"] or rank)
    except ValueError as e:
        raise ValueError(f"distributed environment {env}: expected integers ({e})") from None
    if world <= 1:
        return DistInfo(), device
    if not 0 <= rank < world or local < 0:
        raise ValueError(f"RANK={rank}, LOCAL_RANK={local}, WORLD_SIZE={world}: expected 0 <= RANK < WORLD_SIZE")
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend, timeout=datetime.timedelta(minutes=60))
    log.info("ddp: rank %d of %d (%s, %s)", rank, world, backend, device)
    return DistInfo(dist.get_rank(), dist.get_world_size(), local), device


def rank_seed(seed: int, info: DistInfo) -> int:
    """The stream seed of this rank: ``seed + rank · 2**16`` (unchanged on one rank)."""
    return seed + info.rank * _STREAM_SEED_STRIDE


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks; the gradient of every rank's input is the sum of every rank's output gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        import torch.distributed as dist

        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:  # noqa: D102
        import torch.distributed as dist

        g = g.clone()
        dist.all_reduce(g)
        return g


def _all_reduce(x: torch.Tensor) -> torch.Tensor:
    return _AllReduceSum.apply(x)


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training statistics cover every rank's batch (two ``all_reduce`` passes, autograd-aware).

    For CPU process groups (gloo), where ``torch.nn.SyncBatchNorm`` does not run. In eval mode, or outside a
    process group of more than one rank, it is ``BatchNorm2d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        all_reduce = _all_reduce
        self._check_input_dim(x)
        shape = (1, -1, 1, 1)
        n = all_reduce(torch.tensor(float(x.numel() // x.shape[1]), dtype=x.dtype, device=x.device))
        mean = all_reduce(x.sum((0, 2, 3))) / n
        var = all_reduce(((x - mean.view(shape)) ** 2).sum((0, 2, 3))) / n  # two passes: no E[x²] − mean² loss
        y = (x - mean.view(shape)) * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                self.num_batches_tracked += 1
                f = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - f).add_(f * mean.detach())
                self.running_var.mul_(1 - f).add_(f * var.detach() * (n / (n - 1)).detach())
        return y


def _sync_bn(model: nn.Module, device: torch.device) -> int:
    """Replace the trainable BatchNorm2d layers (not those in ``model._frozen_bn``) by synchronized ones."""
    frozen = {id(m) for m in getattr(model, "_frozen_bn", [])}
    n = 0
    for parent in model.modules():
        for name, child in list(parent.named_children()):
            if type(child) is not nn.BatchNorm2d or id(child) in frozen:
                continue
            kw = {"eps": child.eps, "momentum": child.momentum, "affine": child.affine,
                  "track_running_stats": child.track_running_stats}  # fmt: skip
            new = (
                nn.SyncBatchNorm(child.num_features, **kw)
                if device.type == "cuda"
                else GlobalBatchNorm2d(child.num_features, **kw)
            )
            new.load_state_dict(child.state_dict())
            new.train(child.training)
            setattr(parent, name, new.to(device=device, dtype=child.weight.dtype if child.affine else None))
            n += 1
    return n


def wrap(model: nn.Module, info: DistInfo, device: torch.device, sync_bn: bool = True) -> nn.Module:
    """The module to train: ``model`` itself on one rank, else ``DistributedDataParallel(model)``.

    ``model`` keeps its own parameters (the wrapper shares them): evaluate and save ``model``, step the wrapper.
    """
    if not info.active:
        return model
    from torch.nn.parallel import DistributedDataParallel

    if sync_bn:
        log.info("ddp: %d trainable BatchNorm layers synchronized over %d ranks", _sync_bn(model, device), info.world)
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, output_device=ids[0] if ids else None)


def broadcast_int(value: int, info: DistInfo, device: torch.device) -> int:
    """Rank 0's ``value`` on every rank (``value`` itself on one rank)."""
    if not info.active:
        return value
    import torch.distributed as dist

    t = torch.tensor([value], dtype=torch.int64, device=device)
    dist.broadcast(t, 0)
    return int(t.item())


def mean_scalar(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of a scalar tensor over the ranks (``value`` itself on one rank)."""
    if not info.active:
        return value
    import torch.distributed as dist

    t = value.detach().clone()
    dist.all_reduce(t)
    return t / info.world
