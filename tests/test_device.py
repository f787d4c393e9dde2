"""Device layer: one function resolves --device / $CFW_DEVICE into Warp and torch devices."""

from __future__ import annotations

import logging
import sys

import pytest
import torch

from cfw_learn import ENV_VAR, Device, cuda_device_count, resolve_device

HAS_CUDA = cuda_device_count() > 0


def test_cpu():
    d = resolve_device("cpu")
    assert d == Device("cpu", torch.device("cpu")) and not d.is_cuda


@pytest.mark.skipif(HAS_CUDA, reason="CPU-machine behaviour")
def test_auto_falls_back_to_cpu_with_one_log_line(caplog):
    with caplog.at_level(logging.INFO, logger="cfw_learn._device"):
        d = resolve_device("auto")
    assert d.warp == "cpu" and d.torch == torch.device("cpu")
    lines = [r for r in caplog.records if r.name == "cfw_learn._device"]
    assert len(lines) == 1 and "CPU" in lines[0].getMessage()


@pytest.mark.skipif(HAS_CUDA, reason="CPU-machine behaviour")
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "CUDA:1"])
def test_explicit_cuda_without_gpu_raises(spec):
    with pytest.raises(ValueError, match=rf"device '{spec}'.*0 usable CUDA device"):
        resolve_device(spec)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_cuda_resolves_on_gpu_machine():
    d = resolve_device("cuda")
    assert d.warp == "cuda:0" and d.torch == torch.device("cuda", 0)
    assert resolve_device("auto") == d
    with pytest.raises(ValueError, match="cuda:99"):
        resolve_device("cuda:99")


def test_env_var(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "cpu")
    assert resolve_device(None).warp == "cpu"
    monkeypatch.setenv(ENV_VAR, "tpu")
    with pytest.raises(ValueError, match=r"'tpu' \(from \$CFW_DEVICE\)"):
        resolve_device(None)


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", "cpu:1", "auto:0", "", 3])
def test_bad_specs(spec):
    with pytest.raises(ValueError, match="device"):
        resolve_device(spec)


def test_device_passthrough():
    d = resolve_device("cpu")
    assert resolve_device(d) is d


def test_without_warp_counts_torch_devices(monkeypatch):
    """Torch-only use (knife inference on a machine without Warp): the torch count, and a clear error."""
    from cfw_learn import _device

    monkeypatch.setitem(sys.modules, "warp", None)  # `import warp` raises ImportError
    _device._warp.cache_clear()
    try:
        n_torch = torch.cuda.device_count() if torch.cuda.is_available() else 0
        assert cuda_device_count() == n_torch
        assert resolve_device("cpu").warp == "cpu"
        with pytest.raises(ValueError, match=rf"cuda:{n_torch}'.*Warp is not installed, torch sees {n_torch}"):
            resolve_device(f"cuda:{n_torch}")
        with pytest.raises(ImportError):
            _device.warp_module()
    finally:
        _device._warp.cache_clear()
