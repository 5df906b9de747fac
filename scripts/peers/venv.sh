# Sourced by the peer benchmarks. `peer_venv DIR PACKAGE...` sets $venv to DIR, an existing
# virtualenv to reuse, or, when DIR is empty, to a fresh one in a temporary folder removed on
# exit; a virtualenv without python yet gets pip upgraded and the packages installed from PyPI.
peer_venv() {
  venv="$1"
  shift
  if [ -z "$venv" ]; then
    scratch="$(mktemp -d)"
    trap 'rm -rf "$scratch"' EXIT
    venv="$scratch/venv"
  fi
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --upgrade pip
    "$venv/bin/pip" install --quiet "$@"
  fi
}
