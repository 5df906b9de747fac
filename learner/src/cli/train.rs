//! `relform train`: its flags, resolved into a run configuration — the defaults, then the
//! `--config` and `--train-config` files, then the flags — or into the run to resume.

use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

use crate::algo::curriculum::{CurriculumPlan, parse_steps};
use crate::run::checkpoint;
use crate::run::config::{RolloutMode, RunConfig, TrainFile};
use crate::run::launch::Listen;
use crate::run::scenario::load_config;
use crate::run::train::{
    DEFAULT_CHECKPOINT_EVERY, DEFAULT_TOTAL_ENV_STEPS, TrainSession, TrainStart, train,
};

/// Options of `relform train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Scenario configuration (TOML, as for `relform sim`); default: the built-in 4-agent square.
    #[arg(long, conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Training settings (TOML with optional `[rollout]`, `[curriculum]`, `[mappo]` tables;
    /// docs/METRICS.md lists them); flags override it.
    #[arg(long, conflicts_with = "resume")]
    pub train_config: Option<PathBuf>,
    /// Where the run writes config.toml, metrics.jsonl and its checkpoint.
    #[arg(long, default_value = "runs/train", conflicts_with = "resume")]
    pub run_dir: PathBuf,
    /// Stop after this many env steps (default 5 M; with --resume: a new budget for the run).
    #[arg(long, value_parser = parse_steps)]
    pub total_env_steps: Option<u64>,
    /// Curriculum level to start at (0–4).
    #[arg(long, conflicts_with = "resume")]
    pub level: Option<usize>,
    /// Continue the run in this directory from its checkpoint.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Start the networks from this run's or file's parameters (fine-tuning, e.g. an MPE policy
    /// in the MVE setting) instead of a fresh initialization, with its value normalizer's
    /// statistics (the critic predicts in their units); optimizer and counters start fresh. Its
    /// observation layout must be this scenario's.
    #[arg(long, conflicts_with = "resume")]
    pub init_from: Option<PathBuf>,
    /// Environments of one iteration, split over the actors (default 32, on any machine).
    #[arg(long, conflicts_with_all = ["resume", "envs_per_actor"])]
    pub envs: Option<usize>,
    /// Actor processes (default: the most that share the environments evenly, at most one per
    /// core).
    #[arg(long, conflicts_with = "resume")]
    pub actors: Option<usize>,
    /// Environments per actor, instead of `--envs` (the iteration then has actors × this).
    #[arg(long, conflicts_with = "resume")]
    pub envs_per_actor: Option<usize>,
    /// Seed of the networks, environments and shuffling.
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    pub seed: u64,
    /// `adaptive` (raise the level when the return has converged) or a fixed schedule
    /// `level:steps,...` such as `0:2M,1:2M,2:2M,3:2M,4:4M`.
    #[arg(long, conflicts_with = "resume")]
    pub curriculum: Option<String>,
    /// Actors keep collecting with the newest weights while the learner trains (policy lag ≤ 1)
    /// instead of waiting for each new policy.
    #[arg(long = "async", conflicts_with = "resume")]
    pub r#async: bool,
    /// One actor and one critic per agent instead of one shared by all (for asymmetric
    /// formations; set `formation.optimal_assignment = false` so each agent keeps its vertex).
    #[arg(long, conflicts_with = "resume")]
    pub per_agent_policies: bool,
    /// A checkpoint every this many iterations (and at the end).
    #[arg(long, default_value_t = DEFAULT_CHECKPOINT_EVERY, conflicts_with = "resume")]
    pub checkpoint_every: u64,
    /// Learner threads (the actor's and the critic's updates run side by side on two).
    /// Default: 2 in sync mode, where the actors are idle during the update (1 on a one-core
    /// machine); 1 in async mode, where they are not.
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Actor slots for actor hosts on other machines (`relform actors --connect`), beside the
    /// local actors; the environments are split over both (docs/DISTRIBUTED.md).
    #[arg(long, conflicts_with = "resume", requires = "listen")]
    pub remote_actors: Option<usize>,
    /// Listen for actor hosts on this Zenoh endpoint, `tcp/ADDRESS:PORT` (nothing listens
    /// without it); with --resume, for a run that has remote actor slots.
    #[arg(long, requires = "credentials")]
    pub listen: Option<String>,
    /// The run's credentials (`relform credentials FILE`): only hosts that log in with them are
    /// admitted.
    #[arg(long, requires = "listen")]
    pub credentials: Option<PathBuf>,
}

/// Runs `relform train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let start = match &args.resume {
        Some(from) => TrainStart::Resume {
            from: from.clone(),
            total_env_steps: args.total_env_steps,
        },
        None => TrainStart::Fresh {
            config: Box::new(fresh_config(&args)?),
            run_dir: args.run_dir.clone(),
        },
    };
    train(TrainSession {
        start,
        threads: args.threads,
        show_progress: !args.no_progress,
        listen: args
            .listen
            .clone()
            .zip(args.credentials.clone())
            .map(|(endpoint, credentials)| Listen {
                endpoint,
                credentials,
            }),
    })
}

/// The run configuration of a new run: defaults, then the files, then the flags.
fn fresh_config(args: &TrainArgs) -> anyhow::Result<RunConfig> {
    let mut sim = load_config(args.config.as_deref(), args.level)?;
    let file = match &args.train_config {
        Some(p) => TrainFile::from_file(p)?,
        None => TrainFile::default(),
    };
    let mut table = file.rollout;
    if let Some(envs) = args.envs {
        table.envs = Some(envs);
        table.envs_per_actor = None;
    }
    if let Some(per_actor) = args.envs_per_actor {
        table.envs_per_actor = Some(per_actor);
        table.envs = None;
    }
    if let Some(a) = args.actors {
        table.actors = Some(a);
    }
    if let Some(remote) = args.remote_actors {
        table.remote_actors = Some(remote);
    }
    if args.r#async {
        table.mode = Some(RolloutMode::Async);
    }
    let rollout = table.resolve()?;
    let curriculum = match (&args.curriculum, file.curriculum) {
        (Some(text), _) => CurriculumPlan::parse(text)?,
        (None, Some(plan)) => plan,
        (None, None) => CurriculumPlan::default(),
    };
    curriculum
        .validate(sim.curriculum.densities.len())
        .with_context(|| match &args.train_config {
            Some(p) if args.curriculum.is_none() => p.display().to_string(),
            _ => "--curriculum".to_string(),
        })?;
    if let CurriculumPlan::Fixed(schedule) = &curriculum {
        sim.scenario.level = schedule[0].0;
    }
    let mut mappo = file.mappo;
    mappo.per_agent_policies |= args.per_agent_policies;
    let config = RunConfig {
        seed: args.seed,
        total_env_steps: args.total_env_steps.unwrap_or(DEFAULT_TOTAL_ENV_STEPS),
        checkpoint_every: args.checkpoint_every,
        rollout,
        curriculum,
        mappo,
        sim,
        init_from: args
            .init_from
            .as_ref()
            .map(|p| checkpoint::resolve(p).display().to_string()),
        teachers: Vec::new(),
        distill: None,
    };
    config.validate()?;
    Ok(config)
}
