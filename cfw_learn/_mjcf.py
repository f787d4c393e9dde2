"""MJCF generation for MuJoCo / MuJoCo Warp from a :class:`~cfw_learn._model.RobotModel`.

Bodies ``base_link, link_1 … link_6`` carry the inertials and capsule geoms; ``tool`` is welded to
``link_6`` at the sensor's measuring frame and carries the tool inertial, the ``ft_sensor`` site (MuJoCo
``force``/``torque`` sensors there measure the wrench the tool exerts on the wrist, in the site frame)
and the ``tcp`` site. Sites ``flange`` and ``tool0`` mark the ROS frames. Each joint has a position
actuator (``ctrlrange`` = joint limits), i.e. the joint-position-controlled arm seen through RSI.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from ._model import LINKS, Capsule, Inertial, RobotModel
from ._spatial import matrix_to_quat

# Reflected rotor inertia (kg·m²) and position-servo gains per joint: assumptions chosen so the stiff
# servos are stable at a 2 ms step (ω·dt < 0.5 with the armature) while tracking within ~1 mrad.
ARMATURE = (2.0, 2.0, 1.0, 0.2, 0.2, 0.1)
KP = (2.0e4, 2.0e4, 1.0e4, 2.0e3, 2.0e3, 1.0e3)


def _f(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in np.ravel(v))


def _quat_wxyz(R: np.ndarray) -> str:
    x, y, z, w = matrix_to_quat(np.asarray(R, float))
    return _f([w, x, y, z])


def _inertial_xml(inert: Inertial) -> str:
    I = inert.I  # noqa: E741
    full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    return f'<inertial pos="{_f(inert.com)}" mass="{inert.mass:.12g}" fullinertia="{_f(full)}"/>'


def _capsule_xml(name: str, cap: Capsule, rgba: str) -> str:
    return (
        f'<geom name="{name}" type="capsule" fromto="{_f(cap.p0)} {_f(cap.p1)}" size="{cap.radius:.12g}" '
        f'rgba="{rgba}"/>'
    )


def to_mjcf(
    model: RobotModel,
    timestep: float = 0.002,
    gravity: bool = True,
    actuators: bool = True,
    kp: tuple[float, ...] = KP,
    damping_ratio: float = 1.0,
    armature: tuple[float, ...] = ARMATURE,
    extra_worldbody: str = "",
    extra_tool: str = "",
    extra_xml: str = "",
) -> str:
    """MJCF text of the arm.

    Args:
        model: The robot (with its tool).
        timestep: Physics step in s.
        gravity: Standard gravity on (``True``) or off.
        actuators: Add one position actuator per joint.
        kp: Position-servo stiffness per joint (N·m/rad).
        damping_ratio: Servo damping ``kv = 2·ζ·sqrt(kp·armature)``.
        armature: Reflected rotor inertia per joint (kg·m²).
        extra_worldbody: XML appended inside ``<worldbody>`` (environments, obstacles).
        extra_tool: XML appended inside the ``tool`` body (e.g. a contact geom at the tcp).
        extra_xml: XML appended inside ``<mujoco>`` (e.g. equality or extra sensors).
    """
    if timestep <= 0:
        raise ValueError(f"timestep must be > 0 s, got {timestep}")
    if len(kp) != model.dof or len(armature) != model.dof:
        raise ValueError(f"kp and armature need {model.dof} entries, got {len(kp)} and {len(armature)}")
    g = "0 0 -9.81" if gravity else "0 0 0"
    lines = [
        f'<mujoco model="{model.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep:.12g}" gravity="{g}" integrator="implicitfast"/>',
        '  <default><geom contype="0" conaffinity="0" group="1"/><site group="4"/></default>',
        "  <worldbody>",
        '    <body name="base_link">',
        "      " + _inertial_xml(model.inertials["base_link"]),
        "      " + _capsule_xml("base_link_capsule", model.capsules["base_link"], "1 .5 0 1"),
    ]
    indent = "    "
    for k, (j, link) in enumerate(zip(model.joints, LINKS[1:], strict=True)):
        T = j.T_parent_origin
        indent += "  "
        lines.append(f'{indent}<body name="{link}" pos="{_f(T[:3, 3])}" quat="{_quat_wxyz(T[:3, :3])}">')
        lines.append(
            f'{indent}  <joint name="{j.name}" type="hinge" axis="{_f(j.axis)}" range="{j.lower:.12g} '
            f'{j.upper:.12g}" armature="{armature[k]:.12g}"/>'
        )
        lines.append(f"{indent}  " + _inertial_xml(model.inertials[link]))
        lines.append(f"{indent}  " + _capsule_xml(f"{link}_capsule", model.capsules[link], "1 .5 0 1"))
    # Fixed frames after link_6
    T_l6_fl = model.T_link6_flange
    T_l6_t0 = T_l6_fl @ model.T_flange_tool0
    T_l6_ft = T_l6_t0 @ model.T_tool0_ft
    tool, T_ft_tcp = model.tool, model.tool.T_ft_tcp
    inner = indent + "  "
    lines += [
        f'{inner}<site name="flange" pos="{_f(T_l6_fl[:3, 3])}" quat="{_quat_wxyz(T_l6_fl[:3, :3])}"/>',
        f'{inner}<site name="tool0" pos="{_f(T_l6_t0[:3, 3])}" quat="{_quat_wxyz(T_l6_t0[:3, :3])}"/>',
        f'{inner}<body name="tool" pos="{_f(T_l6_ft[:3, 3])}" quat="{_quat_wxyz(T_l6_ft[:3, :3])}">',
        f"{inner}  " + _inertial_xml(tool.inertial),
        f'{inner}  <site name="ft_sensor" size="0.01"/>',
        f'{inner}  <site name="tcp" pos="{_f(T_ft_tcp[:3, 3])}" quat="{_quat_wxyz(T_ft_tcp[:3, :3])}" size="0.005"/>',
    ]
    sensor_cap = Capsule((0.0, 0.0, -model.ft.thickness), (0.0, 0.0, 0.0), model.ft.radius)
    lines.append(f"{inner}  " + _capsule_xml("ft_sensor_capsule", sensor_cap, ".3 .3 .3 1"))
    if tool.capsule is not None:
        lines.append(f"{inner}  " + _capsule_xml("tool_capsule", tool.capsule, ".2 .6 .9 1"))
    if extra_tool:
        lines.append(extra_tool)
    lines.append(f"{inner}</body>")
    for _ in range(model.dof):
        lines.append(f"{indent}</body>")
        indent = indent[:-2]
    lines.append("    </body>")
    if extra_worldbody:
        lines.append(extra_worldbody)
    lines.append("  </worldbody>")
    if actuators:
        lines.append("  <actuator>")
        for k, j in enumerate(model.joints):
            kv = 2.0 * damping_ratio * np.sqrt(kp[k] * armature[k])
            lines.append(
                f'    <position name="{j.name}_servo" joint={quoteattr(j.name)} kp="{kp[k]:.12g}" '
                f'kv="{kv:.12g}" ctrlrange="{j.lower:.12g} {j.upper:.12g}"/>'
            )
        lines.append("  </actuator>")
    lines += [
        "  <sensor>",
        '    <force name="ft_force" site="ft_sensor"/>',
        '    <torque name="ft_torque" site="ft_sensor"/>',
        "  </sensor>",
    ]
    if extra_xml:
        lines.append(extra_xml)
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"
