#!/usr/bin/env bash
# Times relform's learner side by side with PyTorch training the same actor and critic the same
# way (same shapes, masks, losses, clip and Adam; scripts/peers/bench_train_torch.py) on this
# machine, in one run, and prints JSON lines plus the Markdown table of docs/BENCHMARKS.md.
#
# torch is installed from PyPI into a throwaway virtualenv (a few GB). Set TORCH_VENV to an
# existing virtualenv with torch to reuse one; ITERATIONS sets relform's iterations per figure,
# ROUNDS the interleaved rounds whose medians the table gives.
set -euo pipefail
cd "$(dirname "$0")/.."

source scripts/peers/venv.sh
peer_venv "${TORCH_VENV:-}" torch

cargo build --release --quiet -p learner
"$venv/bin/python" scripts/peers/bench_vs_pytorch.py --relform "${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}" \
  --iterations "${ITERATIONS:-6}" --rounds "${ROUNDS:-5}"
