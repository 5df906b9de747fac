//! `relform bench ...`: throughput measurements, one JSON object per line.

use clap::Subcommand;

pub mod sim;
pub mod train;
pub mod transport;

use crate::cli::bench::sim::SimBenchArgs;
use crate::cli::bench::train::TrainBenchArgs;
use crate::cli::bench::transport::{ProducerArgs, TransportBenchArgs};
use crate::run::bench;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Vectorized simulator steps per second.
    Sim(SimBenchArgs),
    /// Rollout-chunk throughput, iceoryx2 zero-copy against a Unix socket, and an actor's share
    /// of time in transport.
    Transport(TransportBenchArgs),
    /// End-to-end training env-steps/s and the learner's agent-samples/s, from real
    /// `relform train` runs at the paper's update settings.
    Train(TrainBenchArgs),
    /// A producer process of `bench transport` (started by it, not by hand).
    #[command(hide = true)]
    TransportProducer(ProducerArgs),
}

/// Runs the measurement.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Sim(args) => bench::sim::sim(&args.settings()),
        BenchCommand::Transport(args) => bench::transport::transport(&args.settings()),
        BenchCommand::Train(args) => bench::train::train(&args.settings()),
        BenchCommand::TransportProducer(args) => bench::transport::producer(&args.settings()),
    }
}
