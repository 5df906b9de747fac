#!/usr/bin/env bash
# The Python package's tests: installs ./python with its test dependencies (maturin builds the
# extension; pytest, PettingZoo, Gymnasium and TensorBoard come from PyPI) into a virtualenv,
# and runs pytest python/tests. The TensorBoard tests run the `relform` binary: this builds it
# (the dev profile `cargo test --workspace` has already built) unless $RELFORM names one.
#
# PYTHON_VENV: an existing virtualenv to install into (default: a throwaway one).
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${PYTHON_VENV:-}"
if [ -z "$venv" ]; then
  scratch="$(mktemp -d)"
  trap 'rm -rf "$scratch"' EXIT
  venv="$scratch/venv"
fi
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet "./python[test]"
if [ -z "${RELFORM:-}" ]; then
  cargo build --quiet --bin relform
  export RELFORM="${CARGO_TARGET_DIR:-target}/debug/relform"
fi
"$venv/bin/python" -m pytest -q python/tests
