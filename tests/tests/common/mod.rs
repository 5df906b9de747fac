//! Helpers every integration test binary shares (`mod common;`): the `relform` binary under
//! test, scratch directories, repository paths and a command's output.

// Each test binary uses its own subset.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `relform` binary built for these tests.
pub const RELFORM: &str = env!("CARGO_BIN_EXE_relform-under-test");

pub fn relform() -> Command {
    Command::new(RELFORM)
}

/// A fresh directory for one test, emptied if a previous run left it.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relform-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A path inside the repository.
pub fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

/// What a successful command printed (its stderr on failure).
pub fn stdout_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "stderr:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}
