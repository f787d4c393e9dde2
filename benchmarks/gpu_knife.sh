#!/usr/bin/env bash
# Issue-5 GPU run (datasets, pretraining, transfer, the MAE-vs-samples study, evaluation, benchmark) on the device
# machine after the wheels are installed (../shared/GPU.md):
#   export PYTHONPATH=/tmp/site:$PWD && OUT=$OUT bash benchmarks/gpu_knife.sh [steps...]
# Steps (default all, in order): data pretrain train eval train_all eval_all study bench (train_all/eval_all: the
# transfer with every layer trainable instead of the thesis's frozen last five). Datasets and study checkpoints stay in
# $KNIFE_DATA (default /tmp/knife, too big to bring back); JSON, PNG, markdown and the final checkpoint go to $OUT.
set -u
OUT=${OUT:-runs/gpu_knife}
D=${KNIFE_DATA:-/tmp/knife}
# Fixed low-pass of the network input (input px, stored in each checkpoint): at 128 px, width 1.0, σ 3.5 cut the OOD
# MAE 2.3-2.5x at an unchanged in-distribution MAE (docs/RESULTS.md, 2026-12-18). KNIFE_BLUR=0 trains without it.
BLUR="--set blur_sigma_px=${KNIFE_BLUR:-3.5}"
mkdir -p "$OUT" "$D"
export PYTHONUNBUFFERED=1
steps=${*:-data pretrain train eval train_all eval_all study bench}
cfw() { python3 -m train.cli "$@"; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
for s in $steps; do
  echo "=== $s $(date +%T)"
  case $s in
    data)
      # 103 200 train / 2 400 val / 14 400 test frames: on the CPU the whole-network runs were data-limited at
      # 22 400 and 67 200 train frames (docs/RESULTS.md); seed 6 is the CPU runs' set, so the numbers compare (those
      # from 2026-12-20 on: earlier sets aimed the loads at 45°, the default is now 52° so that Δx reaches 20 mm).
      cfw knife make-dataset --device cuda --out "$D/target" --set n_states=60000 --set frames_per_state=2 \
        --set 'fractions=[0.86,0.02,0.12]' --set seed=6 --json > "$OUT/ds_target.json" 2> "$OUT/ds_target.log"
      cfw knife make-dataset --device cuda --out "$D/ood" --set profile=ood --set split=ood --set n_states=1000 \
        --set frames_per_state=2 --set seed=2 --json > "$OUT/ds_ood.json" 2> "$OUT/ds_ood.log"
      cfw knife make-dataset --device cuda --out "$D/source" --set source_knives=16 --set n_states=1200 \
        --set frames_per_state=2 --set 'fractions=[0.95,0.05,0.0]' --set seed=3 --json > "$OUT/ds_source.json" 2> "$OUT/ds_source.log"
      tail -2 "$OUT"/ds_*.log ;;
    pretrain)
      cfw knife pretrain --device cuda --data "$D/source" --out "$D/pretrain" --set train.epochs=8 $BLUR \
        --json > "$OUT/pretrain.json" 2> "$OUT/pretrain.log"; tail -3 "$OUT/pretrain.log"
      cp "$D/pretrain/loss.png" "$OUT/pretrain_loss.png" 2>/dev/null ;;
    train)
      cfw knife train --device cuda --data "$D/target" --pretrained "$D/pretrain/best.pt" --out "$D/train" \
        --set train.epochs=30 $BLUR --json > "$OUT/train.json" 2> "$OUT/train.log"; tail -3 "$OUT/train.log"
      cp "$D/train/best.pt" "$OUT/knife_target_best.pt"; cp "$D/train/loss.png" "$OUT/train_loss.png" 2>/dev/null ;;
    eval)
      cfw knife eval --device cuda --checkpoint "$D/train/best.pt" --data "$D/target" --ood "$D/ood" --out "$OUT/eval" \
        --json > "$OUT/eval.json" 2> "$OUT/eval.log"; tail -3 "$OUT/eval.log" ;;
    train_all)  # the same transfer, every layer trainable (not the thesis's frozen recipe)
      cfw knife train --device cuda --data "$D/target" --pretrained "$D/pretrain/best.pt" --out "$D/train_all" \
        --set train.epochs=12 --set train.model.trainable=all $BLUR --json > "$OUT/train_all.json" 2> "$OUT/train_all.log"
      tail -3 "$OUT/train_all.log"; cp "$D/train_all/loss.png" "$OUT/train_all_loss.png" 2>/dev/null ;;
    eval_all)
      cfw knife eval --device cuda --checkpoint "$D/train_all/best.pt" --data "$D/target" --ood "$D/ood" \
        --out "$OUT/eval_all" --json > "$OUT/eval_all.json" 2> "$OUT/eval_all.log"; tail -3 "$OUT/eval_all.log" ;;
    study)
      cfw knife train --device cuda --data "$D/target" --pretrained "$D/pretrain/best.pt" --samples 100 300 1000 3000 \
        $BLUR --out "$D/study" --json > "$OUT/study.json" 2> "$OUT/study.log"; tail -3 "$OUT/study.log"
      mkdir -p "$OUT/study"; cp "$D"/study/*.json "$D"/study/*.md "$D"/study/*.png "$OUT/study/" 2>/dev/null ;;
    bench)
      cfw knife bench --device cuda --checkpoint "$D/train/best.pt" --set cpu=false --out "$OUT/bench" \
        --json > "$OUT/bench.json" 2> "$OUT/bench.log"; tail -3 "$OUT/bench.log" ;;
  esac
done
ls -la "$OUT"
# The device tool brings back at most 8 files from its $OUT: PACK=<file.tgz> packs this step's folder into one
# (checkpoints excluded: copy the one you want next to it).
if [ -n "${PACK:-}" ]; then tar czf "$PACK" --exclude='*.pt' -C "$(dirname "$OUT")" "$(basename "$OUT")"; fi
