#!/usr/bin/env bash
# More held-out sets for the planner's measure (docs/planning.md, "Six epochs with all
# augmentations, and four held-out sets"). One set of 240 trials resolves nothing under about 5
# points, so each network's policy chosen on its validation objects (OUT/val-NAME-rerank: the
# most successes, a tie to the faster of fast, cem, rank50) is evaluated behind its stage on the
# held-out objects again at other `plan eval --seed`s, `random` and `oracle` once a seed, and
# the sets are pooled with seed 0's (OUT/plan-NAME-rerank): the table OUT/pooled.md, each
# network's paired gap to the oracle, and the paired difference of the first two networks.
#   bash scripts/planner_seeds.sh STUDY_WORK OUT [NAME ...]
# NAMEs are the measure's runs (OUT/run-NAME, OUT/rerank-NAME.json): onpolicy mesh by default.
# Resumable: a finished evaluation is skipped. Environment: SEEDS (1,2,3), TRIALS (240: seed 0's
# trials, so each set weighs alike). About 1.5 minutes an evaluation of one policy on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then
  echo "usage: bash scripts/planner_seeds.sh STUDY_WORK OUT [NAME ...]" >&2; exit 2
fi
work=$(realpath "$1"); out=$(realpath "$2"); shift 2
names=("$@"); [ ${#names[@]} -gt 0 ] || names=(onpolicy mesh)
seeds=${SEEDS:-1,2,3}; trials=${TRIALS:-240}
export PATH="$PWD/.venv/bin:$PATH"
for name in "${names[@]}"; do
  for need in "$out/run-$name/config.json" "$out/rerank-$name.json" \
              "$out/val-$name-rerank/eval.json" "$out/plan-$name-rerank/eval.json"; do
    if [ ! -e "$need" ]; then
      echo "planner_seeds: $need is missing; run bash scripts/planner_measure.sh $work $out" \
           "to its end first." >&2
      exit 2
    fi
  done
done

chosen() {  # chosen VAL_FOLDER: the policy with the most validation successes, a tie to the faster
  python benchmarks/plan_table.py "$1" --choose --policies fast cem rank50
}
held() {  # held FOLDER SEED MODEL POLICY RERANK: plan eval on the held-out objects (or skip it)
  [ -s "$1/eval.json" ] || plan eval --model "$3" --meshes "$work/meshes/heldout" --trials "$trials" \
    --seed "$2" --out "$1" --policy "$4" --rerank "$5"
}

rows=(); lists=(); picks=()
oracle="$out/plan-${names[0]}-rerank"
for s in ${seeds//,/ }; do
  echo "planner_seeds: random and oracle, seed $s"
  held "$out/plan-random-oracle-s$s" "$s" "$out/run-${names[0]}" random,oracle "$out/rerank-${names[0]}.json"
  oracle+=",$out/plan-random-oracle-s$s"
done
for name in "${names[@]}"; do
  policy=$(chosen "$out/val-$name-rerank")
  folders="$out/plan-$name-rerank"
  for s in ${seeds//,/ }; do
    echo "planner_seeds: $name ($policy, chosen on validation), seed $s"
    held "$out/plan-$name-rerank-s$s" "$s" "$out/run-$name" "$policy" "$out/rerank-$name.json"
    folders+=",$out/plan-$name-rerank-s$s"
  done
  rows+=("$name + rerank ($policy)=$folders"); lists+=("$folders"); picks+=("$policy")
done

python benchmarks/plan_table.py "${rows[@]}" "random / oracle=$oracle" | tee "$out/pooled.md"
if python -c "import json, sys; sys.exit('oracle' not in json.load(open(sys.argv[1]))['policies'])" \
    "$out/plan-${names[0]}-rerank/eval.json"; then
  for i in "${!names[@]}"; do
    echo "planner_seeds: ${names[$i]} against the oracle, paired"
    python benchmarks/plan_compare.py "${lists[$i]}" "$oracle" --pair "${picks[$i]}:oracle"
  done
else
  echo "planner_seeds: OUT/plan-${names[0]}-rerank has no oracle at seed 0 (POLICIES left it out);" \
       "the gaps to the oracle are not paired."
fi
if [ ${#names[@]} -ge 2 ]; then
  echo "planner_seeds: ${names[1]} against ${names[0]}, paired"
  python benchmarks/plan_compare.py "${lists[1]}" "${lists[0]}" --pair "${picks[1]}:${picks[0]}"
fi
