#!/usr/bin/env bash
# GPU-machine run for the foundation issue (see ../shared/GPU.md for installing the wheels first):
#   export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_foundation.sh
# Writes everything under $OUT (default runs/gpu).
set -u
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -m pytest -q -p no:cacheprovider tests/test_kinematics.py tests/test_device.py 2>&1 | tail -6 | tee "$OUT/pytest_cuda.txt"
python3 benchmarks/kinematics.py --device cuda --sizes 1 1000 65536 1048576 --out "$OUT/bench_kinematics_cuda.json"
python3 benchmarks/kinematics.py --device cpu --sizes 1 1000 65536 --out "$OUT/bench_kinematics_cpu.json"
