#!/usr/bin/env bash
# The Python package's tests: installs ./python with its test dependencies (maturin builds the
# extension; pytest, PettingZoo, Gymnasium and TensorBoard come from PyPI) into a virtualenv,
# and runs pytest python/tests. The extension is built with the dev profile, whose dependencies
# `cargo test --workspace` has already compiled (python/Cargo.toml keeps their features the
# same), so only the learner and the extension compile here. The TensorBoard tests run the
# `relform` command line: the `relform-under-test` binary `cargo test --workspace` has built
# (the same `learner::cli`), else the `relform` binary, built here, unless $RELFORM names one.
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
MATURIN_PEP517_ARGS="--profile dev" "$venv/bin/pip" install --quiet "./python[test]"
if [ -z "${RELFORM:-}" ]; then
  # `cargo build --bin relform` would build the world again: without the tests' dev-dependencies
  # the features of shared crates differ, and so does every crate above them.
  RELFORM="${CARGO_TARGET_DIR:-target}/debug/relform-under-test"
  if [ ! -x "$RELFORM" ]; then
    cargo build --quiet --bin relform
    RELFORM="${CARGO_TARGET_DIR:-target}/debug/relform"
  fi
  export RELFORM
fi
"$venv/bin/python" -m pytest -q python/tests
