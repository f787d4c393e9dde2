"""The KR10 R1100 sixx model: one facts table → joints, limits, inertials, capsules, tool.

``load_kr10()`` reads ``data/kr10_facts.yaml`` (a copy of ``shared/data/kr10_facts.yaml``) and returns a
:class:`RobotModel`. The MJCF (MuJoCo / MuJoCo Warp) and the URDF (pytorch-kinematics) are generated
from this one object (:mod:`cfw_learn._mjcf`, :mod:`cfw_learn._urdf`), and the tests check them against
each other and against the Warp kernels.

Frames (base frame = ``base_link``): ``base_link, link_1 … link_6, flange, tool0, ft_sensor, tcp``.
``tool0`` is the ROS tool frame (z out of the flange); ``ft_sensor`` is the F/T sensor's measuring frame
on its tool side, ``ft.thickness`` along ``tool0`` z; the tool is mounted there and ``tcp`` is its tip.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources

import numpy as np
import yaml

from ._spatial import make_transform, rpy_to_matrix

FRAMES: tuple[str, ...] = (
    "base_link",
    "link_1",
    "link_2",
    "link_3",
    "link_4",
    "link_5",
    "link_6",
    "flange",
    "tool0",
    "ft_sensor",
    "tcp",
)
"""Frame names, in the order of the ``frames`` axis of every forward-kinematics result."""

LINKS: tuple[str, ...] = FRAMES[:7]
"""The moving-chain links that carry inertia and a collision capsule (``tool`` has its own)."""


@dataclass(frozen=True)
class Joint:
    """A revolute joint: fixed origin in the parent link, then rotation about ``axis`` (child frame)."""

    name: str
    parent: str
    child: str
    origin_xyz: tuple[float, float, float]
    origin_rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float
    velocity: float

    @property
    def T_parent_origin(self) -> np.ndarray:
        """Fixed transform ``(4, 4)`` from the parent link to the joint frame at ``q = 0``."""
        return make_transform(rpy_to_matrix(np.array(self.origin_rpy)), np.array(self.origin_xyz))


@dataclass(frozen=True)
class Capsule:
    """Segment ``p0–p1`` (in its link frame) swept by a sphere of ``radius`` (metres)."""

    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Inertial:
    """Mass (kg), centre of mass (link frame, m) and inertia about the CoM (link axes, kg·m²)."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]  # 3x3 rows

    @property
    def I(self) -> np.ndarray:  # noqa: N802,E743 - physics notation
        """Inertia tensor ``(3, 3)`` about the CoM."""
        return np.array(self.inertia, dtype=float)


def cylinder_inertial(mass: float, radius: float, length: float, com_z: float) -> Inertial:
    """Solid cylinder along z with its CoM at ``(0, 0, com_z)``: the tool inertia proxy."""
    ixx = mass * (3 * radius**2 + length**2) / 12.0
    izz = 0.5 * mass * radius**2
    return Inertial(mass, (0.0, 0.0, com_z), ((ixx, 0, 0), (0, ixx, 0), (0, 0, izz)))


@dataclass(frozen=True)
class FTSensor:
    """The wrist force/torque sensor between flange and tool (ATI-Gamma-like defaults, an assumption)."""

    thickness: float = 0.0333
    mass: float = 0.255
    radius: float = 0.0375


@dataclass(frozen=True)
class Tool:
    """A tool mounted on the F/T sensor.

    All geometry is in the ``ft_sensor`` frame (z away from the flange). ``tcp_xyz``/``tcp_rpy`` give
    the tool-tip frame; ``capsule`` is the conservative collision volume (``None``: nothing beyond the
    sensor).
    """

    name: str
    inertial: Inertial
    tcp_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    capsule: Capsule | None = None

    @property
    def T_ft_tcp(self) -> np.ndarray:
        """Transform ``(4, 4)`` from the sensor frame to the tool tip."""
        return make_transform(rpy_to_matrix(np.array(self.tcp_rpy)), np.array(self.tcp_xyz))


def _tool(name: str, mass: float, radius: float, length: float, tcp_z: float) -> Tool:
    return Tool(
        name,
        cylinder_inertial(mass, radius, length, length / 2),
        (0.0, 0.0, tcp_z),
        (0.0, 0.0, 0.0),
        Capsule((0.0, 0.0, 0.0), (0.0, 0.0, length), radius),
    )


# Tool presets. Masses/sizes are engineering assumptions for the thesis' tools (documented in README):
# the orbital sander weighs ~3 kg (thesis §6.1.1.2: "~30 N"); drill = Proxxon-class bench drill; the
# plastering knife mount carries the camera and a ~80 mm spring-steel blade.
TOOLS: dict[str, Tool] = {
    "none": Tool("none", Inertial(1e-3, (0.0, 0.0, 0.0), ((1e-7, 0, 0), (0, 1e-7, 0), (0, 0, 1e-7)))),
    "drill": _tool("drill", mass=1.2, radius=0.040, length=0.180, tcp_z=0.200),
    "sander": _tool("sander", mass=3.0, radius=0.075, length=0.120, tcp_z=0.130),
    "knife_mount": _tool("knife_mount", mass=1.0, radius=0.060, length=0.200, tcp_z=0.220),
}


@dataclass(frozen=True)
class RobotModel:
    """Kinematic and dynamic description of a 6-axis arm with F/T sensor and tool.

    Attributes:
        name: Model name.
        joints: The six revolute joints, base to wrist.
        T_link6_flange: Fixed ``(4, 4)`` from ``link_6`` to ``flange``.
        T_flange_tool0: Fixed ``(4, 4)`` from ``flange`` to ``tool0``.
        inertials: Per link of :data:`LINKS` (``kr10_r1100_2_proxy_S6`` from the facts file).
        capsules: Per link of :data:`LINKS` (conservative, from the facts file).
        ft: The F/T sensor.
        tool: The mounted tool.
    """

    name: str
    joints: tuple[Joint, ...]
    T_link6_flange: np.ndarray = field(repr=False)
    T_flange_tool0: np.ndarray = field(repr=False)
    inertials: dict[str, Inertial] = field(repr=False)
    capsules: dict[str, Capsule] = field(repr=False)
    ft: FTSensor = FTSensor()
    tool: Tool = TOOLS["none"]

    @property
    def dof(self) -> int:
        """Number of joints (6)."""
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        """Joint names, ``joint_a1 … joint_a6``."""
        return [j.name for j in self.joints]

    @property
    def q_lower(self) -> np.ndarray:
        """Lower joint limits ``(6,)`` in rad."""
        return np.array([j.lower for j in self.joints])

    @property
    def q_upper(self) -> np.ndarray:
        """Upper joint limits ``(6,)`` in rad."""
        return np.array([j.upper for j in self.joints])

    @property
    def qd_max(self) -> np.ndarray:
        """Joint speed limits ``(6,)`` in rad/s."""
        return np.array([j.velocity for j in self.joints])

    @property
    def T_tool0_ft(self) -> np.ndarray:
        """Fixed ``(4, 4)`` from ``tool0`` to the sensor's measuring frame."""
        return make_transform(np.eye(3), np.array([0.0, 0.0, self.ft.thickness]))

    def fixed_chain(self) -> np.ndarray:
        """The four fixed transforms after ``link_6`` ``(4, 4, 4)``: flange, tool0, ft_sensor, tcp."""
        return np.stack([self.T_link6_flange, self.T_flange_tool0, self.T_tool0_ft, self.tool.T_ft_tcp])

    def with_tool(self, tool: str | Tool) -> RobotModel:
        """A copy with another tool (a preset name from :data:`TOOLS` or a :class:`Tool`)."""
        if isinstance(tool, str):
            if tool not in TOOLS:
                raise ValueError(f"tool {tool!r} is not a preset; expected one of {sorted(TOOLS)}")
            tool = TOOLS[tool]
        if not isinstance(tool, Tool):
            raise ValueError(f"tool must be a preset name or a Tool, got {type(tool).__name__}")
        if tool.inertial.mass <= 0 or not math.isfinite(tool.inertial.mass):
            raise ValueError(f"tool.inertial.mass must be finite and > 0 kg, got {tool.inertial.mass}")
        return dataclasses.replace(self, tool=tool)

    def random_q(self, n: int, rng: np.random.Generator | int | None = None, margin: float = 0.0) -> np.ndarray:
        """``n`` uniform random in-limit configurations ``(n, 6)`` (``margin`` rad inside each limit)."""
        rng = np.random.default_rng(rng)
        return rng.uniform(self.q_lower + margin, self.q_upper - margin, size=(n, self.dof))

    def check_q(self, q, name: str = "q", enforce_limits: bool = False):
        """Validate joint vectors: shape ``(B, 6)`` (or ``(6,)``), finite, and optionally within limits.

        A ``torch.Tensor`` is checked where it lives (one device→host sync for the verdict, no copy of the
        batch) and returned as is; anything else is returned as a float64 ``numpy`` array.

        Raises:
            ValueError: naming ``name``, the expected shape/range and the offending value.
        """
        if hasattr(q, "detach"):  # torch.Tensor
            if q.ndim not in (1, 2) or q.shape[-1] != self.dof:
                raise ValueError(f"{name} must have shape (B, {self.dof}) or ({self.dof},), got {tuple(q.shape)}")
            if not q.is_floating_point():
                raise ValueError(f"{name} must be a floating tensor, got dtype {q.dtype}")
            ok = bool(q.isfinite().all())
            if ok and enforce_limits:
                lo = q.new_tensor(self.q_lower)
                hi = q.new_tensor(self.q_upper)
                ok = bool(((q >= lo) & (q <= hi)).all())
            if not ok:  # error path only: find and name the offending entry on the host
                self.check_q(q.detach().cpu().double().numpy(), name, enforce_limits)
            return q
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a numeric array of shape (B, {self.dof}), got {q!r:.60}") from None
        if q.ndim not in (1, 2) or q.shape[-1] != self.dof:
            raise ValueError(f"{name} must have shape (B, {self.dof}) or ({self.dof},), got {q.shape}")
        bad = ~np.isfinite(q)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} must be finite; {name}[{idx}] = {q[idx]}")
        if enforce_limits:
            out = (q < self.q_lower) | (q > self.q_upper)
            if out.any():
                idx = tuple(int(i) for i in np.argwhere(out)[0])
                j = idx[-1]
                raise ValueError(
                    f"{name}[{idx}] = {q[idx]:.6f} rad is outside the {self.joints[j].name} range "
                    f"[{self.q_lower[j]:.6f}, {self.q_upper[j]:.6f}]"
                )
        return q

    def to_mjcf(self, **kwargs) -> str:
        """MJCF text for MuJoCo / MuJoCo Warp; see :func:`cfw_learn._mjcf.to_mjcf` for options."""
        from ._mjcf import to_mjcf

        return to_mjcf(self, **kwargs)

    def to_urdf(self) -> str:
        """URDF text for pytorch-kinematics (and ROS tools)."""
        from ._urdf import to_urdf

        return to_urdf(self)


def _inertial(entry: dict) -> Inertial:
    i = entry["I_com"]
    rows = (
        (i["ixx"], i["ixy"], i["ixz"]),
        (i["ixy"], i["iyy"], i["iyz"]),
        (i["ixz"], i["iyz"], i["izz"]),
    )
    return Inertial(float(entry["mass"]), tuple(entry["com"]), rows)


@lru_cache(maxsize=1)
def _facts() -> dict:
    text = resources.files("cfw_learn").joinpath("data/kr10_facts.yaml").read_text()
    return yaml.safe_load(text)["kr10_r1100_sixx"]


def _vec3(v) -> tuple[float, float, float]:
    x, y, z = map(float, v)
    return (x, y, z)


def load_kr10(tool: str | Tool = "none", ft: FTSensor | None = None) -> RobotModel:
    """The KR10 R1100 sixx from the facts table, with an F/T sensor and an optional tool.

    Inertials: the KUKA CAD values of the KR10 R1100-2 re-expressed in these link frames
    (``kr10_r1100_2_proxy_S6``), which the facts file recommends as the best public proxy.
    """
    f = _facts()
    joints = tuple(
        Joint(
            j["name"],
            j["parent"],
            j["child"],
            _vec3(j["origin_xyz"]),
            _vec3(j["origin_rpy"]),
            _vec3(j["axis"]),
            float(j["lower"]),
            float(j["upper"]),
            float(j["velocity"]),
        )
        for j in f["joints"]
    )
    fixed = {fr["name"]: fr for fr in f["fixed_frames"]}

    def tf(name: str) -> np.ndarray:
        fr = fixed[name]
        return make_transform(rpy_to_matrix(np.array(fr["origin_rpy"], float)), np.array(fr["origin_xyz"], float))

    proxy = f["inertials"]["kr10_r1100_2_proxy_S6"]
    caps = f["collision_capsules"]
    model = RobotModel(
        name="kr10r1100sixx",
        joints=joints,
        T_link6_flange=tf("flange"),
        T_flange_tool0=tf("tool0"),
        inertials={n: _inertial(proxy[n]) for n in LINKS},
        capsules={n: Capsule(tuple(caps[n]["p0"]), tuple(caps[n]["p1"]), float(caps[n]["r"])) for n in LINKS},
        ft=ft or FTSensor(),
    )
    return model.with_tool(tool)
