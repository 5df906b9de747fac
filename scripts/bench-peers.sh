#!/usr/bin/env bash
# Times relform's simulator side by side with the Python simulators its users would otherwise
# pick — mpe2 simple_spread, VMAS navigation, JaxMARL's jitted MPE simple_spread — on this
# machine, in one run, from Rust and from relform's Python package, and prints JSON lines plus
# the Markdown tables of docs/BENCHMARKS.md.
#
# The peers are installed from PyPI into a throwaway virtualenv (several GB: VMAS pulls torch),
# and relform's package from ./python (built each time, so it is this checkout's).
# Set PEER_VENV to an existing virtualenv to reuse one; PEER_SECONDS sets seconds per figure.
set -euo pipefail
cd "$(dirname "$0")/.."

source scripts/peers/venv.sh
peer_venv "${PEER_VENV:-}" mpe2==1.1.1 vmas==1.5.2 jaxmarl==0.2.0 jax torch

cargo build --release --quiet -p learner
"$venv/bin/pip" install --quiet ./python
"$venv/bin/python" scripts/peers/bench_peers.py --relform "${RELFORM:-${CARGO_TARGET_DIR:-target}/release/relform}"
