//! `relform render`: one episode under a trained policy or a baseline, as a GIF.

use clap::Args;
use std::path::PathBuf;

use crate::run::evaluate::{ControllerSpec, DEFAULT_MODEL, Experiment, Rendering, render};

/// Options of `relform render`.
#[derive(Args, Debug, Clone)]
pub struct RenderArgs {
    /// The formation policy to drive when no `--controller` is given: a run directory or a
    /// checkpoint file.
    #[arg(long, default_value = DEFAULT_MODEL, conflicts_with = "controller")]
    pub checkpoint: PathBuf,
    /// Who drives: `policy:RUN_DIR`, `mpc`, `fuzzy` or `leader-follower:RUN_DIR`.
    #[arg(long)]
    pub controller: Option<ControllerSpec>,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `adaptation`: an episode of the formation-adaptation experiment (as `relform eval`).
    #[arg(long, value_enum, default_value_t = Experiment::Standard)]
    pub scenario: Experiment,
    #[arg(long)]
    pub level: Option<usize>,
    /// The episode's seed.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    #[command(flatten)]
    pub acting: super::ActArg,
    /// The GIF to write.
    #[arg(long, default_value = "runs/render/episode.gif")]
    pub output: PathBuf,
    /// Also a single frame (SVG or PNG by extension) of the episode's last step.
    #[arg(long)]
    pub frame: Option<PathBuf>,
    /// Draw every k-th step (default: at most 100 frames); it plays in real time either way.
    #[arg(long)]
    pub render_every: Option<u32>,
}

/// Runs `relform render`.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    render(&Rendering {
        controller: args
            .controller
            .unwrap_or(ControllerSpec::Policy(args.checkpoint)),
        config: args.config,
        experiment: args.scenario,
        level: args.level,
        seed: args.seed,
        act: args.acting.act,
        output: args.output,
        frame: args.frame,
        render_every: args.render_every,
    })
}
