#!/usr/bin/env bash
# The paper's baseline comparison (§IV-C.2, Fig. 4): the MAPPO formation policy against MPC,
# fuzzy control and the RL leader-follower, 4 agents, square of side 4 m, level 3, on the same
# seeded episodes, then the two learned controllers again acting on their distributions' mean
# command through the error diffusion that MPC and fuzzy act through (`--act dither`). Writes
# the two Markdown tables into docs/RESULTS.md (between the `baselines:begin` and
# `baselines:end` markers) and the figure of E/G and navigation reward against the step (the
# four as they sample) to docs/images/results/baselines.png.
#
#   EPISODES=100 SEED=5000 scripts/compare-baselines.sh
#
# The policies are the shipped ones (POLICY, LEADER_FOLLOWER override them). A missing
# leader-follower model is trained first (`relform train --config configs/leader-follower.toml`,
# about 20 minutes here) and exported to models/.
set -euo pipefail
cd "$(dirname "$0")/.."

episodes="${EPISODES:-100}"
seed="${SEED:-5000}"
policy="${POLICY:-models/mpe-4-square.safetensors}"
leader_follower="${LEADER_FOLLOWER:-models/leader-follower-4-square.safetensors}"
out=runs/compare-baselines
figure=docs/images/results/baselines.png
mkdir -p "$out"

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"

if [ ! -f "$leader_follower" ]; then
  "$relform" train --no-progress --config configs/leader-follower.toml \
    --run-dir runs/leader-follower --total-env-steps 4M --curriculum 0:1M,1:750k,2:750k,3:1.5M
  "$relform" export --checkpoint runs/leader-follower --output "$leader_follower"
fi

controllers=(
  --controller "policy:$policy"
  --controller mpc
  --controller fuzzy
  --controller "leader-follower:$leader_follower"
)
common=(--agents 4 --level 3 --episodes "$episodes" --seed "$seed")
"$relform" eval "${controllers[@]}" "${common[@]}" --json --markdown "$out/table.md" \
  --plot "$figure" > "$out/summary.jsonl"
cat "$out/table.md"
"$relform" eval --controller "policy:$policy" --controller "leader-follower:$leader_follower" \
  "${common[@]}" --act dither --json --markdown "$out/table-dither.md" > "$out/summary-dither.jsonl"
cat "$out/table-dither.md"

# The tables replace what stands between the markers in docs/RESULTS.md.
{
  printf '%s\n\n' '<!-- baselines:begin (scripts/compare-baselines.sh writes this block) -->'
  cat "$out/table.md"
  printf '\nThe learned controllers dithered (`--act dither`), on the same episodes:\n\n'
  cat "$out/table-dither.md"
  printf '\nCommand: `EPISODES=%s SEED=%s scripts/compare-baselines.sh` (commit %s).\n\n' \
    "$episodes" "$seed" "$(git rev-parse --short HEAD)"
  printf '%s\n' '<!-- baselines:end -->'
} > "$out/block.md"
awk -v block="$out/block.md" '
  /<!-- baselines:begin/ { while ((getline line < block) > 0) print line; skipping = 1; next }
  /<!-- baselines:end -->/ { skipping = 0; next }
  !skipping { print }
' docs/RESULTS.md > "$out/RESULTS.md"
mv "$out/RESULTS.md" docs/RESULTS.md
echo "wrote docs/RESULTS.md and $figure"
