#!/usr/bin/env bash
# The curriculum's benefit, measured (paper §IV-C.4, Fig. 5b): trains the default scenario with
# the adaptive curriculum for a grid of escalation thresholds ε × seeds, and — with the same
# budget — directly at level 4, then evaluates every final policy at level 4 and prints one
# Markdown table: final level, env steps spent per level, E/G and collision-free rate.
#
#   BUDGET=2M EPSILONS="0.01 0.05" SEEDS="0 1" EPISODES=20 scripts/curriculum-sweep.sh [OUT_DIR]
#
# Runs go one after another (each uses every core); OUT_DIR (default runs/sweep) keeps the run
# directories, their metrics and the table (table.md). Extra `relform train` flags: TRAIN_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."

budget="${BUDGET:-2M}"
epsilons="${EPSILONS:-0.01 0.05}"
seeds="${SEEDS:-0 1}"
episodes="${EPISODES:-20}"
out="${1:-runs/sweep}"
mkdir -p "$out"

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"

train() { # name, then relform train flags
  local name="$1"; shift
  if [ ! -f "$out/$name/checkpoint.safetensors" ]; then
    "$relform" train --no-progress --run-dir "$out/$name" --total-env-steps "$budget" \
      ${TRAIN_ARGS:-} "$@"
  fi
  "$relform" eval --checkpoint "$out/$name" --level 4 --episodes "$episodes" --seed 7000 --json \
    > "$out/$name/eval-level4.json"
}

for seed in $seeds; do
  for eps in $epsilons; do
    config="$out/curriculum-eps$eps.toml"
    printf '[curriculum.adaptive]\nepsilon = %s\n' "$eps" > "$config"
    train "curriculum-eps$eps-seed$seed" --seed "$seed" --train-config "$config"
  done
  train "direct-level4-seed$seed" --seed "$seed" --curriculum "4:$budget"
done

python3 - "$out" <<'PY' | tee "$out/table.md"
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("| run | final level | env steps at level 0 / 1 / 2 / 3 / 4 | E/G at level 4 (2nd half) | collision-free at level 4 | arrivals |")
print("|---|---|---|---|---|---|")
for run in sorted(p for p in out.iterdir() if (p / "metrics.jsonl").exists()):
    lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]
    per_level = [0] * 5
    previous = 0
    for m in lines:
        per_level[m["level"]] += m["env_steps"] - previous
        previous = m["env_steps"]
    e = json.loads((run / "eval-level4.json").read_text())
    steps = " / ".join(f"{s / 1e6:.2f} M" for s in per_level)
    print(f"| {run.name} | {lines[-1]['level']} | {steps} | {e['mean_formation_error_normalized']:.4f} "
          f"| {100 * e['collision_free_rate']:.0f} % | {100 * e['arrival_rate']:.0f} % |")
PY
