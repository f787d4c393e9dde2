"""The capturable compliance step: state written in place, no host synchronization, CUDA-graph replay == eager.

On the CPU: the state tensors keep their storage across steps, bad input is held on the device, and
:class:`controllers.CapturedStep` steps eagerly. On CUDA (skipped without a GPU): the eager capturable step runs
under ``torch.cuda.set_sync_debug_mode("error")`` (any host synchronization raises), a captured step replays the
same numbers as eager stepping (1e-12, float64) for both mappings and integrators, and the env's whole-cycle graph
equals its eager step (1e-6) with the controller variants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

import envs
from cfw_learn import load_kr10
from controllers import CapturedStep, ComplianceConfig, ComplianceController, ComplianceGains

Q0 = np.array([0.3, -1.3, 1.7, 0.2, 1.0, 0.4])
VARIANTS = [("fd", "rk4"), ("fd", "semi_implicit_euler"), ("jacobian", "rk4"), ("jacobian", "semi_implicit_euler")]


def _controller(device, mapping, integrator, B=4):
    g = ComplianceGains.critically_damped((800, 1200, 1000, 40, 60, 50), mass=4.0, zeta=0.8, kp=(1.2,) * 6,
                                          kd=(0.002,) * 6)  # fmt: skip
    cfg = ComplianceConfig(mapping=mapping, integrator=integrator, gains=g, capturable=True, on_bad_input="hold")
    c = ComplianceController(load_kr10("sander"), cfg, n_envs=B, device=device)
    rng = np.random.default_rng(4)
    q0 = torch.tensor(Q0 + rng.uniform(-0.2, 0.2, (B, 6)), device=device.torch)
    return c, c.reset(q0)


def _inputs(c, st, k):
    X = st.T_base_tcp.clone() if k == 0 else None
    F = 5.0 * torch.sin(torch.arange(6 * c.n_envs, device=c.device.torch, dtype=c.dtype).reshape(c.n_envs, 6) + k)
    return X, F, 0.3 * F


def test_capturable_config_needs_hold():
    with pytest.raises(ValueError, match="on_bad_input"):
        ComplianceConfig(capturable=True).validate()
    c = ComplianceController(load_kr10(), n_envs=1)
    with pytest.raises(ValueError, match="capturable=True"):
        CapturedStep(c, c.reset(Q0))


@pytest.mark.parametrize(("mapping", "integrator"), VARIANTS[::3])
def test_state_is_written_in_place_and_bad_input_held_on_device(mapping, integrator):
    from cfw_learn import resolve_device

    c, st = _controller(resolve_device("cpu"), mapping, integrator)
    ptrs = {f.name: getattr(st, f.name).data_ptr() for f in dataclasses.fields(st)}
    X, F, Fd = _inputs(c, st, 0)
    X[:, 0, 3] += 0.01
    for _ in range(3):
        c.step(st, X, F, Fd)
    F_bad = F.clone()
    F_bad[2, 1] = math.nan
    q = c.step(st, X, F_bad, Fd)
    assert {f.name: getattr(st, f.name).data_ptr() for f in dataclasses.fields(st)} == ptrs, "state rebound"
    assert int(st.steps) == 4 and st.fault.tolist() == [False, False, True, False]
    assert bool(torch.isfinite(q).all())
    # the masked restart of the envs: world 2 back at q0 at rest, the others untouched
    q_before = st.q.clone()
    mask = torch.tensor([False, False, True, False])
    c.reset(torch.tensor(Q0), state=st, mask=mask)
    assert not bool(st.fault.any()) and torch.equal(st.q[2], torch.tensor(Q0)) and float(st.u[2].abs().max()) == 0
    assert torch.equal(st.q[[0, 1, 3]], q_before[[0, 1, 3]])
    np.testing.assert_allclose(st.T_base_tcp[2].numpy(), c.tcp_pose(torch.tensor(Q0)[None])[0].numpy(), atol=0)


def test_captured_step_on_cpu_is_the_eager_step():
    from cfw_learn import resolve_device

    dev = resolve_device("cpu")
    a, sa = _controller(dev, "fd", "rk4")
    b, sb = _controller(dev, "fd", "rk4")
    cap = CapturedStep(b, sb)
    assert not cap.captured
    X = sa.T_base_tcp.clone()
    X[:, 2, 3] += 0.01
    cap.X_d.copy_(X)
    for k in range(5):
        _, F, Fd = _inputs(a, sa, k + 1)
        cap.F_sens.copy_(F)
        cap.F_d.copy_(Fd)
        np.testing.assert_array_equal(cap().numpy(), a.step(sa, X, F, Fd).numpy())


def _cuda():
    from cfw_learn import cuda_device_count, resolve_device

    if cuda_device_count() == 0:
        pytest.skip("no CUDA device on this machine")
    return resolve_device("cuda:0")


@pytest.mark.parametrize(("mapping", "integrator"), VARIANTS)
def test_cuda_eager_step_makes_no_host_sync(mapping, integrator):
    dev = _cuda()
    c, st = _controller(dev, mapping, integrator)
    X, F, Fd = _inputs(c, st, 0)
    c.step(st, X, F, Fd)  # compile and warm up outside the check
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):
            c.step(st, X, F, Fd)
    finally:
        torch.cuda.set_sync_debug_mode("default")


@pytest.mark.parametrize(("mapping", "integrator"), VARIANTS)
def test_cuda_graph_replay_equals_eager(mapping, integrator):
    dev = _cuda()
    a, sa = _controller(dev, mapping, integrator)
    b, sb = _controller(dev, mapping, integrator)
    cap = CapturedStep(b, sb)
    assert cap.captured
    X = sa.T_base_tcp.clone()
    X[:, :3, 3] += torch.tensor([0.01, -0.02, 0.005], device=dev.torch, dtype=X.dtype)
    cap.X_d.copy_(X)
    for k in range(30):
        _, F, Fd = _inputs(a, sa, k + 1)
        cap.F_sens.copy_(F)
        cap.F_d.copy_(Fd)
        if k == 10:  # gains changed between replays: the graph reads the live gain tensors
            for c in (a, b):
                c.set_gains(stiffness=torch.full((6,), 900.0, device=dev.torch, dtype=torch.float64), env_ids=[1])
        q_graph, q_eager = cap(), a.step(sa, X, F, Fd)
        np.testing.assert_allclose(q_graph.cpu().numpy(), q_eager.cpu().numpy(), rtol=0, atol=1e-12,
                                   err_msg=f"step {k}")  # fmt: skip
    for f in dataclasses.fields(sa):
        np.testing.assert_allclose(getattr(sb, f.name).cpu().numpy(), getattr(sa, f.name).cpu().numpy(), atol=1e-12)


@pytest.mark.parametrize(("mapping", "integrator"), [("fd", "semi_implicit_euler"), ("jacobian", "rk4")])
def test_cuda_env_graph_equals_eager(mapping, integrator):
    dev = _cuda()
    ctrl = ComplianceConfig(mapping=mapping, integrator=integrator, on_bad_input="hold")
    cfg = dataclasses.replace(envs.ContactEnvConfig(), invalid_action="clip", controller=ctrl)
    cfg.sensor.noise_std = 0.0
    eager, graph = (envs.ContactBatch(cfg, 16, dev) for _ in range(2))
    for b in (eager, graph):
        b.seed(torch.arange(16))
        b.reset()
    assert graph.capture()
    graph.reset()
    eager.reset()
    for k in range(40):
        a = torch.sin(torch.arange(80, device=dev.torch, dtype=torch.float64).reshape(16, 5) * 0.37 + 0.1 * k)
        o1, r1, t1, _ = eager.step(a)
        o2, r2, t2, _ = graph.step_graph(a)
        torch.testing.assert_close(o2, o1, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(r2, r1, rtol=1e-6, atol=1e-6)
        assert torch.equal(t1, t2)
    torch.testing.assert_close(graph.state.q, eager.state.q, rtol=0, atol=1e-6)
