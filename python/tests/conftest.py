"""Paths the tests share: the repository (configs, shipped models) and the `relform` binary."""

import os
import pathlib
import shutil

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture
def repo():
    return REPO


@pytest.fixture
def relform_binary():
    """The `relform` command line: $RELFORM, else the newer of the workspace's release and debug
    builds, else the one on the PATH."""
    if os.environ.get("RELFORM"):
        return os.environ["RELFORM"]
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    builds = [p for p in (target / "release" / "relform", target / "debug" / "relform") if p.is_file()]
    if builds:
        return str(max(builds, key=lambda p: p.stat().st_mtime))
    if shutil.which("relform"):
        return shutil.which("relform")
    pytest.fail("no relform binary: run `cargo build --release` (or set RELFORM) first")
