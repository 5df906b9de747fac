#!/usr/bin/env bash
# Teachers of the adaptation student (paper §III-B): one MAPPO run per team size n = 3,
# 4, 5 (triangle, square, pentagon of side 4 m, level 0), each in the 5-slot observation layout
# of configs/teacher-*.toml, so every teacher and the student share one input layout, trained
# with relform's default recipe, the neighbours in index order as those presets say, for 1 M env
# steps each (~7-10 min each on the 2-core machine;
# the teachers' results: docs/RESULTS.md, formation adaptation). A run that already has a
# checkpoint is resumed up to its budget instead of started again.
#
#   scripts/train-teachers.sh                      # runs/teachers/{3,4,5}
#   STEPS_5=2M OUT=runs/teachers scripts/train-teachers.sh
#
# Then: relform distill --teacher runs/teachers/3 --teacher runs/teachers/4 --teacher runs/teachers/5
set -euo pipefail
cd "$(dirname "$0")/.."

out="${OUT:-runs/teachers}"
seed="${SEED:-0}"
declare -A budget=([3]="${STEPS_3:-1M}" [4]="${STEPS_4:-1M}" [5]="${STEPS_5:-1M}")
declare -A shape=([3]=triangle [4]=square [5]=pentagon)

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"
mkdir -p "$out"
for n in 3 4 5; do
  run="$out/$n"
  if [[ -f "$run/checkpoint.safetensors" ]]; then
    "$relform" train --resume "$run" --total-env-steps "${budget[$n]}" --no-progress
  else
    "$relform" train --config "configs/teacher-$n-${shape[$n]}.toml" --curriculum 0:100M \
      --total-env-steps "${budget[$n]}" --seed "$seed" --run-dir "$run" --no-progress
  fi
  "$relform" eval --checkpoint "$run" --episodes 40 --seed 1000 --json > "$run/eval.json"
  echo "teacher $n: $(cat "$run/eval.json")"
done
