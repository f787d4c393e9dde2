"""URDF generation (for pytorch-kinematics and ROS tools) from a :class:`~cfw_learn._model.RobotModel`."""

from __future__ import annotations

import numpy as np

from ._model import LINKS, Inertial, RobotModel
from ._spatial import matrix_to_rpy


def _f(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in np.ravel(v))


def _inertial(inert: Inertial) -> str:
    I = inert.I  # noqa: E741
    return (
        f'<inertial><origin xyz="{_f(inert.com)}" rpy="0 0 0"/><mass value="{inert.mass:.12g}"/>'
        f'<inertia ixx="{I[0, 0]:.12g}" ixy="{I[0, 1]:.12g}" ixz="{I[0, 2]:.12g}" iyy="{I[1, 1]:.12g}" '
        f'iyz="{I[1, 2]:.12g}" izz="{I[2, 2]:.12g}"/></inertial>'
    )


def _fixed(name: str, parent: str, child: str, T: np.ndarray) -> str:
    return (
        f'  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{_f(T[:3, 3])}" rpy="{_f(matrix_to_rpy(T[:3, :3]))}"/></joint>'
    )


def joint_origins(model: RobotModel) -> dict[str, np.ndarray]:
    """``{child link: T_parent_child (4, 4)}`` of every URDF joint (revolute and fixed), in float64.

    The URDF text carries 12 significant digits, and pytorch-kinematics 0.10 turns the ``rpy`` of each origin into a
    rotation in float32 whatever the default dtype (``urdf._convert_transform``): FK comes out 3e-8-accurate even
    as a float64 chain. :class:`~cfw_learn.Kinematics` writes these exact transforms into the chain instead.
    """
    out = {j.child: j.T_parent_origin for j in model.joints}
    out["flange"] = model.T_link6_flange
    out["tool0"] = model.T_flange_tool0
    out["ft_sensor"] = model.T_tool0_ft
    out["tcp"] = model.tool.T_ft_tcp
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def to_urdf(model: RobotModel) -> str:
    """URDF text: six revolute joints with limits, fixed ``flange``, ``tool0``, ``ft_sensor``, ``tcp``."""
    out = ['<?xml version="1.0"?>', f'<robot name="{model.name}">']
    for link in LINKS:
        out.append(f'  <link name="{link}">{_inertial(model.inertials[link])}</link>')
    for j in model.joints:
        out.append(
            f'  <joint name="{j.name}" type="revolute"><parent link="{j.parent}"/><child link="{j.child}"/>'
            f'<origin xyz="{_f(j.origin_xyz)}" rpy="{_f(j.origin_rpy)}"/><axis xyz="{_f(j.axis)}"/>'
            f'<limit lower="{j.lower:.12g}" upper="{j.upper:.12g}" velocity="{j.velocity:.12g}" effort="0"/>'
            "</joint>"
        )
    out.append('  <link name="flange"/>')
    out.append('  <link name="tool0"/>')
    out.append(f'  <link name="ft_sensor">{_inertial(model.tool.inertial)}</link>')
    out.append('  <link name="tcp"/>')
    out.append(_fixed("link_6-flange", "link_6", "flange", model.T_link6_flange))
    out.append(_fixed("flange-tool0", "flange", "tool0", model.T_flange_tool0))
    out.append(_fixed("tool0-ft_sensor", "tool0", "ft_sensor", model.T_tool0_ft))
    out.append(_fixed("ft_sensor-tcp", "ft_sensor", "tcp", model.tool.T_ft_tcp))
    out.append("</robot>")
    return "\n".join(out) + "\n"
