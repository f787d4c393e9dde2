#!/usr/bin/env bash
# Pack the packages the GPU machine lacks (../shared/GPU.md) into as few device calls as they fit (three), at the
# versions this checkout's .venv runs, so the device imports the same Warp / MuJoCo Warp / OpenCV as the CPU tests.
#
#   bash tools/gpu_wheels.sh          # here, once: writes .device/p1 … .device/pN (git-ignored)
#
# Every wheel is unpacked into one tree (none has a .data folder, so the tree is what pip would install), which is
# packed as one xz tar (Warp 150 MB and OpenCV 64 MB of deflate wheels: about 165 MB in all) and split at 60 MB, one
# piece per call (a call carries at most 64 MiB including the checkout, ~2.3 MB). On the device, in order, each call
# within 30 s of the previous one:
#   calls 1 … N-1 (carry .device/pK):  mkdir -p /tmp/w && cp .device/pK/* /tmp/w/
#   call N (carry .device/pN):         bash tools/gpu_install.sh && export PYTHONPATH=/tmp/site:$PWD && <command>
# Later calls on the same warm machine start with `export PYTHONPATH=/tmp/site:$PWD &&` (it goes back after 30 s idle).
set -euo pipefail
dest=.device
piece=60000000  # bytes
PY=${PY:-.venv/bin/python}
names=(warp-lang mujoco-warp mujoco mujoco-core pytorch-kinematics arm-pytorch-utilities pytorch-seed gymnasium
  farama-notifications stable-baselines3 glfw pyopengl absl-py etils opencv-python-headless onnx ml-dtypes protobuf)
pkgs=$("$PY" - "${names[@]}" <<'PYEOF'
import sys
from importlib.metadata import PackageNotFoundError, version
out = []
for n in sys.argv[1:]:
    try:
        out.append(f"{n}=={version(n)}")
    except PackageNotFoundError:
        sys.exit(f"{n} is not installed in this venv; run `make venv` first")
print(" ".join(out))
PYEOF
)
echo "packing: $pkgs"
mkdir -p .git/info && { grep -qxF "/$dest/" .git/info/exclude 2>/dev/null || echo "/$dest/" >> .git/info/exclude; }
rm -rf "$dest/dl" "$dest"/p[0-9]* && mkdir -p "$dest/dl"
# shellcheck disable=SC2086
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$dest/dl" $pkgs
tmp=$(mktemp -d) && trap 'rm -rf "$tmp"' EXIT
for w in "$dest"/dl/*.whl; do
  if python3 -c "import sys, zipfile; sys.exit(any('.data/' in n for n in zipfile.ZipFile(sys.argv[1]).namelist()))" "$w"
  then python3 -m zipfile -e "$w" "$tmp/x"; else echo "$w has a .data folder: not packable as a tree" >&2; exit 1; fi
done
tar cf - -C "$tmp/x" . | xz -T0 -6 > "$tmp/site.tar.xz"
split -b "$piece" -d -a 1 "$tmp/site.tar.xz" "$tmp/site.tar.xz."
n=$(ls "$tmp"/site.tar.xz.? | wc -l)
for k in $(seq 0 $((n - 1))); do mkdir -p "$dest/p$((k + 1))" && mv "$tmp/site.tar.xz.$k" "$dest/p$((k + 1))/"; done
rm -rf "$dest/dl"
( cd "$dest" && du -sh p[0-9]* )
echo "$n parts; carry each in one call, in order, within 30 s of each other (gpu_install.sh goes in the last)."
