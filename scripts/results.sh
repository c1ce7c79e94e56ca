#!/usr/bin/env bash
# The experiments behind docs/results.md: one dataset from all bundled meshes, then GQ-CNN runs
# that compare architectures, augmentation and splits. Resumable: run it again after an
# interruption and the build and each unfinished run continue where they stopped.
#   bash scripts/results.sh [STEPS]   (default 600 optimizer steps of batch 128 per run)
# Environment: RUNS (default runs/results) is the folder of the runs; PRECISION (default fp32)
# is passed to every `train fit --precision`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
steps=${1:-600}
runs=${RUNS:-runs/results}
precision=${PRECISION:-fp32}
data=data/results
datagen build --meshes meshes --out "$data" --images-per-pose 10 --quiet
datagen stats "$data" --json > "$data/stats.json"

run() {  # run NAME ARGS...: fit (or resume) $runs/NAME, then evaluate it
  local name=$1; shift
  local out=$runs/$name
  if [ -f "$out/last.pt" ]; then
    train fit --out "$out" --resume
  else
    train fit --data "$data" --out "$out" --steps "$steps" --seed 0 \
      --precision "$precision" "$@"
  fi
  train eval "$out" --json > "$out/eval.json"
  train eval "$out"
}
run improved-none-datapoint --arch improved --aug none --split datapoint
run improved-all-datapoint  --arch improved --aug all  --split datapoint
run gqcnn2-none-datapoint   --arch gqcnn2   --aug none --split datapoint
run improved-all-object     --arch improved --aug all  --split object
run gqcnn2-dexnet2-datapoint --arch gqcnn2  --aug none --split datapoint --recipe dexnet2
python scripts/results_table.py "$runs"
mkdir -p docs/results
for name in improved-none-datapoint improved-all-datapoint; do
  cp "$runs/$name/calibration.png" "docs/results/$name-calibration.png"
done
