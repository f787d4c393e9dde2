"""Shared fixtures: the one device fixture (cpu always, cuda when present), the KR10 model."""

from __future__ import annotations

import pytest

from cfw_learn import cuda_device_count, load_kr10, resolve_device

DEVICES = ["cpu"] + (["cuda:0"] if cuda_device_count() > 0 else [])


@pytest.fixture(params=["cpu", "cuda:0"])
def device(request):
    """Each test that takes ``device`` runs on the CPU, and on CUDA when a GPU is present (else skipped)."""
    if request.param not in DEVICES:
        pytest.skip("no CUDA device on this machine")
    return resolve_device(request.param)


@pytest.fixture(scope="session")
def kr10():
    """The KR10 R1100 sixx without a tool."""
    return load_kr10()
