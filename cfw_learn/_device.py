"""One place that decides where kernels and tensors run.

``resolve_device`` turns ``auto | cpu | cuda | cuda:N`` (argument, else ``$CFW_DEVICE``, else ``auto``)
into a :class:`Device` holding both the Warp device string and the ``torch.device``. ``auto`` prefers
CUDA and falls back to the CPU with one log line; an explicit CUDA request that cannot be met raises.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from functools import lru_cache

import torch

log = logging.getLogger(__name__)

ENV_VAR = "CFW_DEVICE"
_SPEC = re.compile(r"^(auto|cpu|cuda)(?::(\d+))?$")


@dataclass(frozen=True)
class Device:
    """A resolved compute device.

    Attributes:
        warp: Warp device alias, ``"cpu"`` or ``"cuda:N"``.
        torch: The matching ``torch.device``.
    """

    warp: str
    torch: torch.device

    @property
    def is_cuda(self) -> bool:
        """True when kernels run on a GPU."""
        return self.warp.startswith("cuda")

    def __str__(self) -> str:
        return self.warp


@lru_cache(maxsize=1)
def _warp():
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no init banner / module-load lines in logs and --json output
    wp.init()
    return wp


def _cuda_counts() -> tuple[int | None, int]:
    """(CUDA devices Warp sees, ``None`` where Warp is not installed; CUDA devices torch sees)."""
    n_torch = torch.cuda.device_count() if torch.cuda.is_available() else 0
    try:
        return _warp().get_cuda_device_count(), n_torch
    except ImportError:
        return None, n_torch


def cuda_device_count() -> int:
    """Number of CUDA devices usable by *both* Warp and torch (0 on a CPU-only machine).

    Where Warp is not installed, the torch count: torch-only code (the knife estimator) still runs there, and
    the Warp code paths fail at their own ``import warp`` with an ImportError that names the package.
    """
    n_warp, n_torch = _cuda_counts()
    return n_torch if n_warp is None else min(n_warp, n_torch)


def resolve_device(spec: str | Device | None = None) -> Device:
    """Resolve a device request into the Warp and torch devices.

    Args:
        spec: ``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; a :class:`Device` is returned unchanged;
            ``None`` reads ``$CFW_DEVICE`` and defaults to ``"auto"``.

    Returns:
        The resolved :class:`Device`.

    Raises:
        ValueError: ``spec`` is not one of the accepted forms, or CUDA was requested explicitly and the
            requested GPU is not present (never a silent CPU fallback).
    """
    if isinstance(spec, Device):
        return spec
    source = "argument"
    if spec is None:
        spec, source = os.environ.get(ENV_VAR, "auto"), f"${ENV_VAR}"
    if not isinstance(spec, str):
        raise ValueError(f"device must be a string like 'auto', 'cpu', 'cuda' or 'cuda:0', got {spec!r}")
    m = _SPEC.match(spec.strip().lower())
    if m is None:
        raise ValueError(f"device {spec!r} (from {source}) is not one of 'auto', 'cpu', 'cuda', 'cuda:N'")
    kind, index = m.group(1), m.group(2)
    if kind == "cpu":
        if index is not None:
            raise ValueError(f"device {spec!r}: 'cpu' takes no index")
        return Device("cpu", torch.device("cpu"))
    n = cuda_device_count()
    if kind == "auto":
        if index is not None:
            raise ValueError(f"device {spec!r}: 'auto' takes no index")
        if n > 0:
            return Device("cuda:0", torch.device("cuda", 0))
        log.info("device auto: no CUDA device found, running on the CPU")
        return Device("cpu", torch.device("cpu"))
    i = int(index) if index is not None else 0
    if i >= n:
        n_warp, n_torch = _cuda_counts()
        raise ValueError(
            f"device {spec!r} (from {source}) requested, but this machine has {n} usable CUDA device(s) "
            f"(Warp {'is not installed' if n_warp is None else f'sees {n_warp}'}, torch sees {n_torch}); "
            "use --device cpu or auto"
        )
    return Device(f"cuda:{i}", torch.device("cuda", i))


def warp_module():
    """The initialized ``warp`` module (quiet, initialized once)."""
    return _warp()
