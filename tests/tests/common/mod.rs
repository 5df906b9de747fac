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

/// `relform eval --scenario adaptation` of this policy over `episodes` episodes; callers add
/// `--json`, `--config`, `--plot`.
pub fn adaptation_eval(checkpoint: &Path, episodes: usize) -> Command {
    let mut command = relform();
    command
        .args(["eval", "--scenario", "adaptation", "--episodes"])
        .arg(episodes.to_string())
        .arg("--checkpoint")
        .arg(checkpoint);
    command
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

/// A small scenario: `agents` agents in `slots` observation slots, regular polygon of side 2 m,
/// 8 lidar rays, 100-step episodes.
pub fn tiny_scenario(agents: usize, slots: usize) -> String {
    format!(
        "agents = {agents}\nmax_agents = {slots}\n[lidar]\nrays = 8\n[formation]\nside = 2.0\n[scenario]\nepisode_length = 100\n"
    )
}

/// One actor of 16 environments, 50-step chunks, 4 epochs: 800 env steps an iteration.
pub const TINY_TRAINING: &str = r#"
[rollout]
actors = 1
envs_per_actor = 16
chunk_steps = 50
[mappo]
epochs = 4
"#;

/// Every line of a JSON-lines file (none if it does not exist yet).
pub fn json_lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `--config SCENARIO --train-config TRAINING --run-dir RUN`.
pub fn run_files(scenario: &Path, training: &Path, run: &Path) -> Vec<std::ffi::OsString> {
    let mut args = Vec::new();
    for (flag, path) in [
        ("--config", scenario),
        ("--train-config", training),
        ("--run-dir", run),
    ] {
        args.push(flag.into());
        args.push(path.as_os_str().to_owned());
    }
    args
}
