"""cfw_learn — the core: device selection, the KR10 model, batched kinematics, SE(3) helpers, config and io.

Programming by demonstration is the subpackage :mod:`cfw_learn.pbd`; rerun/plot helpers are :mod:`cfw_learn.viz`.

Public API only; internals live in ``_``-prefixed modules.
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from ._config import Config, check, check_positive
from ._device import ENV_VAR, Device, cuda_device_count, resolve_device, warp_module
from ._io import atomic_write_bytes, atomic_write_json, atomic_write_text, save_figure
from ._kinematics import Kinematics
from ._model import FRAMES, LINKS, TOOLS, Capsule, FTSensor, Inertial, Joint, RobotModel, Tool, load_kr10
from ._spatial import (
    as_tensor,
    axis_angle_to_matrix,
    eigh,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_pose7,
    matrix_to_quat,
    matrix_to_rpy,
    mm,
    mv,
    pose7_to_matrix,
    pose_error,
    quat_to_matrix,
    rpy_to_matrix,
)

try:
    __version__ = _version("cfw-learn")  # one version: the package metadata (pyproject.toml)
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "ENV_VAR",
    "FRAMES",
    "LINKS",
    "TOOLS",
    "Capsule",
    "Config",
    "Device",
    "FTSensor",
    "Inertial",
    "Joint",
    "Kinematics",
    "RobotModel",
    "Tool",
    "as_tensor",
    "check",
    "check_positive",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "save_figure",
    "axis_angle_to_matrix",
    "cuda_device_count",
    "eigh",
    "invert_transform",
    "load_kr10",
    "make_transform",
    "matrix_to_axis_angle",
    "matrix_to_pose7",
    "matrix_to_quat",
    "matrix_to_rpy",
    "mm",
    "mv",
    "pose7_to_matrix",
    "pose_error",
    "quat_to_matrix",
    "resolve_device",
    "rpy_to_matrix",
    "warp_module",
]
