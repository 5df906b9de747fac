//! Argument parsing for `relform` and dispatch to the subcommands.

use clap::{Args, Parser, Subcommand};
use std::ffi::OsString;
use std::path::PathBuf;

use crate::{bench, simulate};

pub use actor_args::{ActorArgs, ActorLaunch};

/// relform: multi-agent formation and obstacle avoidance with MAPPO, on one workstation.
#[derive(Parser, Debug)]
#[command(name = "relform", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run episodes under a controller; write a JSON-lines trace and pictures.
    Sim(SimArgs),
    /// Measure throughput; prints one JSON object per line.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// One actor process (started by the learner, not by hand).
    #[command(hide = true)]
    Actor(ActorArgs),
}

/// Options of `relform sim`.
#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Scenario configuration (TOML); without it the built-in defaults (4 agents, square of
    /// side 4 m, MPE kinematics).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Curriculum level 0–4 (overrides the configuration's `scenario.level`).
    #[arg(long)]
    pub level: Option<usize>,
    /// Who decides the actions.
    #[arg(long, default_value = "random")]
    pub controller: String,
    /// Number of episodes.
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to write the JSON-lines trace (docs/TRACE.md).
    #[arg(long, default_value = "runs/sim/trace.jsonl")]
    pub trace: PathBuf,
    /// Animated GIF of the first episode.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Draw every k-th step into the GIF (default: so that an episode has at most 100 frames);
    /// it plays in real time either way.
    #[arg(long)]
    pub render_every: Option<u32>,
    /// A single frame (SVG or PNG by extension) of the first episode's last step.
    #[arg(long)]
    pub frame: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Vectorized simulator steps per second.
    Sim(bench::SimBenchArgs),
    /// Rollout-chunk throughput, iceoryx2 zero-copy against a Unix socket, and an actor's share
    /// of time in transport.
    Transport(bench::TransportBenchArgs),
    /// A producer process of `bench transport` (started by it, not by hand).
    #[command(hide = true)]
    TransportProducer(bench::ProducerArgs),
}

/// Parses `args` and runs the subcommand.
pub fn run<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    init_logging();
    let cli = Cli::parse_from(args);
    match cli.command {
        Command::Sim(args) => simulate::run(&args),
        Command::Bench(BenchCommand::Sim(args)) => bench::sim(&args),
        Command::Bench(BenchCommand::Transport(args)) => bench::transport(&args),
        Command::Bench(BenchCommand::TransportProducer(args)) => bench::producer(&args),
        Command::Actor(args) => Ok(actors::actor::run(&args.settings()?)?),
    }
}

/// Logs to stderr, filtered by `RELFORM_LOG` (e.g. `RELFORM_LOG=debug`; default: info).
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("RELFORM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

mod actor_args {
    //! The arguments of `relform actor`, and their inverse: the learner turns an [`ActorLaunch`]
    //! into the command line of each actor it spawns, and the actor parses it back.

    use clap::Args;
    use std::ffi::OsString;
    use std::time::Duration;

    use actors::actor::{ActorSettings, actor_seed};
    use actors::rollout::CollectorSettings;
    use sim::SimConfig;

    /// What every actor of a run shares.
    #[derive(Args, Debug, Clone, PartialEq)]
    pub struct ActorLaunch {
        /// The run's id (scopes every shared-memory service).
        #[arg(long)]
        pub run_id: u64,
        /// The scenario as TOML text.
        #[arg(long)]
        pub config_toml: String,
        /// Environments per actor.
        #[arg(long)]
        pub envs: usize,
        /// Decision steps per chunk.
        #[arg(long)]
        pub steps: usize,
        /// Episode records per chunk.
        #[arg(long)]
        pub max_episodes: usize,
        /// The run's seed; each actor derives its own from it and its id.
        #[arg(long)]
        pub seed: u64,
        /// Threads stepping an actor's environments.
        #[arg(long, default_value_t = 1)]
        pub sim_threads: usize,
        /// Seed of the initial network.
        #[arg(long)]
        pub policy_seed: u64,
        /// Sync mode: chunks per policy version before waiting for the next one.
        #[arg(long)]
        pub chunks_per_version: Option<u64>,
        /// Seconds a blocked send may wait before the actor gives up.
        #[arg(long, default_value_t = 600.0)]
        pub backpressure_timeout_s: f64,
    }

    /// Options of `relform actor`.
    #[derive(Args, Debug, Clone, PartialEq)]
    pub struct ActorArgs {
        #[command(flatten)]
        pub launch: ActorLaunch,
        /// This actor's index.
        #[arg(long)]
        pub actor_id: u32,
    }

    impl ActorLaunch {
        /// The command line (after the program name) that parses back into `self`, without the
        /// actor id the transport appends.
        pub fn to_args(&self) -> Vec<OsString> {
            let mut args: Vec<String> = vec![
                "actor".into(),
                "--run-id".into(),
                self.run_id.to_string(),
                "--config-toml".into(),
                self.config_toml.clone(),
                "--envs".into(),
                self.envs.to_string(),
                "--steps".into(),
                self.steps.to_string(),
                "--max-episodes".into(),
                self.max_episodes.to_string(),
                "--seed".into(),
                self.seed.to_string(),
                "--sim-threads".into(),
                self.sim_threads.to_string(),
                "--policy-seed".into(),
                self.policy_seed.to_string(),
                "--backpressure-timeout-s".into(),
                self.backpressure_timeout_s.to_string(),
            ];
            if let Some(k) = self.chunks_per_version {
                args.extend(["--chunks-per-version".into(), k.to_string()]);
            }
            args.into_iter().map(OsString::from).collect()
        }

        /// The collector of actor `actor_id`.
        pub fn collector(&self, actor_id: u32) -> anyhow::Result<CollectorSettings> {
            Ok(CollectorSettings {
                config: SimConfig::from_toml_str(&self.config_toml, "--config-toml")?,
                envs: self.envs,
                steps: self.steps,
                max_episodes: self.max_episodes,
                seed: actor_seed(self.seed, actor_id),
                sim_threads: self.sim_threads,
            })
        }
    }

    impl ActorArgs {
        pub fn settings(&self) -> anyhow::Result<ActorSettings> {
            let l = &self.launch;
            Ok(ActorSettings {
                run_id: l.run_id,
                actor_id: self.actor_id,
                collector: l.collector(self.actor_id)?,
                policy_seed: l.policy_seed,
                chunks_per_version: l.chunks_per_version,
                backpressure_timeout: Duration::from_secs_f64(l.backpressure_timeout_s),
            })
        }
    }
}
