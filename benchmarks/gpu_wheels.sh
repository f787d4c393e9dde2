#!/usr/bin/env bash
# Pack the packages the GPU machine lacks into TWO device calls (instead of ../shared/tools/device-wheels' four to six),
# at the versions this checkout's .venv runs, so the device imports the same Warp / MuJoCo Warp as the CPU tests.
#
#   bash benchmarks/gpu_wheels.sh          # here, once: writes .device/p1 and .device/p2 (git-ignored)
#
# Warp's wheel (150 MB, deflate) is unpacked and re-packed as one xz tar (106 MB for 1.20.1) split at 60 MB; the
# other wheels (18 MB) ride with the last piece (or get a part of their own). On the device, for two parts:
#   call 1 (carry .device/p1):  mkdir -p /tmp/w && cp .device/p1/* /tmp/w/
#   call 2 (carry .device/p2):  bash benchmarks/gpu_install.sh && export PYTHONPATH=/tmp/site:$PWD && <command>
# Later calls on the same warm machine start with `export PYTHONPATH=/tmp/site:$PWD &&` (it goes back after 30 s idle).
set -euo pipefail
dest=.device
piece=60000000  # bytes; a call carries at most 64 MiB including the checkout itself (~2 MB)
PY=${PY:-.venv/bin/python}
names=(warp-lang mujoco-warp mujoco mujoco-core pytorch-kinematics arm-pytorch-utilities pytorch-seed gymnasium
  farama-notifications stable-baselines3 glfw pyopengl absl-py etils)
pkgs=$("$PY" - "${names[@]}" <<'EOF'
import sys
from importlib.metadata import PackageNotFoundError, version
out = []
for n in sys.argv[1:]:
    try:
        out.append(f"{n}=={version(n)}")
    except PackageNotFoundError:
        sys.exit(f"{n} is not installed in this venv; run `make venv` first")
print(" ".join(out))
EOF
)
echo "packing: $pkgs"
mkdir -p .git/info && { grep -qxF "/$dest/" .git/info/exclude 2>/dev/null || echo "/$dest/" >> .git/info/exclude; }
rm -rf "$dest/dl" "$dest"/p[0-9]* && mkdir -p "$dest/dl"
# shellcheck disable=SC2086
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$dest/dl" $pkgs
tmp=$(mktemp -d) && trap 'rm -rf "$tmp"' EXIT
( cd "$tmp" && python3 -m zipfile -e "$OLDPWD/$dest"/dl/warp_lang-*.whl x && tar cf - -C x . | xz -T0 -6 > warp.tar.xz )
split -b "$piece" -d -a 1 "$tmp/warp.tar.xz" "$tmp/warp.tar.xz."
n=$(ls "$tmp"/warp.tar.xz.? | wc -l)
for k in $(seq 0 $((n - 1))); do mkdir -p "$dest/p$((k + 1))" && mv "$tmp/warp.tar.xz.$k" "$dest/p$((k + 1))/"; done
# The other wheels ride with the last piece unless that part would pass cap bytes; then they get a part of their own.
cap=64000000  # 64 MiB = 67.1 MB per call, less the checkout (~2.3 MB) and a margin
others=$(find "$dest/dl" -name '*.whl' ! -name 'warp_lang-*' -printf '%s\n' | awk '{s += $1} END {print s + 0}')
if (( $(stat -c %s "$dest/p$n/warp.tar.xz.$((n - 1))") + others > cap )); then n=$((n + 1)) && mkdir -p "$dest/p$n"; fi
find "$dest/dl" -name '*.whl' ! -name 'warp_lang-*' -exec mv {} "$dest/p$n/" \;
rm -rf "$dest/dl"
( cd "$dest" && du -sh p[0-9]* )
echo "$n parts; carry each in one call, in order, within 30 s of each other (gpu_install.sh goes in the last)."
