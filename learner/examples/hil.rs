//! The hardware-in-the-loop stand-in as a program: the simulator plays the cars, one
//! `relform drive` process per car, and the episode is compared with `relform eval`'s of the
//! same checkpoint and seed.
//!
//! ```sh
//! cargo build --release
//! cargo run --release -p learner --example hil -- [CHECKPOINT] [CONFIG] [SEED]
//! ```
//!
//! Defaults: the shipped 4-agent policy, its own scenario, seed 1000. Prints the `relform drive`
//! episode's statistics and how far the two traces lie apart (docs/DEPLOY.md).

use anyhow::bail;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let checkpoint = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "models/mpe-4-square.safetensors".into()),
    );
    let config = args.next().map(PathBuf::from);
    let seed: u64 = args.next().map_or(Ok(1000), |s| s.parse())?;
    // The release build of this workspace, wherever CARGO_TARGET_DIR puts it (RELFORM overrides).
    let relform = std::env::var_os("RELFORM")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("CARGO_TARGET_DIR").unwrap_or_else(|| "target".into()))
                .join("release/relform")
        });
    if !relform.exists() {
        bail!(
            "{} is missing: run `cargo build --release` first",
            relform.display()
        );
    }
    let dir = std::env::temp_dir().join(format!("relform-hil-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (eval_trace, hil_trace) = (dir.join("eval.jsonl"), dir.join("hil.jsonl"));

    let scenario = match &config {
        Some(path) => sim::SimConfig::from_file(path)?,
        None => {
            learner::run::checkpoint::Checkpoint::load(&checkpoint)?
                .config
                .sim
        }
    };
    learner::run::drive::eval_trace(&relform, &checkpoint, config.as_deref(), seed, &eval_trace)?;
    let stats = learner::run::drive::hardware_in_the_loop(
        &relform,
        &checkpoint,
        scenario,
        seed,
        seed,
        &hil_trace,
    )?;
    println!(
        "relform drive × {}: {}",
        stats.agents_at_end,
        serde_json::to_string(&stats)?
    );
    let diff = learner::run::drive::compare_traces(&eval_trace, &hil_trace)?;
    println!("traces apart: {}", serde_json::to_string(&diff)?);
    std::fs::remove_dir_all(&dir).ok();
    if diff.action_mismatches > 0 || diff.length_difference > 0 {
        bail!("the deployed runtime did not drive as relform eval does");
    }
    Ok(())
}
