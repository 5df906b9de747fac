//! `relform sim`: episodes under a classic controller, as a trace and pictures.

use clap::Args;
use std::path::PathBuf;

use crate::run::simulate::{Simulation, simulate};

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
    /// Who decides the actions: `random`, `mpc` or `fuzzy`.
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

/// Runs `relform sim`.
pub fn run(args: SimArgs) -> anyhow::Result<()> {
    simulate(&Simulation {
        config: args.config,
        level: args.level,
        controller: args.controller,
        episodes: args.episodes,
        seed: args.seed,
        trace: args.trace,
        render: args.render,
        render_every: args.render_every,
        frame: args.frame,
    })
}
