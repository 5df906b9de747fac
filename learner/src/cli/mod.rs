//! The `relform` command line: one file per command, each an argument struct that resolves its
//! flags into the library's configuration types and calls [`crate::run`]; here, the dispatch.

use clap::{Parser, Subcommand};
use std::ffi::OsString;

pub mod actor;
#[cfg(feature = "remote")]
pub mod actors;
pub mod bench;
#[cfg(feature = "remote")]
pub mod credentials;
pub mod distill;
pub mod drive;
pub mod eval;
pub mod export;
pub mod plot;
pub mod render;
pub mod sim;
pub mod train;

use crate::run::evaluate::ActMode;
#[cfg(feature = "remote")]
use crate::run::remote::RefusalLog;
use crate::run::transport::remove_idle_iceoryx2_files;

/// `--act`, shared by `eval`, `render` and `drive`.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct ActArg {
    /// How a policy acts on its distribution over the actions: `sample` (seeded, as in
    /// training), `greedy` (the most probable) or `dither` (the distribution's mean command
    /// through the baselines' error diffusion).
    #[arg(long, value_enum, default_value_t = ActMode::Sample)]
    pub act: ActMode,
}

/// relform: multi-agent formation and obstacle avoidance with MAPPO, on one workstation.
#[derive(Parser, Debug)]
#[command(name = "relform", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train a formation policy with MAPPO (defaults: 4 agents in a square, MPE kinematics,
    /// adaptive curriculum from level 0).
    Train(train::TrainArgs),
    /// Distill one student policy for several team sizes from teachers trained for each
    /// (formation adaptation after disconnections, paper §III-B).
    Distill(distill::DistillArgs),
    /// Run seeded episodes under a trained policy or a baseline and print their metrics.
    Eval(eval::EvalArgs),
    /// Write a GIF of one episode driven by a trained policy or a baseline.
    Render(render::RenderArgs),
    /// Draw a run's training curves as PNG files.
    Plot(plot::PlotArgs),
    /// Write a run's policy without its optimizer state (for models/).
    Export(export::ExportArgs),
    /// Run episodes under a controller; write a JSON-lines trace and pictures.
    Sim(sim::SimArgs),
    /// Run one vehicle's policy: observation messages in (stdin or UDP), commands out
    /// (docs/DEPLOY.md).
    Drive(drive::DriveArgs),
    /// Measure throughput; prints one JSON object per line.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run actors on this machine for a learner on another (`relform train --listen`): K actor
    /// processes and one bridge to the learner over Zenoh (docs/DISTRIBUTED.md).
    #[cfg(feature = "remote")]
    Actors(actors::ActorsArgs),
    /// Create a run's credentials for remote actor hosts: one file, given to the learner and
    /// copied to each host.
    #[cfg(feature = "remote")]
    Credentials(credentials::CredentialsArgs),
    /// One actor process (started by the learner, not by hand).
    #[command(hide = true)]
    Actor(actor::ActorArgs),
}

/// Parses `args` and runs the subcommand.
pub fn run<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    init_logging();
    // Before any iceoryx2 call (the start-up clean-up reads its configuration): it would warn
    // on every command that it runs on its built-in defaults, which relform intends.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse_from(args);
    let result = match cli.command {
        Command::Train(args) => train::run(args),
        Command::Distill(args) => distill::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Render(args) => render::run(args),
        Command::Plot(args) => plot::run(args),
        Command::Export(args) => export::run(args),
        Command::Sim(args) => sim::run(args),
        Command::Drive(args) => drive::run(args),
        Command::Bench(command) => bench::run(command),
        #[cfg(feature = "remote")]
        Command::Actors(args) => actors::run(args),
        #[cfg(feature = "remote")]
        Command::Credentials(args) => credentials::run(args),
        Command::Actor(args) => actor::run(args),
    };
    // The last iceoryx2 process of a run leaves /dev/shm as it found it.
    remove_idle_iceoryx2_files();
    result
}

/// Logs to stderr, filtered by `RELFORM_LOG` (e.g. `RELFORM_LOG=debug`; default: info, and
/// only warnings of Zenoh's own), with the peers Zenoh refused as relform's warnings.
fn init_logging() {
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::try_from_env("RELFORM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    let registry = tracing_subscriber::registry().with(
        tracing_subscriber::fmt::layer()
            .with_writer(std::io::stderr)
            .with_filter(filter),
    );
    #[cfg(feature = "remote")]
    let registry = registry.with(RefusalLog.with_filter(RefusalLog::filter()));
    let _ = registry.try_init();
}
