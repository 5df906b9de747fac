//! `relform bench sim`: its flags.

use clap::Args;

use crate::run::bench::sim::SimBench;

/// Options of `relform bench sim`.
#[derive(Args, Debug, Clone)]
pub struct SimBenchArgs {
    /// Scenario configuration (TOML); default: the built-in MPE defaults.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Agents per env (overrides the configuration).
    #[arg(long, default_value_t = 4)]
    pub agents: usize,
    /// Lidar rays (0: no lidar).
    #[arg(long, default_value_t = 60)]
    pub rays: usize,
    /// Curriculum level (obstacle density).
    #[arg(long, default_value_t = 3)]
    pub level: usize,
    /// Comma-separated numbers of envs.
    #[arg(long, value_delimiter = ',', default_value = "1,64,1024,4096")]
    pub envs: Vec<usize>,
    /// Comma-separated thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Seconds of timed stepping per measurement (after a warm-up of a quarter of it), split
    /// into `WINDOWS` windows whose median is reported.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
}

impl SimBenchArgs {
    /// The measurement these flags ask for.
    pub fn settings(&self) -> SimBench {
        SimBench {
            config: self.config.clone(),
            agents: self.agents,
            rays: self.rays,
            level: self.level,
            envs: self.envs.clone(),
            threads: self.threads.clone(),
            seconds: self.seconds,
        }
    }
}
