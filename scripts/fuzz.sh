#!/usr/bin/env bash
# Fuzzes the five boundaries where relform reads outside bytes (fuzz/src/lib.rs: a rollout chunk,
# a message off an actor host's link, the scenario and training TOML, a checkpoint file,
# `relform drive`'s message lines) with
# cargo fuzz, SECONDS_PER_TARGET each (default 300), one after another. Not part of CI.
#
#   SECONDS_PER_TARGET=300 scripts/fuzz.sh [TARGET...]
#
# Installs cargo-fuzz when missing. Each corpus starts from real inputs: configs/ for the TOML
# target, models/ for the checkpoint target, DEPLOY.md's example line for the drive target (the
# link's harness frames its messages itself and starts empty). An
# input that panics, runs over 10 s or takes over 4 GiB is a crash: libFuzzer saves it under
# fuzz/artifacts/TARGET/ and the script stops there; turn it into a regression test in the crate
# it crashed, fix it, and run again. Without a sanitizer (`-s none`): the code under test is
# safe Rust but for the aligned views, which the chunk target checks itself.
set -euo pipefail
cd "$(dirname "$0")/.."

per_target="${SECONDS_PER_TARGET:-300}"
if [ "$#" -gt 0 ]; then targets=("$@"); else
  targets=(rollout_chunk remote_messages config_toml checkpoint drive_lines)
fi
command -v cargo-fuzz > /dev/null || cargo install cargo-fuzz --locked

corpus=fuzz/corpus
mkdir -p "$corpus"/{rollout_chunk,remote_messages,config_toml,checkpoint,drive_lines}
cp configs/*.toml "$corpus/config_toml/"
# Training files apart: configs/paper.toml and configs/train/paper.toml share a name.
for file in configs/train/*.toml; do cp "$file" "$corpus/config_toml/train-$(basename "$file")"; done
cp models/*.safetensors "$corpus/checkpoint/"
printf '%s\n' '{"time": 3.0, "neighbours": [{"range": 0.81, "bearing": 1.05}, null], "destination": {"range": 4.6, "bearing": -0.12}, "lidar": {"range": 0.52, "bearing": 0.4}}' \
  > "$corpus/drive_lines/deploy-example"

for target in "${targets[@]}"; do
  echo "== $target: ${per_target} s"
  cargo fuzz run -s none "$target" "$corpus/$target" -- \
    -max_total_time="$per_target" -timeout=10 -rss_limit_mb=4096 -print_final_stats=1
done
