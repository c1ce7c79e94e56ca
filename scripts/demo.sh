#!/usr/bin/env bash
# Set up (if needed), build a small dataset from the bundled meshes, train a GQ-CNN on it and
# evaluate it. Everything lands in data/demo and runs/demo; run it again to resume.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
datagen build --meshes meshes --out data/demo --max-objects 6 --images-per-pose 10
datagen stats data/demo
datagen show data/demo --out data/demo/montage.png
if [ -f runs/demo/last.pt ]; then
  train fit --out runs/demo --resume   # a finished run stays as it is
else
  train fit --data data/demo --split image --arch improved --aug all --steps 200 --batch-size 64 --out runs/demo
fi
train eval runs/demo
