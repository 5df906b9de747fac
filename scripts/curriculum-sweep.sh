#!/usr/bin/env bash
# The curriculum's benefit, measured (paper §IV-C.4, Fig. 5b): the main job — the default scenario
# with the adaptive curriculum — against the same budget spent at level 4 from the start, for
# each training seed; then every final policy evaluated at level 4, one Markdown table (per run,
# then each arm's mean and worst) and one figure of the arms' training curves (mean and range
# over the seeds).
#
#   scripts/curriculum-sweep.sh [OUT_DIR]                      # 5 seeds × 2 arms × 5 M env steps
#   BUDGET=2M EPSILONS="0.01 0.05" SEEDS="0 1" EPISODES=20 scripts/curriculum-sweep.sh runs/eps
#
# EPSILONS, when set, replaces the default curriculum by one arm per escalation threshold ε (at
# most 3). Runs go one after another (each uses every core) and a finished run is not retrained;
# OUT_DIR (default runs/sweep) keeps the run directories, table.md and curves.png. Extra
# `relform train` flags: TRAIN_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."

budget="${BUDGET:-5M}"
epsilons="${EPSILONS:-}"
seeds="${SEEDS:-0 1 2 3 4}"
episodes="${EPISODES:-100}"
eval_seed="${EVAL_SEED:-13000}"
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
  "$relform" eval --checkpoint "$out/$name" --level 4 --episodes "$episodes" --seed "$eval_seed" \
    --json > "$out/$name/eval-level4.json"
}

arms=()
for eps in ${epsilons:-default}; do
  if [ "$eps" = default ]; then arm=curriculum; else arm="curriculum-eps$eps"; fi
  arms+=("$arm")
  for seed in $seeds; do
    if [ "$eps" = default ]; then
      train "$arm-seed$seed" --seed "$seed"
    else
      config="$out/$arm.toml"
      printf '[curriculum.adaptive]\nepsilon = %s\n' "$eps" > "$config"
      train "$arm-seed$seed" --seed "$seed" --train-config "$config"
    fi
  done
done
arms+=(direct-level4)
for seed in $seeds; do
  train "direct-level4-seed$seed" --seed "$seed" --curriculum "4:$budget"
done

groups=()
for arm in "${arms[@]}"; do
  groups+=(--group "$arm=$(printf "$out/$arm-seed%s," $seeds)")
done
"$relform" plot "${groups[@]}" --out "$out/curves.png" > /dev/null

python3 - "$out" "$eval_seed" "$episodes" "$seeds" "${arms[@]}" <<'PY' | tee "$out/table.md"
import json, pathlib, statistics, sys
out, eval_seed, episodes = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
seeds, arms = sys.argv[4].split(), sys.argv[5:]
print(f"Level 4, {episodes} episodes from eval seed {eval_seed}.\n")
print("| run | final level | env steps at level 0 / 1 / 2 / 3 / 4 | E/G (2nd half) | collision-free | progress | arrivals |")
print("|---|---|---|---|---|---|---|")
results = {arm: [] for arm in arms}
for arm in arms:
    for run in (out / f"{arm}-seed{seed}" for seed in seeds):
        lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]
        per_level, previous = [0] * 5, 0
        for m in lines:
            per_level[m["level"]] += m["env_steps"] - previous
            previous = m["env_steps"]
        e = json.loads((run / "eval-level4.json").read_text())
        results[arm].append(e)
        steps = " / ".join(f"{s / 1e6:.2f} M" for s in per_level)
        print(f"| {run.name} | {lines[-1]['level']} | {steps} | {e['mean_formation_error_normalized']:.4f} "
              f"| {100 * e['collision_free_rate']:.0f} % | {e['mean_progress_mps']:.3f} m/s "
              f"| {100 * e['arrival_rate']:.0f} % |")
print("\n| arm: mean (worst) | E/G (2nd half) | collision-free | progress | arrivals |")
print("|---|---|---|---|---|")
for arm, evals in results.items():
    def col(key, worst, scale=1.0, fmt="{:.4f}"):
        values = [scale * e[key] for e in evals]
        return f"{fmt.format(statistics.mean(values))} ({fmt.format(worst(values))})"
    print(f"| {arm} ({len(evals)} seeds) | {col('mean_formation_error_normalized', max)} "
          f"| {col('collision_free_rate', min, 100, '{:.1f} %')} "
          f"| {col('mean_progress_mps', min, fmt='{:.3f}')} m/s "
          f"| {col('arrival_rate', min, 100, '{:.0f} %')} |")
PY
