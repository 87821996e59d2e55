#!/usr/bin/env bash
# Check that a dataset built by oppo-sb reads in another Minari consumer, d3rlpy, without
# conversion. d3rlpy pins gymnasium 1.0, so it gets its own virtual environment here
# (.venv-d3rlpy) instead of loosening the project's pins. Counts only: d3rlpy 2.8.1's
# get_minari misaligns observations and actions after the first episode (it keeps Minari's
# T+1 observations per episode); benchmarks/d3rlpy_baselines.py builds the MDPDataset itself.
#
#   bash benchmarks/minari_consumers.sh oppo-sb/hopper/medium-replay-v0
set -euo pipefail
dataset_id="${1:?usage: minari_consumers.sh <minari dataset id>}"
venv="$(dirname "$0")/../.venv-d3rlpy"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q torch==2.13.0
    "$venv/bin/pip" install -q d3rlpy==2.8.1 "minari[hdf5]==0.5.4" "gymnasium[mujoco]==1.0.0" pillow
fi
"$venv/bin/python" - "$dataset_id" <<'PY'
import sys

import d3rlpy
import minari
from d3rlpy.datasets import get_minari

dataset_id = sys.argv[1]
dataset, env = get_minari(dataset_id)
source = minari.load_dataset(dataset_id)
print(f"d3rlpy {d3rlpy.__version__} read {dataset_id}: {len(dataset.episodes)} episodes, "
      f"{dataset.transition_count} transitions (Minari: {source.total_episodes} episodes, "
      f"{source.total_steps} steps), env {env.spec.id}")
assert len(dataset.episodes) == source.total_episodes
assert dataset.transition_count == source.total_steps
PY
