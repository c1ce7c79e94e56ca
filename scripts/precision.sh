#!/usr/bin/env bash
# The precision comparison of docs/results.md: the Improved GQ-CNN on the results dataset
# (scripts/results.sh builds it), no augmentation, datapoint split, seed 0, trained once in
# float32 and once in bfloat16 autocast with the same budget, then `train eval` on each.
# Resumable: run it again and each unfinished run continues from its last checkpoint.
#   bash scripts/precision.sh [STEPS] [DATA]   (default 200 optimizer steps of batch 128)
# The two runs go one after the other unless PARALLEL=1 (then each gets one torch thread).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .venv ] && export PATH="$PWD/.venv/bin:$PATH"  # scripts/setup.sh installs it
steps=${1:-200}
data=${2:-data/results}
mkdir -p runs/precision
printf 'checkpoint_every: 50\n' > runs/precision/budget.yaml  # frequent resume points

run() {  # run PRECISION: fit (or resume) runs/precision/improved-none-datapoint-PRECISION
  local out=runs/precision/improved-none-datapoint-$1
  if [ -f "$out/last.pt" ]; then
    train fit --out "$out" --resume --steps "$steps"
  else
    train fit --data "$data" --out "$out" --steps "$steps" --seed 0 --arch improved --aug none \
      --split datapoint --precision "$1" --workers 1 --config runs/precision/budget.yaml
  fi
  train eval "$out" --json > "$out/eval.json"
  train eval "$out"
}
if [ "${PARALLEL:-0}" = 1 ]; then
  export OMP_NUM_THREADS=1
  run fp32 > runs/precision/fp32.out 2>&1 &
  run bf16 > runs/precision/bf16.out 2>&1
  wait
else
  run bf16
  run fp32
fi
python scripts/results_table.py runs/precision
