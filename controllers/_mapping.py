"""How the control wrench moves the virtual robot: the two mappings of §3.2.2 as strategy objects.

A mapping turns the control wrench ``F_ctrl`` (base axes, at the tcp) into the right-hand side of the virtual
robot's dynamics and settles the integrated velocity after the command limits. The
:class:`~controllers.ComplianceController` holds one (``controller.mapping``) chosen by
``ComplianceConfig.mapping``:

* :class:`ForwardDynamicsMapping` (``"fd"``, Eq 3.7–3.8): ``q̈ = f_FD(q, q̇, F_ctrl)`` through the Warp kernel of
  :mod:`controllers._forward_dynamics` on the concentrated-mass model; the integrated velocity ``u`` is ``q̇``;
* :class:`JacobianMapping` (``"jacobian"``, Eq 3.9–3.10): ``Ẍ = I_r⁻¹ F_ctrl`` in Cartesian space, ``u`` is the
  tcp twist ``[v; ω]`` (base axes) and ``q̇ = J⁺ u`` with damped least squares (:func:`~controllers.damped_pinv`).

Both run as launches and tensor arithmetic only (no host synchronization): capturable in a CUDA graph.
"""

from __future__ import annotations

import torch

from cfw_learn import mm, mv

from ._dls import damped_pinv
from ._forward_dynamics import ForwardDynamics, virtual_model

__all__ = ["ForwardDynamicsMapping", "JacobianMapping", "make_mapping"]


class ForwardDynamicsMapping:
    """``mapping="fd"``: the forward dynamics of the virtual arm (Eq 3.7–3.8).

    Attributes:
        fd: The :class:`~controllers.ForwardDynamics` of the virtual model (its kinematics is the controller's).
    """

    name = "fd"

    def __init__(self, controller):
        c, g = controller.config, controller.config.gains
        vm = virtual_model(controller.model, g.mass, g.inertia_matrix(), c.link_mass, c.link_inertia)
        self.fd = ForwardDynamics(vm, controller.device, controller.dtype, compute_dtype=controller.dtype)
        self._c = c.joint_damping

    def twist(self, J: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Tcp twist ``[v; ω]`` (base axes) of the integrated velocity ``u = q̇``."""
        return mv(J, u)

    def derivative(self, controller, frames, J, R, u, F_base):
        """``(qdot_of, u̇)``: ``q̇ = u`` and ``u̇ = q̈ = f_FD(q, u, F_base)`` (minus the joint damping)."""
        qdd, _, _ = self.fd.from_frames(
            frames.contiguous(), u.contiguous(), F_base.contiguous(), controller.mass, controller.inertia
        )
        if self._c > 0:
            qdd = qdd - self._c * u
        return (lambda v: v), qdd

    def settle(self, controller, q0, q_new, u, limited, J0):
        """After the limits: clamp ``q̇`` to the speed limits and stop joints pushing into a position limit."""
        qd_max = controller.qd_max
        u = torch.maximum(torch.minimum(u, qd_max), -qd_max)
        at_hi = (q_new >= controller.q_hi) & (u > 0)
        at_lo = (q_new <= controller.q_lo) & (u < 0)
        return torch.where(at_hi | at_lo, 0.0, u)


class JacobianMapping:
    """``mapping="jacobian"``: the virtual mass in Cartesian space, ``q̇ = J⁺ Ẋ`` (Eq 3.9–3.10)."""

    name = "jacobian"

    def __init__(self, controller):
        c = controller.config
        self._c, self._th, self._lam = c.joint_damping, c.dls_threshold, c.dls_lambda

    def twist(self, J: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The integrated velocity is the tcp twist itself."""
        return u

    def derivative(self, controller, frames, J, R, u, F_base):
        """``(qdot_of, u̇)``: ``q̇ = J⁺ u`` (damped least squares) and ``u̇ = I_r⁻¹ F_base`` (base axes)."""
        acc_lin = F_base[:, :3] / controller.mass[:, None]
        Iinv_base = mm(mm(R, controller.inertia_inv), R.mT)
        udot = torch.cat([acc_lin, mv(Iinv_base, F_base[:, 3:])], -1)
        if self._c > 0:
            udot = udot - self._c * u
        Jp = damped_pinv(J, self._th, self._lam)
        return (lambda v: mv(Jp, v)), udot

    def settle(self, controller, q0, q_new, u, limited, J0):
        """A limited world continues with the twist its clipped command realized."""
        return torch.where(limited[:, None], mv(J0, (q_new - q0) / controller.config.cycle), u)


def make_mapping(controller):
    """The mapping object for ``controller.config.mapping``."""
    return {"fd": ForwardDynamicsMapping, "jacobian": JacobianMapping}[controller.config.mapping](controller)
