#!/usr/bin/env bash
# Robustness of the relative sensing (docs/RESULTS.md): a trained policy evaluated under the
# simulator's sensing noise and link dropout, one factor at a time and all three at their worst —
# range noise σ = 0, 0.05, 0.1 m; bearing noise 0, 2°, 5°; dropout 0, 10 %, 30 % — on the same
# seeded episodes. Prints a Markdown table of E/G and the collision-free rate.
#
#   CHECKPOINT=runs/mve3 CONFIG=configs/mve-3-triangle.toml EPISODES=100 scripts/robustness.sh
#
# CONFIG must not have a [sensing] table of its own (this script appends one per row).
set -euo pipefail
cd "$(dirname "$0")/.."

checkpoint="${CHECKPOINT:-runs/mve3}"
config="${CONFIG:-configs/mve-3-triangle.toml}"
episodes="${EPISODES:-100}"
seed="${SEED:-9000}"
level="${LEVEL:-0}"
out="${OUT:-runs/robustness}"
mkdir -p "$out"

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"

# name, range σ (m), bearing σ (degrees), dropout
rows=(
  "none 0 0 0"
  "range-0.05 0.05 0 0"
  "range-0.1 0.1 0 0"
  "bearing-2deg 0 2 0"
  "bearing-5deg 0 5 0"
  "dropout-10 0 0 0.1"
  "dropout-30 0 0 0.3"
  "all-worst 0.1 5 0.3"
)
: > "$out/summary.jsonl"
for row in "${rows[@]}"; do
  read -r name range bearing dropout <<< "$row"
  scenario="$out/$name.toml"
  cp "$config" "$scenario"
  bearing_rad=$(awk -v d="$bearing" 'BEGIN { printf "%.6f", d * 3.14159265358979 / 180 }')
  printf '\n[sensing]\nrange_noise_std = %s\nbearing_noise_std = %s\nlink_dropout = %s\n' \
    "$range" "$bearing_rad" "$dropout" >> "$scenario"
  "$relform" eval --controller "policy:$checkpoint" --config "$scenario" --level "$level" \
    --episodes "$episodes" --seed "$seed" --json \
    | sed "s/^{/{\"row\":\"$name\",\"range_std\":$range,\"bearing_deg\":$bearing,\"dropout\":$dropout,/" \
    >> "$out/summary.jsonl"
done

python3 - "$out/summary.jsonl" <<'PY' | tee "$out/table.md"
import json, sys
print("| range noise σ (m) | bearing noise σ | link dropout | E/G (second half) | E/G (final) | collision-free | arrived |")
print("|---:|---:|---:|---:|---:|---:|---:|")
for line in open(sys.argv[1]):
    r = json.loads(line)
    print(f"| {r['range_std']} | {r['bearing_deg']}° | {100 * r['dropout']:.0f} % "
          f"| {r['mean_formation_error_normalized']:.4f} | {r['final_formation_error_normalized']:.4f} "
          f"| {100 * r['collision_free_rate']:.0f} % | {100 * r['arrival_rate']:.0f} % |")
PY
