#!/usr/bin/env bash
# A mesh folder for a large build: pybullet's household shapes and all 1,000 random_urdfs objects
# (zlib), robosuite's objects (MIT), and SYNTH procedural objects of complexity levels 1 to 5,
# with a NOTICE giving the source and licence of every file, and a picture of 36 of them in
# OUT_DIR.png.
#   bash scripts/make_big_meshes.sh OUT_DIR [SYNTH] [SEED]   (default 1000 synthetic, seed 0)
# pybullet and robosuite are read from their installed packages, else from their wheels fetched
# with `pip download --no-deps` (never installed). Running it again adds only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: make_big_meshes.sh OUT_DIR [SYNTH] [SEED]}
synth=${2:-1000}
seed=${3:-0}
if [ -x .venv/bin/datagen ]; then export PATH="$PWD/.venv/bin:$PATH"; fi
datagen meshes import pybullet --out "$out"
datagen meshes import robosuite --out "$out"
datagen meshes synth --count "$synth" --seed "$seed" --out "$out"
datagen show-meshes "$out" --out "${out%/}.png" --count 36
echo "$(ls "$out" | grep -vc NOTICE) meshes in $out;" \
  "build with: datagen build --meshes $out --out data/big"
