#!/usr/bin/env bash
# On the GPU machine, in the call that carries the last part of tools/gpu_wheels.sh: join the pieces that
# earlier calls left in /tmp/w with this call's and unpack the tree of every wheel into /tmp/site.
#   bash tools/gpu_install.sh && export PYTHONPATH=/tmp/site:$PWD && <command>
set -euo pipefail
last=$(ls -d .device/p[0-9]* | sort -V | tail -1)
mkdir -p /tmp/w /tmp/site && cp "$last"/* /tmp/w/
cat $(ls /tmp/w/site.tar.xz.? | sort -V) | python3 -c "import sys, tarfile; tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site')"
PYTHONPATH=/tmp/site:$PWD python3 -c "import warp, mujoco, mujoco_warp, cv2, onnx; warp.init(); print('installed: warp', warp.__version__, 'mujoco', mujoco.__version__, 'opencv', cv2.__version__, 'onnx', onnx.__version__, 'cuda devices', warp.get_cuda_device_count())"
