#!/usr/bin/env bash
# Soak test (not in CI): a training run disturbed as a workstation disturbs it, and the proof that
# nothing was lost. For MINUTES (default 20) of training the level-0 recipe, an actor process is,
# every 20–60 s at random, killed (SIGKILL) or stopped (SIGSTOP, then SIGCONT after 5–15 s), and
# the learner itself is killed (SIGKILL) and resumed (`--resume`) twice, at a third and two thirds
# of the time; then the run is stopped with Ctrl-C (its checkpoint). An undisturbed run of the
# same seed trains to the same env steps. It prints per actor slot the chunks received, lost
# (gaps in the slot's sequence numbers) and restarts from the run's metrics, the chunks refused
# and dropped, and both policies' evaluation side by side. Exits 1 if a chunk was lost.
#
#   MINUTES=20 SEED=0 EPISODES=40 scripts/soak.sh [OUT_DIR]
#
# OUT_DIR (default runs/soak) keeps both run directories, the learner's logs and the disturbance
# log (disturbances.log).
set -euo pipefail
cd "$(dirname "$0")/.."

minutes="${MINUTES:-20}"
seed="${SEED:-0}"
episodes="${EPISODES:-40}"
out="${1:-runs/soak}"
mkdir -p "$out"

cargo build --release --quiet -p learner
relform="${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"
recipe=(--config configs/mpe-4-square-formation-first.toml
        --train-config configs/train/4-minibatches.toml
        --curriculum 0:100M --seed "$seed" --no-progress)
soaked="$out/soaked"
calm="$out/undisturbed"
log="$out/disturbances.log"
rm -rf "$soaked" "$calm"
: > "$log"
note() { echo "$(date +%T) $*" | tee -a "$log"; }

start_learner() { # first | resume
  local session="$1"
  if [ "$session" = first ]; then
    "$relform" train --run-dir "$soaked" "${recipe[@]}" --total-env-steps 1000M \
      >> "$out/soaked.log" 2>&1 &
  else
    "$relform" train --resume "$soaked" --no-progress >> "$out/soaked.log" 2>&1 &
  fi
  learner=$!
  note "learner started ($session), pid $learner"
}

start_learner first
started=$SECONDS
learner_kills_at=($((minutes * 60 / 3)) $((minutes * 60 * 2 / 3)))
actor_kills=0
actor_stops=0
learner_kills=0
next=$((SECONDS + 20 + RANDOM % 41))
while kill -0 "$learner" 2>/dev/null && [ $((SECONDS - started)) -lt $((minutes * 60)) ]; do
  sleep 1
  elapsed=$((SECONDS - started))
  if [ "$learner_kills" -lt 2 ] && [ "$elapsed" -ge "${learner_kills_at[$learner_kills]}" ]; then
    kill -KILL "$learner" 2>/dev/null || true
    wait "$learner" 2>/dev/null || true
    learner_kills=$((learner_kills + 1))
    note "learner killed (SIGKILL) at ${elapsed} s"
    # Its actors notice that their learner is gone and end; the kernel releases the run lock.
    sleep 3
    start_learner resume
    continue
  fi
  if [ "$SECONDS" -ge "$next" ]; then
    next=$((SECONDS + 20 + RANDOM % 41))
    mapfile -t actors < <(pgrep -P "$learner" || true)
    [ "${#actors[@]}" -gt 0 ] || continue
    victim="${actors[RANDOM % ${#actors[@]}]}"
    if [ $((RANDOM % 2)) -eq 0 ]; then
      kill -KILL "$victim" 2>/dev/null && actor_kills=$((actor_kills + 1))
      note "actor pid $victim killed (SIGKILL)"
    else
      pause=$((5 + RANDOM % 11))
      kill -STOP "$victim" 2>/dev/null && actor_stops=$((actor_stops + 1))
      note "actor pid $victim stopped (SIGSTOP) for $pause s"
      sleep "$pause"
      kill -CONT "$victim" 2>/dev/null || true
    fi
  fi
done
kill -0 "$learner" 2> /dev/null || { echo "the soaked run ended early: $out/soaked.log" >&2; exit 1; }
kill -INT "$learner"
wait "$learner" || { echo "the soaked run failed: $out/soaked.log" >&2; exit 1; }
trained=$(python3 -c 'import json, sys
print(json.loads(open(sys.argv[1]).read().splitlines()[-1])["env_steps"])' "$soaked/metrics.jsonl")
note "soaked run stopped (Ctrl-C) after $minutes min at $trained env steps"

"$relform" train --run-dir "$calm" "${recipe[@]}" --total-env-steps "$trained" \
  > "$out/undisturbed.log" 2>&1
note "undisturbed run finished"
for run in "$soaked" "$calm"; do
  "$relform" eval --checkpoint "$run" --level 0 --episodes "$episodes" --seed 7000 --json \
    > "$run/eval-7000.json"
done

python3 - "$soaked" "$calm" "$actor_kills" "$actor_stops" "$learner_kills" <<'EOF'
import json, sys
soaked, calm, kills, stops, learner_kills = sys.argv[1:]
last = json.loads(open(f"{soaked}/metrics.jsonl").read().splitlines()[-1])
print(f"disturbances: {kills} actor kills, {stops} actor stops, {learner_kills} learner kills")
print(f"iterations {last['iteration']}, env steps {last['env_steps']}, "
      f"chunks refused {last['chunks_rejected']}, dropped as stale {last['chunks_dropped']}")
print("| actor slot | chunks received | lost | restarts |")
print("|---|---:|---:|---:|")
lost = 0
for k, a in enumerate(last["actors"]):
    print(f"| {k} | {a['chunks']} | {a['lost']} | {a['respawns']} |")
    lost += a["lost"]
print()
print("| run | E/G (second half) | collision-free | progress (m/s) | wall (s) |")
print("|---|---:|---:|---:|---:|")
for name, run in (("soaked", soaked), ("undisturbed", calm)):
    e = json.load(open(f"{run}/eval-7000.json"))
    wall = json.loads(open(f"{run}/metrics.jsonl").read().splitlines()[-1])["wall_s"]
    print(f"| {name} | {e['mean_formation_error_normalized']:.4f} | "
          f"{100 * e['collision_free_rate']:.1f} % | {e['mean_progress_mps']:.3f} | {wall:.0f} |")
sys.exit(1 if lost else 0)
EOF
