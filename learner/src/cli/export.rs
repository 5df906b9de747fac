//! `relform export`: a run's policy without its optimizer state.

use clap::Args;
use std::path::PathBuf;

use crate::run::checkpoint::export;

/// Options of `relform export`.
#[derive(Args, Debug, Clone)]
pub struct ExportArgs {
    /// A run directory or a checkpoint file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The policy file to write.
    #[arg(long)]
    pub output: PathBuf,
}

/// Runs `relform export`.
pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    export(&args.checkpoint, &args.output)
}
