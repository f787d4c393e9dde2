"""``import safety_gpu`` leaves Warp uninitialized (no CUDA probe, nothing on stderr); first use initializes it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import sys
import safety_gpu
import warp._src.context as ctx
print("runtime_after_import", ctx.runtime is not None)
safety_gpu.RobotVolume(__import__("cfw_learn").load_kr10(), "cpu")
print("runtime_after_use", ctx.runtime is not None)
"""


def test_import_does_not_initialize_warp():
    r = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env={"CFW_DEVICE": "cpu", "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = dict(line.split() for line in r.stdout.splitlines() if line.startswith("runtime_"))
    assert lines == {"runtime_after_import": "False", "runtime_after_use": "True"}, r.stdout
    # Nothing at import; the first use initializes quietly (log level WARNING: no banner on stdout).
    assert "Warp" not in r.stdout, r.stdout
