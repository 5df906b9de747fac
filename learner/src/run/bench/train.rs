//! `relform bench train`: end-to-end training throughput and the learner's samples per second,
//! from real `relform train` runs (actor processes, iceoryx2, the MAPPO update at the paper's
//! settings: 10 epochs, one minibatch, data chunks of 10 steps).
//!
//! Each configuration is its own `relform train` process, because candle reads its thread count
//! once per process. The figures are medians over the run's iterations after the first (which
//! pays for start-up), read from its `metrics.jsonl`.

use anyhow::{Context, bail};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;

use actors::policy::PolicyShape;
use sim::WorldParams;

use crate::algo::mappo::UpdateTiming;
use crate::run::config::{RolloutTable, RunConfig};
use crate::run::metrics::{self, IterationMetrics};

/// What is measured by `relform bench train`.
#[derive(Debug, Clone)]
pub struct TrainBench {
    /// Comma-separated numbers of actor processes.
    pub actors: Vec<usize>,
    /// Comma-separated learner thread counts (candle's pool).
    pub threads: Vec<usize>,
    /// Environments per actor (default: the training default).
    pub envs_per_actor: Option<usize>,
    /// Iterations per configuration; the first is not counted.
    pub iterations: u64,
    /// Scenario configuration (TOML); default: the built-in MPE defaults (4 agents, square).
    pub config: Option<PathBuf>,
    /// Actors collect with the previous policy while the learner trains (policy lag ≤ 1).
    pub r#async: bool,
}

#[derive(Serialize)]
struct TrainBenchLine {
    actors: usize,
    threads: usize,
    mode: &'static str,
    agents: usize,
    /// The networks' input widths and action count, so a peer can build the same networks.
    obs_width: usize,
    shared_width: usize,
    actions: usize,
    /// Agent samples per iteration (the update's batch).
    samples_per_iteration: u64,
    iterations_measured: usize,
    env_steps_per_s: f64,
    learner_samples_per_s: f64,
    /// Median seconds per iteration: waiting for chunks (rollout and transport) and the
    /// update's phases.
    collect_s: f64,
    #[serde(flatten)]
    timing: UpdateTiming,
}

pub fn train(args: &TrainBench) -> anyhow::Result<()> {
    if args.iterations < 2 {
        bail!(
            "--iterations {}: at least 2 (the first is not counted)",
            args.iterations
        );
    }
    let exe = std::env::current_exe().context("locating the relform executable")?;
    let scratch = std::env::temp_dir().join(format!("relform-bench-train-{}", std::process::id()));
    for &actors in &args.actors {
        for &threads in &args.threads {
            let run_dir = scratch.join(format!("a{actors}-t{threads}"));
            let result = run_one(&exe, &run_dir, args, actors, threads);
            let _ = std::fs::remove_dir_all(&run_dir);
            println!("{}", serde_json::to_string(&result?)?);
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}

fn run_one(
    exe: &Path,
    run_dir: &Path,
    args: &TrainBench,
    actors: usize,
    threads: usize,
) -> anyhow::Result<TrainBenchLine> {
    let rollout = RolloutTable {
        actors: Some(actors),
        envs_per_actor: args.envs_per_actor,
        ..RolloutTable::default()
    }
    .resolve()?;
    let per_iteration = rollout.env_steps_per_iteration();
    let mut command = Command::new(exe);
    command
        .arg("train")
        .arg("--run-dir")
        .arg(run_dir)
        .args(["--actors", &actors.to_string()])
        .args(["--envs", &rollout.envs.to_string()])
        .args(["--threads", &threads.to_string()])
        .args([
            "--total-env-steps",
            &(per_iteration * args.iterations).to_string(),
        ])
        .args(["--checkpoint-every", &(args.iterations + 1).to_string()])
        .arg("--no-progress");
    if let Some(config) = &args.config {
        command.arg("--config").arg(config);
    }
    if args.r#async {
        command.arg("--async");
    }
    let output = command.output().context("starting relform train")?;
    if !output.status.success() {
        bail!(
            "relform train ({actors} actors, {threads} threads) failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let config_path = run_dir.join("config.toml");
    let config = RunConfig::from_toml(
        &std::fs::read_to_string(&config_path)?,
        &config_path.display().to_string(),
    )?;
    let agents = config.sim.agents;
    let shape = PolicyShape::of(&WorldParams::new(config.sim)?);
    let lines = metrics::read(&run_dir.join("metrics.jsonl"))?;
    let Some(measured) = lines.get(1..).filter(|m| !m.is_empty()) else {
        bail!(
            "relform train ({actors} actors, {threads} threads) wrote {} metrics lines; at least 2 are needed",
            lines.len()
        );
    };
    let median_of = |f: &dyn Fn(&IterationMetrics) -> f64| median(measured.iter().map(f).collect());
    Ok(TrainBenchLine {
        actors,
        threads,
        mode: if args.r#async { "async" } else { "sync" },
        agents,
        obs_width: shape.obs_width,
        shared_width: shape.shared_width,
        actions: shape.actions,
        samples_per_iteration: per_iteration * agents as u64,
        iterations_measured: measured.len(),
        env_steps_per_s: median_of(&|m| m.sps),
        learner_samples_per_s: median_of(&|m| m.learner_samples_per_s),
        collect_s: median_of(&|m| m.collect_s),
        timing: UpdateTiming {
            gae_s: median_of(&|m| m.timing.gae_s),
            sequences_s: median_of(&|m| m.timing.sequences_s),
            passes_s: median_of(&|m| m.timing.passes_s),
            forward_s: median_of(&|m| m.timing.forward_s),
            backward_s: median_of(&|m| m.timing.backward_s),
            optimizer_s: median_of(&|m| m.timing.optimizer_s),
        },
    })
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}
