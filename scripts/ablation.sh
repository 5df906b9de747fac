#!/usr/bin/env bash
# What each ingredient of the default recipe buys: trains a team (the 4-agent square; AGENTS=3
# the triangle, AGENTS=5 the pentagon, all of side 4 m) at level 0 for 1 M env steps with the
# whole recipe and with each ingredient put back to the paper's form (or the reference's update)
# in turn, for every training seed, evaluates every final policy on
# 40 episodes of eval seed 9000, and prints one Markdown table: E/G over the second half and on
# the approach, progress, collision-free and arrival rates — mean and worst over the seeds.
#
#   SEEDS="0 1 2 3 4" VARIANTS="recipe alpha-5 no-cruise" AGENTS=4 scripts/ablation.sh [OUT_DIR]
#
# Runs go one after another (each uses every core; 4–6 min each on the 2-core machine). OUT_DIR
# (default runs/ablation) keeps the run directories and the table (table.md); a run whose
# evaluation is on disk is not trained again, so an interrupted sweep picks up where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."

seeds="${SEEDS:-0 1 2 3 4}"
agents="${AGENTS:-4}"
all_variants="recipe by-index no-team-destination alpha-5 no-cruise linear-penalty team-formation-credit team-navigation-credit one-minibatch constant-lr reference-lr"
variants="${VARIANTS:-$all_variants}"
out="${1:-runs/ablation}"
mkdir -p "$out"

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"

# The one change a variant makes: a scenario file's [reward] or [observation] line or a training
# file's [mappo] line, over the defaults.
change() {
  case "$1" in
    recipe) echo "" ;;
    by-index) echo 'sim [observation] neighbour_order = "by_index"' ;;
    no-team-destination) echo "sim [observation] team_destination = false" ;;
    alpha-5) echo "sim [reward] alpha = 5.0" ;;
    no-cruise) echo "sim [reward] cruise_fraction = inf" ;;
    linear-penalty) echo 'sim [reward] formation_penalty = "normalized_error"' ;;
    team-formation-credit) echo 'sim [reward] formation_credit = "team"' ;;
    team-navigation-credit) echo 'sim [reward] navigation_credit = "team"' ;;
    one-minibatch) echo "train [mappo] minibatches = 1" ;;
    constant-lr) echo "train [mappo] linear_lr_decay = false" ;;
    reference-lr) echo "train [mappo.adam] lr = 7e-4" ;;
    *) echo "unknown variant '$1'; known: $all_variants" >&2; exit 2 ;;
  esac
}

for variant in $variants; do
  change "$variant" > /dev/null # an unknown name stops the sweep here, not in a subshell
done

for variant in $variants; do
  read -r file table line <<<"$(change "$variant")" || true
  echo "agents = $agents" > "$out/$variant.sim.toml"
  : > "$out/$variant.train.toml"
  if [ -n "${file:-}" ]; then
    printf '%s\n%s\n' "$table" "$line" >> "$out/$variant.$file.toml"
  fi
  for seed in $seeds; do
    run="$out/$variant-seed$seed"
    [ -f "$run/eval-9000.json" ] && continue
    rm -rf "$run"
    "$relform" train --no-progress --run-dir "$run" --config "$out/$variant.sim.toml" \
      --train-config "$out/$variant.train.toml" --curriculum 0:100M --total-env-steps 1M \
      --seed "$seed"
    "$relform" eval --checkpoint "$run" --level 0 --episodes 40 --seed 9000 --json \
      > "$run/eval-9000.json.partial"
    mv "$run/eval-9000.json.partial" "$run/eval-9000.json"
  done
done

python3 - "$out" $variants <<'EOF' | tee "$out/table.md"
import json, os, sys
out, variants = sys.argv[1], sys.argv[2:]
print("| variant | seeds | E/G, second half: mean (worst) | E/G, approach: mean (worst) | progress, m/s: mean (worst) | collision-free: mean (worst) | arrivals: mean (worst) |")
print("|---|---:|---|---|---|---|---|")
for v in variants:
    runs = sorted(d for d in os.listdir(out) if d.startswith(v + "-seed"))
    evals = [json.load(open(f"{out}/{d}/eval-9000.json")) for d in runs
             if os.path.exists(f"{out}/{d}/eval-9000.json")]
    if not evals:
        continue
    def stat(key, worst, fmt):
        xs = [e[key] for e in evals if e[key] is not None]
        return f"{fmt(sum(xs) / len(xs))} ({fmt(worst(xs))})" if xs else "—"
    e4 = lambda x: f"{x:.4f}"
    print(f"| {v} | {len(evals)} | {stat('mean_formation_error_normalized', max, e4)} | "
          f"{stat('approach_formation_error_normalized', max, e4)} | "
          f"{stat('mean_progress_mps', min, lambda x: f'{x:.2f}')} | "
          f"{stat('collision_free_rate', min, lambda x: f'{100 * x:.1f} %')} | "
          f"{stat('arrival_rate', min, lambda x: f'{100 * x:.0f} %')} |")
EOF
