"""Simulated depth cameras: ray casting against boxes and the robot's capsules, with noise, rate and latency.

A :class:`DepthCamera` renders z-depth images (OpenCV pinhole, see :mod:`._camera`) of oriented
:class:`Box` obstacles and of the robot (its capsules at the capture-time configuration, so the camera
sees the robot and self-removal has something to remove). Pixels whose ray hits nothing within
``max_range`` read 0 ("no return", as real sensors report). Noise is Gaussian along the optical axis,
``σ(z) = noise_std_m + noise_rel·z``; depths are optionally quantized to ``quantum_m`` (e.g. 1 mm for a
uint16 millimetre image). ``rate_hz`` and ``latency_s`` are used by the scenario to decide when a frame is
captured and when it reaches the safety monitor.
"""

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from cfw_learn import Device, resolve_device, warp_module

from ._camera import Intrinsics, check_pose, finite_array, finite_scalar
from ._geometry import WorldCapsules, ray_box, ray_capsule

wp.set_module_options({"enable_backward": False})  # no autodiff here: the adjoints would only slow compiles


@dataclass(frozen=True)
class Box:
    """An oriented box obstacle.

    Attributes:
        center: Centre (m, world).
        half_size: Half extents along the box axes (m, each > 0).
        rotation: World-from-box rotation ``(3, 3)`` (row-major tuple of rows), identity by default.
    """

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self) -> None:
        finite_array(self.center, "box.center", (3,))
        h = finite_array(self.half_size, "box.half_size", (3,))
        if (h <= 0).any():
            raise ValueError(f"box.half_size = {self.half_size!r}: expected 3 finite half extents > 0 m")
        T = np.eye(4)
        T[:3, :3] = finite_array(self.rotation, "box.rotation", (3, 3))
        check_pose(T, "box.rotation")

    @classmethod
    def from_bounds(cls, lo, hi) -> "Box":
        """Axis-aligned box between corners ``lo`` and ``hi``."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return cls(tuple((lo + hi) / 2), tuple((hi - lo) / 2))


@dataclass(frozen=True)
class DepthCamera:
    """A simulated depth camera.

    Attributes:
        intrinsics: Pinhole intrinsics.
        T_world_cam: Camera pose ``(4, 4)`` as nested tuples (OpenCV frame, z = optical axis).
        rate_hz: Frame rate (Hz, > 0).
        latency_s: Capture-to-delivery delay (s, ≥ 0).
        phase_s: Time of the first capture (s).
        noise_std_m: Constant part of the depth noise σ (m).
        noise_rel: Part of σ proportional to depth (dimensionless).
        quantum_m: Depth quantization step (m; 0 = none).
        max_range: Rays that hit nothing closer read 0 (m).
    """

    intrinsics: Intrinsics
    T_world_cam: tuple[tuple[float, ...], ...]
    rate_hz: float = 30.0
    latency_s: float = 0.05
    phase_s: float = 0.0
    noise_std_m: float = 0.002
    noise_rel: float = 0.0
    quantum_m: float = 0.0
    max_range: float = 6.0
    _pose: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_pose", check_pose(self.T_world_cam, "camera.T_world_cam"))
        for name in ("rate_hz", "max_range"):
            v = getattr(self, name)
            if finite_scalar(v, f"camera.{name}", "a finite number > 0") <= 0:
                raise ValueError(f"camera.{name} = {v!r}: expected a finite number > 0")
        for name in ("latency_s", "phase_s", "noise_std_m", "noise_rel", "quantum_m"):
            v = getattr(self, name)
            if finite_scalar(v, f"camera.{name}", "a finite number >= 0") < 0:
                raise ValueError(f"camera.{name} = {v!r}: expected a finite number >= 0")

    @property
    def pose(self) -> np.ndarray:
        """``T_world_cam`` as a ``(4, 4)`` float64 array."""
        return self._pose.copy()


class BoxSet:
    """Boxes on a device: centres, world-from-box rotations and half extents."""

    def __init__(self, boxes: list[Box] | tuple[Box, ...], device: str | Device = "cpu"):
        boxes = list(boxes)
        if not all(isinstance(b, Box) for b in boxes):
            raise ValueError("boxes must be a list of Box")
        d = resolve_device(device).warp
        warp_module()  # Warp is initialized (quietly) at first use, never at import
        n = max(len(boxes), 1)
        c = np.zeros((n, 3), np.float32)
        R = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
        h = np.zeros((n, 3), np.float32)
        for i, b in enumerate(boxes):
            c[i], R[i], h[i] = b.center, np.asarray(b.rotation), b.half_size
        self.boxes = tuple(boxes)
        self.center = wp.array(c, dtype=wp.vec3, device=d)
        self.rot = wp.array(R, dtype=wp.mat33, device=d)
        self.half = wp.array(h, dtype=wp.vec3, device=d)
        self.n = len(boxes)


@wp.kernel
def _render_kernel(
    # Model:
    intr: wp.vec4,
    T: wp.mat44,
    box_center: wp.array(dtype=wp.vec3),
    box_rot: wp.array(dtype=wp.mat33),
    box_half: wp.array(dtype=wp.vec3),
    n_boxes: int,
    noise_std: float,
    noise_rel: float,
    quantum: float,
    max_range: float,
    seed: int,
    # Data in:
    cap_a_in: wp.array(dtype=wp.vec3),
    cap_b_in: wp.array(dtype=wp.vec3),
    cap_r_in: wp.array(dtype=float),
    n_caps: int,
    # Data out:
    depth_out: wp.array2d(dtype=float),
):
    row, col = wp.tid()
    dc = wp.vec3((float(col) - intr[2]) / intr[0], (float(row) - intr[3]) / intr[1], 1.0)
    scale = wp.length(dc)
    ro = wp.transform_point(T, wp.vec3(0.0))
    rd = wp.normalize(wp.transform_vector(T, dc))
    best = wp.float32(1.0e30)
    for i in range(n_boxes):
        Rt = wp.transpose(box_rot[i])
        t = ray_box(Rt * (ro - box_center[i]), Rt * rd, box_half[i])
        if t >= 0.0:
            best = wp.min(best, t)
    for k in range(n_caps):
        t = ray_capsule(ro, rd, cap_a_in[k], cap_b_in[k], cap_r_in[k])
        if t >= 0.0:
            best = wp.min(best, t)
    z = best / scale
    if z > max_range:
        depth_out[row, col] = 0.0
        return
    if noise_std > 0.0 or noise_rel > 0.0:
        state = wp.rand_init(seed, row * depth_out.shape[1] + col)
        z = z + (noise_std + noise_rel * z) * wp.randn(state)
    if quantum > 0.0:
        z = wp.round(z / quantum) * quantum
    depth_out[row, col] = wp.max(z, 0.0)


def render_depth(
    camera: DepthCamera,
    boxes: BoxSet,
    capsules: WorldCapsules | None = None,
    seed: int = 0,
    out: wp.array | None = None,
    row: int = 0,
) -> wp.array:
    """Render one z-depth image ``(H, W)`` float32 (m; 0 = no return) on the boxes' device.

    Args:
        camera: The camera.
        boxes: Obstacles.
        capsules: The robot (row ``row`` of these capsules is drawn), ``None`` for no robot.
        seed: Noise seed (use a new one per frame).
        out: Preallocated ``wp.array2d(float)`` of shape ``(H, W)``.
        row: Which configuration of ``capsules`` to draw.

    Raises:
        ValueError: Wrong types, a bad ``seed``/``row`` or ``out`` shape.
    """
    if not isinstance(camera, DepthCamera) or not isinstance(boxes, BoxSet):
        raise ValueError("render_depth needs a DepthCamera and a BoxSet")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**31:
        raise ValueError(f"seed = {seed!r}: expected an integer in [0, 2^31)")
    dev = str(boxes.center.device)
    intr = camera.intrinsics
    shape = (intr.height, intr.width)
    if out is None:
        out = wp.zeros(shape, dtype=float, device=dev)
    elif out.shape != shape:
        raise ValueError(f"out must have shape {shape}, got {out.shape}")
    if capsules is None:
        z3 = wp.zeros(1, dtype=wp.vec3, device=dev)
        cap = [z3, z3, wp.zeros(1, dtype=float, device=dev), 0]
    else:
        if not 0 <= row < capsules.rows:
            raise ValueError(f"row = {row!r}: expected an integer in [0, {capsules.rows - 1}]")
        n = capsules.n_caps
        cap = [capsules.a[row * n : (row + 1) * n], capsules.b[row * n : (row + 1) * n],
               capsules.r[row * n : (row + 1) * n], n]  # fmt: skip
    wp.launch(
        _render_kernel,
        dim=shape,
        inputs=[wp.vec4(*intr.as_vec4()), wp.mat44(*camera.pose.astype(np.float32).ravel()), boxes.center, boxes.rot,
                boxes.half, boxes.n, float(camera.noise_std_m), float(camera.noise_rel), float(camera.quantum_m),
                float(camera.max_range), int(seed), *cap],
        outputs=[out],
        device=dev,
    )  # fmt: skip
    return out
