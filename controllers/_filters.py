"""F/T signal processing (THESIS_MAP §6.1.1.2): a causal, streaming Butterworth low-pass and a PT1.

The thesis filters the wrist F/T signals of an orbital sander with a 3rd-order low-pass at 90 Hz. The
sensor is read faster than the 4 ms RSI cycle (a 90 Hz cut-off at 250 Hz would sit at 72 % of Nyquist, and
the sander noise above 150 Hz could not even be represented), so the default sample rate here is the
F/T sensor's own **1 kHz** stream; order, cut-off and rate are all configurable.

Both filters keep their state between calls (``step`` for one sample, ``filter`` for a block), are
batched over any leading shape (channels × environments), and run on numpy arrays or torch tensors
(``step`` uses only arithmetic, so the state lives on the input's device).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import scipy.signal

__all__ = ["ButterworthLowpass", "PT1", "butterworth_gain"]

log = logging.getLogger(__name__)


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def butterworth_gain(f: Any, cutoff: float, fs: float, order: int = 3) -> np.ndarray:
    """Exact magnitude of the digital (bilinear) Butterworth low-pass at frequency ``f`` [Hz].

    ``|H| = 1 / sqrt(1 + (tan(π f/fs) / tan(π f_c/fs))^(2N))`` — the analog prototype pre-warped.
    """
    f = np.asarray(f, float)
    r = np.tan(np.pi * f / fs) / np.tan(np.pi * cutoff / fs)
    return 1.0 / np.sqrt(1.0 + r ** (2 * order))


class ButterworthLowpass:
    """Causal Butterworth low-pass in second-order sections, with streaming state.

    Args:
        cutoff: -3 dB frequency [Hz] (thesis: 90 Hz); must be below ``fs / 2``.
        fs: Sample rate [Hz] (default 1000 Hz, the F/T sensor stream).
        order: Filter order (thesis: 3).

    The state has shape ``(*batch, n_sections, 2)`` and is created on the first call from the input's
    shape (the last axis of a block is time). ``reset(x0)`` starts at the steady state for a constant
    input ``x0`` (no start-up transient, e.g. for a 30 N tool weight).
    """

    def __init__(self, cutoff: float = 90.0, fs: float = 1000.0, order: int = 3) -> None:
        if not (isinstance(order, int | np.integer) and order >= 1):
            raise ValueError(f"order = {order!r}: expected an integer >= 1")
        if not (math.isfinite(fs) and fs > 0):
            raise ValueError(f"fs = {fs!r}: expected a sample rate > 0 Hz")
        if not (math.isfinite(cutoff) and 0 < cutoff < fs / 2):
            raise ValueError(f"cutoff = {cutoff!r}: expected 0 < cutoff < fs/2 = {fs / 2} Hz")
        self.cutoff, self.fs, self.order = float(cutoff), float(fs), int(order)
        self.sos = scipy.signal.butter(self.order, self.cutoff, btype="low", fs=self.fs, output="sos")
        self._zi_unit = scipy.signal.sosfilt_zi(self.sos)  # (n_sections, 2) steady state for unit input
        self.state: Any = None

    @property
    def n_sections(self) -> int:
        """Number of second-order sections."""
        return self.sos.shape[0]

    def ba(self) -> tuple[np.ndarray, np.ndarray]:
        """The same filter as transfer-function coefficients ``(b, a)``."""
        return scipy.signal.sos2tf(self.sos)

    def gain(self, f: Any) -> np.ndarray:
        """Magnitude response at ``f`` [Hz] (exact, :func:`butterworth_gain`)."""
        return butterworth_gain(f, self.cutoff, self.fs, self.order)

    def reset(self, x0: Any = None, shape: tuple[int, ...] | None = None) -> None:
        """Clear the state (``x0=None``: zeros on the next call), or set the steady state of input ``x0``.

        Args:
            x0: Constant input ``(*batch)`` the filter has seen forever (numpy or torch).
            shape: Batch shape for a zero state (alternative to ``x0``).
        """
        if x0 is None and shape is None:
            self.state = None
            return
        if x0 is None:
            x0 = np.zeros(shape)
        zi = self._zi_unit
        if _is_torch(x0):
            import torch

            zi = torch.as_tensor(zi, dtype=x0.dtype, device=x0.device)
            self.state = x0[..., None, None] * zi
        else:
            self.state = np.asarray(x0, float)[..., None, None] * zi

    def _ensure_state(self, x: Any) -> None:
        if self.state is None:
            if _is_torch(x):
                import torch

                self.state = torch.zeros((*x.shape, self.n_sections, 2), dtype=x.dtype, device=x.device)
            else:
                self.state = np.zeros((*np.shape(x), self.n_sections, 2))
        elif tuple(self.state.shape[:-2]) != tuple(x.shape):
            raise ValueError(f"x has batch shape {tuple(x.shape)}, the filter state {tuple(self.state.shape[:-2])}")

    def step(self, x: Any) -> Any:
        """Filter one sample ``x (*batch)``; returns ``y (*batch)`` (transposed direct form II per section).

        The state is updated in place (a CUDA graph that captured the step keeps filtering), after all its
        new values are formed from the old ones.
        """
        if not _is_torch(x):
            x = np.asarray(x, float)
        self._ensure_state(x)
        z = self.state
        new = [None] * self.n_sections
        y = x
        for i in range(self.n_sections):
            b0, b1, b2, _, a1, a2 = (float(v) for v in self.sos[i])
            z0, z1 = z[..., i, 0], z[..., i, 1]
            out = b0 * y + z0
            new[i] = (b1 * y - a1 * out + z1, b2 * y - a2 * out)
            y = out
        for i, (n0, n1) in enumerate(new):
            z[..., i, 0] = n0
            z[..., i, 1] = n1
        return y

    def filter(self, x: Any) -> Any:
        """Filter a block ``x (*batch, N)`` (time last), continuing from and updating the state."""
        if _is_torch(x):
            import torch

            return torch.stack([self.step(x[..., k]) for k in range(x.shape[-1])], -1)
        x = np.asarray(x, float)
        if x.ndim < 1:
            raise ValueError(f"x has shape {x.shape}: expected (*batch, N) with time last")
        self._ensure_state(x[..., 0])
        zi = np.moveaxis(self.state, -2, 0)  # (n_sections, *batch, 2), the layout sosfilt uses for axis=-1
        y, zf = scipy.signal.sosfilt(self.sos, x, axis=-1, zi=zi)
        self.state = np.moveaxis(zf, 0, -2)
        return y


class PT1:
    """First-order low-pass ``1/(T1 s + 1)`` discretized exactly for a piecewise-constant input.

    ``y[k] = a y[k-1] + (1 - a) x[k]`` with ``a = exp(-dt/T1)`` (step-invariant, no extra sample delay).

    Args:
        time_constant: ``T1`` [s] (> 0).
        dt: Sample time [s] (> 0).
    """

    def __init__(self, time_constant: float, dt: float) -> None:
        if not (math.isfinite(time_constant) and time_constant > 0):
            raise ValueError(f"time_constant = {time_constant!r}: expected a finite number > 0 seconds")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a finite number > 0 seconds")
        self.time_constant, self.dt = float(time_constant), float(dt)
        self.a = math.exp(-self.dt / self.time_constant)
        self.state: Any = None

    @classmethod
    def from_cutoff(cls, cutoff: float, dt: float) -> PT1:
        """A PT1 with -3 dB frequency ``cutoff`` [Hz] (``T1 = 1/(2π f_c)``)."""
        if not (math.isfinite(cutoff) and cutoff > 0):
            raise ValueError(f"cutoff = {cutoff!r}: expected a finite number > 0 Hz")
        return cls(1.0 / (2 * math.pi * cutoff), dt)

    def reset(self, y0: Any = None, mask: Any = None) -> None:
        """Clear the state, or start at output ``y0``; ``mask`` (bool, batch shape) restarts only those entries.

        A torch state of the same shape is overwritten in place (``torch.where``), so a captured graph that
        reads it stays valid; ``y0`` is copied, never aliased.
        """
        if y0 is None:
            if mask is not None:
                raise ValueError("mask: needs y0 (the value the masked entries restart at)")
            self.state = None
            return
        if not _is_torch(y0):
            y0 = np.asarray(y0, float)
        same = self.state is not None and _is_torch(self.state) == _is_torch(y0)
        if not (same and tuple(np.shape(self.state)) == tuple(y0.shape)):
            if mask is not None:
                raise ValueError(f"mask: needs an existing state like y0 {tuple(y0.shape)}, got {self.state!r}")
            self.state = y0.clone() if _is_torch(y0) else y0.copy()
        elif _is_torch(y0):
            y0 = y0.to(self.state)
            self.state.copy_(y0 if mask is None else y0.where(mask, self.state))
        else:
            self.state = y0.copy() if mask is None else np.where(mask, y0, self.state)

    def step(self, x: Any) -> Any:
        """One sample ``x (*batch)``; without :meth:`reset` the filter starts from rest (``y = 0``).

        On torch the state is updated in place (no allocation, no host sync: graph-capturable once the state
        exists) and the returned tensor *is* the state, overwritten by the next step (clone to keep it).
        """
        if not _is_torch(x):
            x = np.asarray(x, float)
        if self.state is None:
            self.state = x * 0.0
        elif tuple(np.shape(self.state)) != tuple(x.shape):
            raise ValueError(f"x has shape {tuple(x.shape)}, the PT1 state {tuple(np.shape(self.state))}")
        if _is_torch(self.state):
            self.state.mul_(self.a).add_(x, alpha=1.0 - self.a)
        else:
            self.state = self.a * self.state + (1.0 - self.a) * x
        return self.state

    def filter(self, x: Any) -> Any:
        """Filter a block ``x (*batch, N)`` (time last), continuing from and updating the state."""
        if _is_torch(x):
            import torch

            return torch.stack([self.step(x[..., k]).clone() for k in range(x.shape[-1])], -1)
        x = np.asarray(x, float)
        y0 = np.zeros(x.shape[:-1]) if self.state is None else np.asarray(self.state, float)
        y, zf = scipy.signal.lfilter([1.0 - self.a], [1.0, -self.a], x, axis=-1, zi=(self.a * y0)[..., None])
        self.state = y[..., -1]
        return y
