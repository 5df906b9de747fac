//! `relform drive`: one vehicle's policy, observation messages in, commands out.

use clap::Args;
use std::path::PathBuf;

use crate::run::drive::{Drive, drive};

/// Options of `relform drive`.
#[derive(Args, Debug, Clone)]
pub struct DriveArgs {
    /// A run directory or a checkpoint file of a formation policy.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// This vehicle's agent slot (0-based), the index the policy was trained with.
    #[arg(long)]
    pub agent: usize,
    /// Seconds between decisions, on the messages' `time` (default: the training scenario's
    /// decision period).
    #[arg(long)]
    pub period_s: Option<f64>,
    /// Seed of the action sampling; the same as `relform eval --seed` gives the same draws.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    #[command(flatten)]
    pub acting: super::ActArg,
    /// Read datagrams on this UDP address (e.g. 127.0.0.1:7400) and answer each sender,
    /// instead of stdin and stdout.
    #[arg(long)]
    pub udp: Option<String>,
}

/// Runs `relform drive`.
pub fn run(args: DriveArgs) -> anyhow::Result<()> {
    drive(&Drive {
        checkpoint: args.checkpoint,
        agent: args.agent,
        period_s: args.period_s,
        acting: args.acting.act.with_seed(args.seed),
        udp: args.udp,
    })
}
