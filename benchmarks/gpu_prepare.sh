#!/usr/bin/env bash
# Gather, on a machine with the project installed and a package index in reach, what
# benchmarks/gpu_check.sh needs on a GPU machine that has Python 3.12, torch and numpy but
# neither the index nor the simulator stack:
#   .whl/       wheels of the packages such an image lacks (gymnasium, mujoco,
#               stable-baselines3, minari and what they need beyond it), at the versions
#               installed here, for CPython 3.12 on manylinux x86-64 (about 11 MB);
#   .gpu-data/  a copy of the locally built hopper-medium-replay dataset (about 38 MB), so
#               the check trains on the data the CPU tables use instead of building a small one.
# Both are git-ignored. Then run, on the GPU machine, from the repository root:
#   MINARI_DATASETS_PATH=.gpu-data bash benchmarks/gpu_check.sh
#
#   bash benchmarks/gpu_prepare.sh            # PYTHON_VERSION=3.12 by default
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON_VERSION:-3.12}
missing="gymnasium farama-notifications mujoco glfw pyopengl stable-baselines3 minari"

rm -rf .whl && mkdir -p .whl
for name in $missing; do
    version=$(python -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" \
        "$name") || { echo "$name is not installed here: install the project first" >&2; exit 2; }
    python -m pip download -q --no-deps --only-binary=:all: --python-version "$py" \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        --platform manylinux1_x86_64 -d .whl "$name==$version"
done

root="${MINARI_DATASETS_PATH:-$HOME/.minari/datasets}"
source="$root/oppo-sb/hopper/medium-replay-v0"
rm -rf .gpu-data
if [ -d "$source" ]; then
    mkdir -p .gpu-data/oppo-sb/hopper
    cp -r "$source" .gpu-data/oppo-sb/hopper/
    for folder in oppo-sb oppo-sb/hopper; do  # Minari's namespace files, where present
        if [ -f "$root/$folder/namespace_metadata.json" ]; then
            cp "$root/$folder/namespace_metadata.json" ".gpu-data/$folder/"
        fi
    done
else
    echo "no local hopper-medium-replay ($source): the check will build a small hopper" \
         "dataset (oppo-sb datasets build hopper makes the full one)" >&2
fi
du -sh .whl .gpu-data 2>/dev/null || du -sh .whl
