#!/usr/bin/env bash
# One GPU-machine session for every benchmark that needs a GPU. Install first (tools/gpu_wheels.sh here, then
# calls 1 … N-1 carrying .device/pK: `mkdir -p /tmp/w && cp .device/pK/* /tmp/w/`; call N carrying .device/pN:
#   bash tools/gpu_install.sh && export PYTHONPATH=/tmp/site:$PWD && OUT=$OUT bash tools/gpu_session.sh fd safety knife
# and later calls on the warm machine: export PYTHONPATH=/tmp/site:$PWD && OUT=$OUT bash tools/gpu_session.sh envs tests
# Steps (default all): tests kin fd safety knife envs; also fdpub and ctrl (issue 37). Each step is time-limited and never stops the others, and
# writes straight under $OUT, so a call stopped at its limit still brings back the steps that finished.
set -u
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-disable}  # nothing here renders through MuJoCo GL
steps=${*:-tests kin fd safety knife envs}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
for s in $steps; do
  echo "=== $s"
  case $s in
    tests) timeout 300 python3 -m pytest -q -p no:cacheprovider tests/test_kinematics.py tests/test_device.py tests/test_spatial.py \
             tests/test_forward_dynamics.py tests/test_compliance.py tests/test_safety_grid.py tests/test_safety_collision.py \
             tests/test_safety_table52.py tests/test_envs_api.py tests/test_knife_runtime.py tests/test_knife_preprocess.py tests/test_knife_sim.py \
             tests/test_capture.py -k "device or cuda or mujoco" 2>&1 | tail -30 \
             | tee "$OUT/pytest_cuda.txt" ;;
    kin) timeout 90 python3 benchmarks/kinematics.py --device cuda --sizes 1 1000 65536 1048576 \
             --out "$OUT/bench_kinematics_cuda.json" 2>&1 | tail -8 ;;
    fd) timeout 170 python3 benchmarks/forward_dynamics.py --device cuda --out "$OUT" 2>&1 | tail -30 ;;
    # the public FD path at 2^20 worlds next to its kernel, and the controller rows (fused kernel vs torch)
    fdpub) timeout 170 python3 benchmarks/forward_dynamics.py --device cuda --sizes 1048576 --ctrl-sizes 1,65536 \
             --min-time 0.2 --mujoco-max 1000 --out "$OUT/fd_public" 2>&1 | tail -24 ;;
    ctrl) timeout 170 python3 benchmarks/controller.py --device cuda --rounds 3 --steps 100 --batch 65536 \
             --out "$OUT" 2>&1 | tail -22 ;;
    # case a is the CPU one (10⁴ cycles of ~6 ms, more than this step's limit; docs/BENCHMARKS.md has it from the CPU)
    safety) timeout 170 python3 -m train.cli safety bench --device cuda --set 'cases=[b, c]' --set baseline_cycles=30 \
             --out /tmp/safety_bench --json \
             > "$OUT/safety_bench.json" 2> "$OUT/safety_bench.log"; tail -5 "$OUT/safety_bench.log" ;;
    knife) timeout 320 python3 benchmarks/knife.py --device cuda --skip-cpu --sim --calls 300 --warmup 30 --min-s 0.5 \
             --out "$OUT/knife_bench.json" 2> "$OUT/knife_bench.log"; grep -v "it/s" "$OUT/knife_bench.log" | tail -25 ;;
    envs) timeout 300 python3 -m train.cli bench envs --device cuda --out /tmp/envs_bench --json \
             > "$OUT/envs_bench.json" 2> "$OUT/envs_bench.log"; tail -5 "$OUT/envs_bench.log" ;;
  esac
done
ls -la "$OUT"
# The device tool brings back at most 8 files from its $OUT: PACK=<file.tgz> packs this step's folder into one
# (checkpoints excluded: copy the one you want next to it).
if [ -n "${PACK:-}" ]; then tar czf "$PACK" --exclude='*.pt' -C "$(dirname "$OUT")" "$(basename "$OUT")"; fi
