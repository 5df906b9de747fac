//! `relform eval`: seeded episodes under trained policies and the baselines, reported.

use clap::Args;
use std::path::PathBuf;

use crate::run::evaluate::{ControllerSpec, DEFAULT_MODEL, Evaluation, Experiment, evaluate};

/// Options of `relform eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// The formation policy to evaluate when no `--controller` is given: a run directory or a
    /// checkpoint file (e.g. models/mpe-4-square.safetensors).
    #[arg(long, default_value = DEFAULT_MODEL, conflicts_with = "controller")]
    pub checkpoint: PathBuf,
    /// Who drives, once per controller to compare, all on the same episodes:
    /// `policy:RUN_DIR`, `mpc`, `fuzzy` or `leader-follower:RUN_DIR`.
    #[arg(long)]
    pub controller: Vec<ControllerSpec>,
    /// Scenario to evaluate in (default: the first checkpoint's, else the built-in one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `adaptation`: the formation-adaptation experiment (5 agents, disconnections at steps 144
    /// and 263 unless `--config` says otherwise); reports the recovery after each.
    #[arg(long, value_enum, default_value_t = Experiment::Standard)]
    pub scenario: Experiment,
    /// Number of agents (default: the scenario's).
    #[arg(long)]
    pub agents: Option<usize>,
    /// Curriculum level (default: the scenario's).
    #[arg(long)]
    pub level: Option<usize>,
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Episode k uses seed + k.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    #[command(flatten)]
    pub acting: super::ActArg,
    /// One JSON object per controller instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Also write the Markdown table to this file (with `--json`, for a record of both).
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// A PNG of mean E/G and navigation reward against the step, every controller on it.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every episode as a JSON-lines trace (docs/TRACE.md); one controller only.
    #[arg(long)]
    pub trace: Option<PathBuf>,
}

/// Runs `relform eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let controllers = if args.controller.is_empty() {
        vec![ControllerSpec::Policy(args.checkpoint)]
    } else {
        args.controller
    };
    evaluate(&Evaluation {
        controllers,
        config: args.config,
        experiment: args.scenario,
        agents: args.agents,
        level: args.level,
        episodes: args.episodes,
        seed: args.seed,
        act: args.acting.act,
        json: args.json,
        markdown: args.markdown,
        plot: args.plot,
        trace: args.trace,
    })
}
