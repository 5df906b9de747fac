//! `relform distill`: its flags, resolved into the distillation's settings.

use clap::Args;
use std::path::PathBuf;

use crate::algo::distill::DistillConfig;
use crate::run::distill::{DistillSession, distill};
use crate::run::train::DEFAULT_CHECKPOINT_EVERY;

/// Options of `relform distill`.
#[derive(Args, Debug, Clone)]
pub struct DistillArgs {
    /// A teacher: a run directory or checkpoint, once per team size (e.g. `--teacher
    /// runs/teachers/3 --teacher runs/teachers/4 --teacher runs/teachers/5`).
    #[arg(long, required = true)]
    pub teacher: Vec<PathBuf>,
    /// The student's scenario (default: the largest teacher's, its neighbour slots without
    /// gaps: packed for teachers by index, else the teachers' order).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the run writes config.toml, distill.jsonl and the student's checkpoint.
    #[arg(long, default_value = "runs/distill")]
    pub run_dir: PathBuf,
    /// The student drives the rollouts, agents disconnect at random inside episodes, and the
    /// teacher of the team size present labels every step (beyond the paper).
    #[arg(long)]
    pub student_sampled: bool,
    /// With --student-sampled: the probability per step that an agent disconnects (down to the
    /// smallest teacher's team size).
    #[arg(long, default_value_t = 0.004)]
    pub disconnect_rate: f32,
    /// Teacher temperature τ: the labels are softmax(logits / τ).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f32,
    /// Stop after this many finished episodes (the paper's 5000).
    #[arg(long, default_value_t = 5000)]
    pub episodes: u64,
    /// Stop when the KL's mean over the last 20 iterations fell by less than this fraction from
    /// the 20 before (0: never).
    #[arg(long, default_value_t = 0.01)]
    pub convergence_tolerance: f64,
    /// Agent samples per minibatch (the paper's 1000).
    #[arg(long, default_value_t = 1000)]
    pub batch: usize,
    /// Passes over each teacher's buffer per iteration.
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Actor processes per teacher.
    #[arg(long, default_value_t = 1)]
    pub actors_per_teacher: usize,
    /// Environments per actor: each teacher's buffer is its actors' environments.
    #[arg(long, default_value_t = 16)]
    pub envs_per_actor: usize,
    /// A checkpoint every this many iterations (and at the end).
    #[arg(long, default_value_t = DEFAULT_CHECKPOINT_EVERY)]
    pub checkpoint_every: u64,
    /// Seed of the student, the environments and the minibatches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Learner threads (default 2).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No line per iteration on stderr.
    #[arg(long)]
    pub no_progress: bool,
}

/// Runs `relform distill`.
pub fn run(args: DistillArgs) -> anyhow::Result<()> {
    distill(DistillSession {
        teachers: args.teacher,
        scenario: args.config,
        run_dir: args.run_dir,
        distill: DistillConfig {
            temperature: args.temperature,
            batch: args.batch,
            epochs: args.epochs,
            episodes: args.episodes,
            convergence_tolerance: args.convergence_tolerance,
            student_sampled: args.student_sampled,
            disconnect_rate: args.disconnect_rate,
            ..DistillConfig::default()
        },
        actors_per_teacher: args.actors_per_teacher,
        envs_per_actor: args.envs_per_actor,
        checkpoint_every: args.checkpoint_every,
        seed: args.seed,
        threads: args.threads,
        show_progress: !args.no_progress,
    })
}
