"""Knife–surface contact: the closed-form elastica against scipy's BVP, and the table's inverse against it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import knife_net as kn

EI, L = kn.KnifeParams().ei_nm2, 100.0


def test_quadrature_elastica_equals_the_bvp_solution():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.02, 3.0, 12)
    b = np.radians(rng.uniform(-10.0, 60.0, 12))
    dx, dz, phi = kn.elastica_quad(torch.as_tensor(a), torch.as_tensor(b))
    for i in range(12):
        F = a[i] * EI / (L * 1e-3) ** 2
        r = kn.elastica_tip(L, EI, (-F * math.sin(b[i]), F * math.cos(b[i])))
        np.testing.assert_allclose([float(dx[i]) * L, float(dz[i]) * L, math.degrees(float(phi[i]))],
                                   [r.dx_mm, r.dz_mm, r.dphi_deg], atol=1e-6, err_msg=f"case {i}")  # fmt: skip


@pytest.fixture(scope="module")
def table():
    return kn.ContactTable(mu=0.3)


def test_solve_inverts_the_contact_condition(table):
    """Pressing the tip so that an exact elastica (of a known load) just touches gives that load back."""
    rng = np.random.default_rng(4)
    th = np.radians(rng.uniform(30.0, 60.0, 10))
    a = rng.uniform(0.1, 2.5, 10)
    beta = th - math.atan(0.3)
    gaps, want = [], []
    for i in range(10):
        F = a[i] * EI / (L * 1e-3) ** 2
        r = kn.elastica_tip(L, EI, (-F * math.sin(beta[i]), F * math.cos(beta[i])))
        # tip height over the mount along n = (1 - dx) L (-sin θ) + dz L cos θ
        gaps.append(1e-3 * ((L - r.dx_mm) * -math.sin(th[i]) + r.dz_mm * math.cos(th[i])))
        want.append([r.dx_mm, r.dz_mm, r.dphi_deg])
    t = lambda v: torch.as_tensor(np.asarray(v, float))  # noqa: E731
    c = table.solve(t(th), t(gaps), t(np.full(10, L)), t(np.full(10, EI)))
    np.testing.assert_allclose(c.alpha.numpy(), a, rtol=5e-3, atol=2e-3)
    np.testing.assert_allclose(c.shape.numpy(), want, atol=0.05)  # bilinear table: 1° x 0.025 grid
    assert bool(c.in_contact.all()) and not bool(c.overload.any())
    F = np.hypot(*c.force_m.numpy().T)
    np.testing.assert_allclose(F, c.alpha.numpy() * EI / (L * 1e-3) ** 2, rtol=1e-12)
    np.testing.assert_allclose(c.normal_n.numpy() * math.sqrt(1 + 0.3**2), F, rtol=1e-12)


def test_no_contact_and_overload_are_flagged(table):
    t = lambda v: torch.as_tensor(np.asarray(v, float))  # noqa: E731
    th = t([math.radians(45.0)] * 2)
    c = table.solve(th, t([-0.09, 0.05]), t([L, L]), t([EI, EI]))  # far below the tip / far above the mount
    assert c.in_contact.tolist() == [False, True] and c.overload.tolist() == [False, True]
    assert float(c.alpha[0]) == 0.0 and float(c.normal_n[0]) == 0.0


def test_bad_table_arguments():
    with pytest.raises(ValueError, match="mu"):
        kn.ContactTable(mu=-0.1)
    with pytest.raises(ValueError, match="theta_deg"):
        kn.ContactTable(theta_deg=(50.0, 40.0))
