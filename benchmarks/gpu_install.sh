#!/usr/bin/env bash
# On the GPU machine, in the call that carries the last part of benchmarks/gpu_wheels.sh: join the Warp pieces that
# earlier calls left in /tmp/w with this call's, unpack Warp into /tmp/site and pip-install the other wheels there.
#   bash benchmarks/gpu_install.sh && export PYTHONPATH=/tmp/site:$PWD && <command>
set -euo pipefail
last=$(ls -d .device/p[0-9]* | sort -V | tail -1)
mkdir -p /tmp/w /tmp/site && cp "$last"/* /tmp/w/
cat $(ls /tmp/w/warp.tar.xz.? | sort -V) | python3 -c "import sys, tarfile; tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site')"
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/w/*.whl
PYTHONPATH=/tmp/site:$PWD python3 -c "import warp, mujoco, mujoco_warp; warp.init(); print('installed: warp', warp.__version__, 'mujoco', mujoco.__version__, 'cuda devices', warp.get_cuda_device_count())"
