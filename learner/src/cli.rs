//! Argument parsing for `relform` and dispatch to the subcommands.

use clap::{Args, Parser, Subcommand};
use std::ffi::OsString;
use std::path::PathBuf;

use crate::{bench, simulate};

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
}

/// Parses `args` and runs the subcommand.
pub fn run<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = Cli::parse_from(args);
    match cli.command {
        Command::Sim(args) => simulate::run(&args),
        Command::Bench(BenchCommand::Sim(args)) => bench::sim(&args),
    }
}
