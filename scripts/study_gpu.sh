#!/usr/bin/env bash
# benchmarks/study.py at Dex-Net 2.0's scale (--budget gpu) on a CUDA machine without internet:
# the datasets are built on its own cores, then every run trains there. The pybullet meshes
# cannot be fetched there, so they travel with the checkout as study-pybullet.tar.xz, made on
# a machine with internet by
#   .venv/bin/datagen meshes import pybullet --out /tmp/pybullet --quiet
#   tar -cJf study-pybullet.tar.xz -C /tmp pybullet        # ~18 MB of meshes, ~4 MB packed
# Resumable: run it again with the same WORK after an interruption; every finished step's result
# is also kept in LEDGER (in the checkout, to commit), from which the study goes on from another
# machine with an empty WORK (docs/study.md, "Going on from another machine").
#   bash scripts/study_gpu.sh [WORK [LEDGER]]   (defaults /tmp/study-gpu, docs/study/gpu; .venv as
#   scripts/setup.sh makes it)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-/tmp/study-gpu}
ledger=${2:-docs/study/gpu}
mkdir -p "$work"
if [ ! -d "$work/pybullet-import" ]; then
  tar -xJf study-pybullet.tar.xz -C "$work"
  mv "$work/pybullet" "$work/pybullet-import"
fi
.venv/bin/python benchmarks/study.py --budget gpu --work "$work" --ledger "$ledger" \
  --pybullet-meshes "$work/pybullet-import" --dry-run | tail -8
exec .venv/bin/python benchmarks/study.py --budget gpu --work "$work" --ledger "$ledger" \
  --pybullet-meshes "$work/pybullet-import"
