#!/usr/bin/env bash
# The planner's measure (docs/planning.md, "The planner's measure"): GQ-CNN 2.0 trained on the
# planner's own candidates from the study's 1,161 training objects (`datagen build --on-policy`,
# nine image-sampled candidates to one mesh-sampled grasp), beside the same network trained on
# mesh-sampled grasps of about as many rows, both on the object split for 4 epochs; each with
# its second stage (`--rerank`: the network's logit, the grasp's place on the object and the
# angle its jaws meet it at) fitted once on 60 training objects' candidates (a rerun keeps the
# file, so an evaluation behind it resumes with the same weights); then `plan eval` of
# both, with and without it, on the 60 held-out objects, 4 trials each, with cem, fast, rank50,
# random and oracle, the paired comparisons and the table of them all (OUT/table.md); last, each
# network behind its stage on the validation objects of its object split (`plan eval --split-side
# val`: training meshes it never trained on), where the policy is chosen before reading the
# held-out table (OUT/validation.md); last, each network's chosen policy on three more sets of
# held-out trials (`plan eval --seed 1,2,3`), pooled with the first (scripts/planner_seeds.sh:
# OUT/pooled.md and the paired gaps).
#   bash scripts/planner_measure.sh STUDY_WORK OUT
# STUDY_WORK is a study work folder whose meshes are made (`benchmarks/study.py --work DIR
# --budget cpu --max-steps 4` makes them: WORK/meshes/train and WORK/meshes/heldout); OUT (outside
# the checkout) receives the datasets, runs and evaluations. Resumable: run it again after an
# interruption and each build, run and evaluation continues where it stopped (a finished one is
# checked and skipped). About 6 hours on 2 cores at 0.55 GQ-CNN 2.0 steps/s (fp32), and about a
# quarter of an hour more for the further held-out sets.
# Environment (smaller values make a quick trial of the script itself): GRASPS (12), IMAGES (1),
# MESH_GRASPS (48), MESH_IMAGES (2), EPOCHS (4), TRIALS (240), RERANK_OBJECTS (60),
# RERANK_TRIALS (180), WORKERS (1), BATCH (128), EVERY (222: validations and checkpoints), POLICIES
# (cem,fast,rank50,random,oracle), ARCH (gqcnn2; `improved` trains the Improved GQ-CNN on both
# datasets instead: give it an OUT of its own, with the datasets linked in to skip their builds),
# PRECISION (auto: bf16 where the CPU computes it natively, else fp32; train/precision.py), AUG
# (none; `all` or a list such as `sym,multz` trains both networks with those augmentations,
# train/augment.py: give it an OUT of its own), SEEDS (1,2,3: the further held-out sets; empty
# skips them).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 2 ]; then
  echo "usage: bash scripts/planner_measure.sh STUDY_WORK OUT" >&2; exit 2
fi
work=$(realpath "$1"); mkdir -p "$2"; out=$(realpath "$2")
for folder in "$work/meshes/train" "$work/meshes/heldout"; do
  if [ ! -d "$folder" ]; then
    echo "planner_measure: $folder is missing; make the study's meshes first:" \
         "benchmarks/study.py --work $work --budget cpu --max-steps 4" >&2
    exit 2
  fi
done
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
grasps=${GRASPS:-12}; images=${IMAGES:-1}
mesh_grasps=${MESH_GRASPS:-48}; mesh_images=${MESH_IMAGES:-2}
arch=${ARCH:-gqcnn2}; aug=${AUG:-none}; precision=${PRECISION:-auto}; epochs=${EPOCHS:-4}; trials=${TRIALS:-240}; policies=${POLICIES:-cem,fast,rank50,random,oracle}
rerank_objects=${RERANK_OBJECTS:-60}; rerank_trials=${RERANK_TRIALS:-180}
workers=${WORKERS:-1}; every=${EVERY:-222}; batch=${BATCH:-128}

echo "planner_measure: builds"
datagen build --meshes "$work/meshes/train" --out "$out/onpolicy" --images-per-pose "$images" \
  --grasps-per-object "$grasps" --on-policy --guiding-fraction 0.1 --quiet
datagen build --meshes "$work/meshes/train" --out "$out/mesh" --images-per-pose "$mesh_images" \
  --grasps-per-object "$mesh_grasps" --quiet

printf '{"eval_every": %d, "checkpoint_every": %d}\n' "$every" "$every" > "$out/every.json"
fit() {  # fit NAME DATA: ARCH (GQ-CNN 2.0 by default), object split, seed 0, EPOCHS epochs (or resume it)
  local run=$out/run-$1
  if [ -f "$run/last.pt" ]; then
    train fit --out "$run" --resume
  else
    train fit --data "$out/$2" --out "$run" --split object --arch "$arch" --aug "$aug" \
      --precision "$precision" --epochs "$epochs" --seed 0 --batch-size "$batch" --workers "$workers" --config "$out/every.json"
  fi
  train eval "$run" --json > "$run/eval.json"
}
evaluate() {  # evaluate NAME [rerank]: plan eval on the held-out objects (or resume it)
  if [ $# -eq 2 ]; then
    plan eval --model "$out/run-$1" --meshes "$work/meshes/heldout" --trials "$trials" \
      --out "$out/plan-$1-rerank" --policy "$policies" --rerank "$out/rerank-$1.json"
  else
    plan eval --model "$out/run-$1" --meshes "$work/meshes/heldout" --trials "$trials" \
      --out "$out/plan-$1" --policy "$policies"
  fi
}
# The on-policy network is evaluated as soon as it is trained: its figure is the measure's
# first answer, and an interrupted measure has it before the mesh run ends.
echo "planner_measure: training"
fit onpolicy onpolicy
echo "planner_measure: plan eval of the on-policy network on the held-out objects"
evaluate onpolicy
fit mesh mesh

echo "planner_measure: second stages, fitted on $rerank_objects training objects"
mkdir -p "$out/train-subset"
count=$(ls "$work/meshes/train" | wc -l); stride=$(( count / rerank_objects ))
[ "$stride" -ge 1 ] || stride=1  # every 19th of the study's 1,161 from the 7th, as planning.md
ls "$work/meshes/train" | awk -v k="$stride" 'NR % k == 7 % k' | head -n "$rerank_objects" |
while read -r f; do
  ln -sf "$work/meshes/train/$f" "$out/train-subset/$f"
done
for name in onpolicy mesh; do
  [ -f "$out/rerank-$name.json" ] && continue  # fitted once: refitting would change the weights
  python benchmarks/plan_candidates.py --model "$out/run-onpolicy,$out/run-mesh" \
    --meshes "$out/train-subset" --trials "$rerank_trials" --out "$out/candidates" \
    --training-meshes --fit-rerank "$out/rerank-$name.json" --fit-for "$out/run-$name"
done

echo "planner_measure: plan eval on the held-out objects"
evaluate mesh
evaluate onpolicy rerank
evaluate mesh rerank
python benchmarks/plan_compare.py "$out/plan-mesh" "$out/plan-onpolicy"
python benchmarks/plan_compare.py "$out/plan-mesh-rerank" "$out/plan-onpolicy-rerank"
python benchmarks/plan_compare.py "$out/plan-onpolicy" "$out/plan-onpolicy-rerank"
python benchmarks/plan_table.py "on-policy=$out/plan-onpolicy" "on-policy + rerank=$out/plan-onpolicy-rerank" \
  "mesh=$out/plan-mesh" "mesh + rerank=$out/plan-mesh-rerank" | tee "$out/table.md"

echo "planner_measure: each network behind its stage on its split's validation objects"
for name in onpolicy mesh; do
  plan eval --model "$out/run-$name" --meshes "$work/meshes/train" --split-side val \
    --trials "$trials" --out "$out/val-$name-rerank" --policy cem,fast,rank50 \
    --rerank "$out/rerank-$name.json"
done
python benchmarks/plan_table.py "on-policy + rerank, validation objects=$out/val-onpolicy-rerank" \
  "mesh + rerank, validation objects=$out/val-mesh-rerank" | tee "$out/validation.md"

seeds=${SEEDS-1,2,3}  # set but empty: no further sets
if [ -n "$seeds" ]; then
  echo "planner_measure: each network's chosen policy on more held-out sets (seeds $seeds)"
  SEEDS=$seeds TRIALS=$trials bash scripts/planner_seeds.sh "$work" "$out" onpolicy mesh
fi
