#!/usr/bin/env bash
# The GPU check, under 8 minutes on one H100-class GPU:
#   1. benchmarks/throughput.py on CUDA (fp32 and bf16, paper sizes): it/s, ms per action;
#   2. one OPPO run of STEPS (default 100000) gradient steps on the largest locally built
#      hopper dataset found (medium-replay first: it is the one the paper trains longest),
#      50,000 scripted labels, then 10 evaluation episodes: it/s and the final score.
#
#   bash benchmarks/gpu_check.sh                  # with the project installed
#   MINARI_DATASETS_PATH=data STEPS=100000 bash benchmarks/gpu_check.sh
#   MINARI_DATASETS_PATH=.gpu-data bash benchmarks/gpu_check.sh   # after gpu_prepare.sh
#
# Where the project cannot be installed (a GPU image with its own Python and torch), the
# script runs it from the source tree; missing dependencies can come as wheels in .whl/
# (gymnasium, stable-baselines3, minari, mujoco and theirs; benchmarks/gpu_prepare.sh
# gathers them and a copy of the hopper data), which it installs into a temporary folder.
# Without a hopper dataset it builds a small one (--medium-steps 20000). Writes its log and
# results to ${OUT:-benchmarks/gpu_out}. To check the script itself on a CPU in a few minutes:
#   DEVICE=cpu STEPS=20 LABELS=200 THROUGHPUT="--preset cpu --train-steps 2 --rounds 1" \
#       bash benchmarks/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-benchmarks/gpu_out}
steps=${STEPS:-100000}
labels=${LABELS:-50000}
device=${DEVICE:-cuda}
throughput=${THROUGHPUT:---train-steps 50 --rounds 3}
mkdir -p "$out"
export PYTHONUNBUFFERED=1

if ! python -P -c "import oppo_sb.envs, stable_baselines3, minari, mujoco" 2>/dev/null; then
    site=$(mktemp -d)
    if [ -d .whl ]; then
        python -m pip install -q --no-index --no-deps --no-compile --target "$site" .whl/*.whl
    fi
    mkdir -p "$site/oppo_sb"
    cp -r oppo_sb/. "$site/oppo_sb/"
    cp -r envs "$site/oppo_sb/envs"
    cp -r cli "$site/oppo_sb/cli"
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
python -P - "$device" <<'EOF' | tee "$out/device.txt"
import sys
sys.path.insert(0, "benchmarks")
import torch
from harness import machine
if sys.argv[1] == "cuda" and not torch.cuda.is_available():
    sys.exit(f"no CUDA GPU visible to torch {torch.__version__}")
print(f"torch {torch.__version__} on {machine(sys.argv[1])}")
EOF

# shellcheck disable=SC2086  # $throughput is a list of options
python benchmarks/throughput.py --device "$device" $throughput \
    2>&1 | tee "$out/throughput.txt"

# -P: the package from its install (or the copy above), never the source folder beside it,
# which lacks oppo_sb.cli and oppo_sb.envs
oppo() { python -P -c "from oppo_sb.cli.main import main; main()" "$@"; }
dataset=""
for name in hopper-medium-replay hopper-medium; do  # (the list's table cuts long ids)
    if python -P -c "import sys; from oppo_sb.minari_io import local_ids; \
sys.exit(sys.argv[1] not in local_ids())" "oppo-sb/hopper/${name#hopper-}-v0"; then
        dataset=$name
        break
    fi
done
if [ -z "$dataset" ]; then
    oppo datasets build hopper --medium-steps 20000 2>&1 | tail -3 | tee "$out/build.txt"
    dataset=hopper-medium-replay
fi
start=$(date +%s)
oppo train --dataset "minari:$dataset" --queries "$labels" --steps "$steps" --device "$device" \
    --precision auto --eval-episodes 10 -o "$out/oppo-$dataset.zip" 2>&1 \
    | grep -v "━" | tee "$out/train.txt"
elapsed=$(( $(date +%s) - start ))
python - "$steps" "$elapsed" <<'EOF' | tee -a "$out/train.txt"
import sys
steps, seconds = int(sys.argv[1]), int(sys.argv[2])
print(f"{steps} gradient steps in {seconds} s, labelling and evaluation included: "
      f"{steps / max(seconds, 1):.0f} it/s or more")
EOF
