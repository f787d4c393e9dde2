"""``cfw info``: versions, devices and the Warp kernel cache."""

from __future__ import annotations

import dataclasses
import os
import platform
from importlib import metadata

from cfw_learn import ENV_VAR, Config, warp_module

from ._command import RunContext, command

PACKAGES = (
    "cfw-learn",
    "torch",
    "torchvision",
    "warp-lang",
    "mujoco",
    "mujoco-warp",
    "pytorch-kinematics",
    "opencv-python-headless",
    "gymnasium",
    "stable-baselines3",
    "numpy",
    "scipy",
    "rerun-sdk",
)


@dataclasses.dataclass
class InfoConfig(Config):
    """``cfw info`` has no options."""


def _version(pkg: str) -> str | None:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


@command("info", InfoConfig)
def info(cfg: InfoConfig, ctx: RunContext) -> dict:
    """Report the environment."""
    import torch

    wp = warp_module()
    cuda = (
        [{"index": i, "name": torch.cuda.get_device_name(i)} for i in range(torch.cuda.device_count())]
        if torch.cuda.is_available()
        else []
    )
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": {p: _version(p) for p in PACKAGES},
        "devices": {
            "resolved": str(ctx.device),
            "warp": [str(d) for d in wp.get_devices()],
            "torch_cuda": cuda,
            "env": {ENV_VAR: os.environ.get(ENV_VAR)},
        },
        "warp_kernel_cache": wp.config.kernel_cache_dir,
    }
