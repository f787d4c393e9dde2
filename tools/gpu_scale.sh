#!/usr/bin/env bash
# Multi-GPU scale-out acceptance (docs/SCALE.md) on one host with >= 4 GPUs, every baseline rerun on the same machine:
#   bash tools/gpu_scale.sh tune  OUT   # tuning world-steps/s, 1 / 2 / 4 GPU actors (bars: >= 1.8x at 2, 3.5x at 4)
#   bash tools/gpu_scale.sh knife OUT   # knife DDP training images/s, 1 process vs torchrun x2 (bar: >= 1.7x at 2)
#   bash tools/gpu_scale.sh cli   OUT   # cfw tune impedance --scale local on every GPU: scale.json next to results
set -eu
what=${1:?tune|knife|cli}
OUT=${2:-runs/gpu_scale}
D=${KNIFE_DATA:-/tmp/knife_scale}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
case $what in
  tune)
    python3 benchmarks/scale.py tune --gpus 1 2 4 --worlds 262144 --shard 32768 --out "$OUT" | tee "$OUT/tune.log" ;;
  knife)
    # 20 000 training frames at 128 px: enough steps per epoch for a steady images/s; every layer trainable
    [ -f "$D/meta.json" ] || python3 -m train.cli knife make-dataset --device cuda --out "$D" --set n_states=10000 \
      --set frames_per_state=2 --set 'fractions=[0.96,0.04,0.0]' --set seed=6 --json > "$OUT/ds.json"
    common="knife train --data $D --device cuda --set train.epochs=2 --set train.batch_size=512 --set train.model.trainable=all --json"
    python3 -m train.cli $common --out "$OUT/knife_1gpu" > "$OUT/knife_1gpu.json"
    torchrun --standalone --nproc-per-node=2 -m train.cli $common --out "$OUT/knife_2gpu" > "$OUT/knife_2gpu.json"
    python3 - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
a, b = (json.load(open(f"{out}/knife_{n}gpu/metrics.json"))["train_images_per_s"] for n in (1, 2))
print(json.dumps({"images_per_s_1gpu": a, "images_per_s_2gpu": b, "speedup": b / a}))
PY
    ;;
  cli)
    python3 -m train.cli tune impedance --device cuda --scale local --out "$OUT/tune_scaled" --json > "$OUT/tune_scaled.json"
    python3 -m train.cli tune impedance --device cuda --out "$OUT/tune_plain" --json > "$OUT/tune_plain.json"
    cmp "$OUT/tune_plain/results.json" "$OUT/tune_scaled/results.json" && echo "results.json: identical" ;;
esac
