//! `relform bench train`: its flags.

use clap::Args;
use std::path::PathBuf;

use crate::run::bench::train::TrainBench;

/// Options of `relform bench train`.
#[derive(Args, Debug, Clone)]
pub struct TrainBenchArgs {
    /// Comma-separated numbers of actor processes.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub actors: Vec<usize>,
    /// Comma-separated learner thread counts (candle's pool).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Environments per actor (default: the training default).
    #[arg(long)]
    pub envs_per_actor: Option<usize>,
    /// Iterations per configuration; the first is not counted.
    #[arg(long, default_value_t = 6)]
    pub iterations: u64,
    /// Scenario configuration (TOML); default: the built-in MPE defaults (4 agents, square).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Actors collect with the previous policy while the learner trains (policy lag ≤ 1).
    #[arg(long = "async")]
    pub r#async: bool,
}

impl TrainBenchArgs {
    /// The measurement these flags ask for.
    pub fn settings(&self) -> TrainBench {
        TrainBench {
            actors: self.actors.clone(),
            threads: self.threads.clone(),
            envs_per_actor: self.envs_per_actor,
            iterations: self.iterations,
            config: self.config.clone(),
            r#async: self.r#async,
        }
    }
}
