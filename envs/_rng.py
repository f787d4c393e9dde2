"""Counter-based random numbers on the device: one reproducible stream per world, no Python loop.

A world's draws are a pure function of ``(seed, episode, counter)`` (a SplitMix64-style integer hash), so
world ``i`` of a vector env seeded with ``s`` draws exactly what a single env seeded with ``s + i`` draws,
whatever the batch size or device. Integer overflow in ``torch.int64`` arithmetic wraps (two's complement),
which the hash relies on; right shifts are masked so they act as logical shifts.
"""

from __future__ import annotations

import math

import torch

__all__ = ["episode_key", "hash64", "normal", "normal_k", "uniform", "uniform_k"]


def _signed(c: int) -> int:
    return c - (1 << 64) if c >= (1 << 63) else c


_M1 = _signed(0xBF58476D1CE4E5B9)
_M2 = _signed(0x94D049BB133111EB)
_GOLD = _signed(0x9E3779B97F4A7C15)
_MASK53 = (1 << 53) - 1


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    return (x >> k) & ((1 << (64 - k)) - 1)


def hash64(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64 finalizer of an ``int64`` tensor (bijective mixing)."""
    x = x * _GOLD
    x = (x ^ _shr(x, 30)) * _M1
    x = (x ^ _shr(x, 27)) * _M2
    return x ^ _shr(x, 31)


def _key(seed: torch.Tensor, episode: torch.Tensor, counter: torch.Tensor | int) -> torch.Tensor:
    return hash64(hash64(hash64(seed) + episode) + counter)


def uniform(
    seed: torch.Tensor, episode: torch.Tensor, counter: torch.Tensor | int, dtype=torch.float64
) -> torch.Tensor:
    """Uniform draws in ``[0, 1)``, one per element of the broadcast of the three ``int64`` arguments."""
    return (_shr(_key(seed, episode, counter), 11) & _MASK53).to(dtype) * (2.0**-53)


def normal(seed: torch.Tensor, episode: torch.Tensor, counter: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    """Standard normal draws (Box–Muller on two hashed uniforms per counter value)."""
    u1 = uniform(seed, episode, 2 * counter, dtype)
    u2 = uniform(seed, episode, 2 * counter + 1, dtype)
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos((2.0 * math.pi) * u2)


def episode_key(seed: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """Per-world key of an episode; :func:`uniform_k`/:func:`normal_k` then cost one hash per draw."""
    return hash64(hash64(seed) + episode)


def uniform_k(key: torch.Tensor, counter: torch.Tensor | int, dtype=torch.float64) -> torch.Tensor:
    """``uniform(seed, episode, counter)`` from the episode key (identical values)."""
    return (_shr(hash64(key + counter), 11) & _MASK53).to(dtype) * (2.0**-53)


def normal_k(key: torch.Tensor, counter: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    """``normal(seed, episode, counter)`` from the episode key (identical values)."""
    u1 = uniform_k(key, 2 * counter, dtype)
    u2 = uniform_k(key, 2 * counter + 1, dtype)
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos((2.0 * math.pi) * u2)
