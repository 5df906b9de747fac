#!/usr/bin/env bash
# Remote actor hosts, measured (not in CI; as root, for the network namespaces): two namespaces
# joined by a veth pair stand for the learner's machine and an actor host.
#
#  1. `relform bench transport` at the real chunk size (2 actors × 16 environments × 100 steps of
#     the default scenario: 2 499 200 bytes): iceoryx2 and Zenoh on one host (loopback), then
#     Zenoh with the producers in the host's namespace (across the veth pair);
#  2. training: ITERATIONS of the default run with 2 local actors, against the same run with one
#     local actor and one on the actor host; the median env steps/s and the learner's idle time
#     (the share of an iteration spent waiting for chunks) of each.
#
# Both "machines" share this machine's cores: the figures bound the transport's cost, not a
# second machine's gain. A veth pair is memory-speed; a real link's bandwidth is its own limit
# (docs/DISTRIBUTED.md turns the bytes per env step into hosts per link).
#
#   SECONDS_PER_FIGURE=3 ITERATIONS=40 scripts/bench-remote.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."

seconds="${SECONDS_PER_FIGURE:-3}"
iterations="${ITERATIONS:-40}"
out="${1:-runs/bench-remote}"
mkdir -p "$out"
cargo build --release --quiet -p learner
relform="$(realpath "${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}")"
chunk=2499200

learner_ns=rf-bench-l
host_ns=rf-bench-h
cleanup() {
  ip netns del "$host_ns" 2>/dev/null || true
  ip netns del "$learner_ns" 2>/dev/null || true
}
trap cleanup EXIT
cleanup
ip netns add "$learner_ns"
ip netns add "$host_ns"
ip link add rfbl netns "$learner_ns" type veth peer name rfbh netns "$host_ns"
ip -n "$learner_ns" addr add 10.214.0.1/24 dev rfbl
ip -n "$host_ns" addr add 10.214.0.2/24 dev rfbh
for ns in "$learner_ns" "$host_ns"; do ip -n "$ns" link set lo up; done
ip -n "$learner_ns" link set rfbl up
ip -n "$host_ns" link set rfbh up

echo "== transport: one host (loopback), then across the veth pair" >&2
"$relform" bench transport --transport iceoryx2,zenoh --chunk-bytes "$chunk" --actors 1,2 \
  --seconds "$seconds" | grep -v agent_steps_per_s | tee "$out/transport.jsonl"
ip netns exec "$learner_ns" "$relform" bench transport --transport zenoh --chunk-bytes "$chunk" \
  --actors 1,2 --seconds "$seconds" --zenoh-listen tcp/10.214.0.1:7448 \
  --producer-netns "$host_ns" | tee -a "$out/transport.jsonl"

echo "== training: 2 local actors, then 1 local + 1 on the actor host" >&2
steps=$((iterations * 3200))
rm -rf "$out/local" "$out/mixed" "$out/credentials"
"$relform" train --no-progress --actors 2 --total-env-steps "$steps" --run-dir "$out/local" \
  2> "$out/local.log"
"$relform" credentials "$out/credentials" > /dev/null
ip netns exec "$learner_ns" "$relform" train --no-progress --actors 1 --remote-actors 1 \
  --listen tcp/10.214.0.1:7447 --credentials "$out/credentials" --total-env-steps "$steps" \
  --run-dir "$out/mixed" 2> "$out/mixed.log" &
learner=$!
ip netns exec "$host_ns" "$relform" actors --connect tcp/10.214.0.1:7447 \
  --credentials "$out/credentials" --actors 1 --host bench-host 2> "$out/host.log" &
host=$!
wait "$learner"
wait "$host" || true

python3 - "$out" <<'EOF'
import json, statistics, sys
out = sys.argv[1]
for name in ("local", "mixed"):
    lines = [json.loads(l) for l in open(f"{out}/{name}/metrics.jsonl")]
    lines = lines[len(lines) // 4:]  # past the warm-up
    sps = statistics.median(m["sps"] for m in lines)
    idle = statistics.median(m["collect_s"] / (m["collect_s"] + m["update_s"]) for m in lines)
    remote = sum(m.get("remote_chunks") or 0 for m in lines)
    print(json.dumps({"run": name, "iterations": len(lines), "median_env_steps_per_s": round(sps),
                      "median_learner_idle": round(idle, 3), "remote_chunks": remote,
                      "remote_hosts": lines[-1].get("remote_hosts")}))
EOF
