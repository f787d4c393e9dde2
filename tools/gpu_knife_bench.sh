#!/usr/bin/env bash
# The knife estimator's GPU runtime rows (batch-1 median, batched images/s) in ONE device call, without Warp.
# The estimator needs only torch/torchvision (on the GPU machine) plus OpenCV and MuJoCo (imported by knife_net),
# whose cp312 wheels fit one call's 64 MiB carry (56.7 MB); Warp's 149 MB wheel (three calls) is not needed.
# Here, once:
#   mkdir -p .dw && echo /.dw/ >> .git/info/exclude && pip download --no-deps --only-binary=:all: \
#     --python-version 3.12 --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 \
#     --platform manylinux_2_17_x86_64 -d .dw "opencv-python-headless==4.10.0.84" "mujoco==3.3.7"
# On the device (carry .dw):   bash tools/gpu_knife_bench.sh   (writes $OUT/knife_bench.json, .log, gpu.txt)
# Optional: WHEELS=<folder> (default .dw), CKPT=<checkpoint> (default: random-init ModelConfig(), timing only).
set -u
OUT=${OUT:-runs/gpu_knife_bench}
WHEELS=${WHEELS:-.dw}
mkdir -p "$OUT"
export MUJOCO_GL=disable PYTHONUNBUFFERED=1  # no GL context: mujoco's glfw backend is not installed there
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$WHEELS"/*.whl > "$OUT/pip.log" 2>&1
export PYTHONPATH=/tmp/site:$PWD
python3 -c "import torch, torchvision, cv2, mujoco; print(torch.__version__, torchvision.__version__, cv2.__version__, mujoco.__version__)"
timeout "${BENCH_S:-300}" python3 benchmarks/knife.py --device cuda --skip-cpu --calls 500 --warmup 30 --min-s 0.5 \
  ${CKPT:+--checkpoint "$CKPT"} --out "$OUT/knife_bench.json" 2> "$OUT/knife_bench.log"
echo "bench rc=$?"
tail -30 "$OUT/knife_bench.log"
