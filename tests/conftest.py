"""Shared fixtures: the one device fixture (cpu always, cuda when present), the KR10 model."""

from __future__ import annotations

import numpy as np
import pytest

from cfw_learn import cuda_device_count, load_kr10, resolve_device

DEVICES = ["cpu"] + (["cuda:0"] if cuda_device_count() > 0 else [])


@pytest.fixture(params=["cpu", "cuda:0"])
def device(request):
    """Each test that takes ``device`` runs on the CPU, and on CUDA when a GPU is present (else skipped)."""
    if request.param not in DEVICES:
        pytest.skip("no CUDA device on this machine")
    return resolve_device(request.param)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module: on a loaded 2-core CI runner two OpenMP threads stall each other
    (training and latency tests ran ~50–100× slower). Use with ``pytestmark = pytest.mark.usefixtures(...)``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def kr10():
    """The KR10 R1100 sixx without a tool."""
    return load_kr10()


@pytest.fixture
def random_contact_params():
    """Factory ``(n, rng_or_seed) -> controllers.ContactParams``: random §3.3 robot–sensor–environment sets.

    Ranges: masses 0.1–5 kg, robot/environment stiffness 1e3–1e4 N/m, sensor stiffness 1e3–10^7.5 N/m.
    """
    import controllers

    def make(n: int, rng=0):
        rng = np.random.default_rng(rng)
        return controllers.ContactParams(
            m_r=rng.uniform(0.5, 5, n),
            K_r=rng.uniform(1e3, 1e4, n),
            b_r=rng.uniform(10, 200, n),
            m_s=rng.uniform(0.1, 1, n),
            K_s=10 ** rng.uniform(3, 7.5, n),
            b_s=rng.uniform(1, 200, n),
            m_e=rng.uniform(0.5, 5, n),
            K_e=rng.uniform(1e3, 1e4, n),
            b_e=rng.uniform(1, 200, n),
            b_1=rng.uniform(0, 50, n),
        )

    return make
