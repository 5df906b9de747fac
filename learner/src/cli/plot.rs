//! `relform plot`: a run's training curves as PNG files.

use clap::Args;
use std::path::PathBuf;

use crate::run::plot::plot_run;

/// Options of `relform plot`.
#[derive(Args, Debug, Clone)]
pub struct PlotArgs {
    /// The run directory (its metrics.jsonl).
    pub run_dir: PathBuf,
    /// Where to write the PNGs (default: RUN_DIR/plots).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `relform plot`: prints the path of every PNG it wrote.
pub fn run(args: PlotArgs) -> anyhow::Result<()> {
    let out = args.out.unwrap_or_else(|| args.run_dir.join("plots"));
    for path in plot_run(&args.run_dir.join("metrics.jsonl"), &out)? {
        println!("{}", path.display());
    }
    Ok(())
}
