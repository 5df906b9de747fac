//! What `relform sim` runs: episodes under a controller, written as a trace and pictures.

use anyhow::{Context, bail};
use std::sync::Arc;

use actors::RandomController;
use actors::baselines::{FuzzyController, MpcController};
use sim::render::{GifRecorder, save_frame};
use sim::trace::TraceWriter;
use sim::{Controller, World, WorldParams, run_episode};
use std::path::PathBuf;

use crate::run::scenario::{gif_timing, load_config};

/// Episodes of a scenario under a classic controller, as `relform sim` runs them.
#[derive(Debug, Clone)]
pub struct Simulation {
    /// Scenario configuration (TOML); without it the built-in defaults.
    pub config: Option<PathBuf>,
    /// Curriculum level (overrides the configuration's `scenario.level`).
    pub level: Option<usize>,
    /// Who decides the actions: `random`, `mpc` or `fuzzy`.
    pub controller: String,
    pub episodes: u64,
    /// Seed of the first episode; episode k uses seed + k.
    pub seed: u64,
    /// Where to write the JSON-lines trace (docs/TRACE.md).
    pub trace: PathBuf,
    /// Animated GIF of the first episode.
    pub render: Option<PathBuf>,
    /// Draw every k-th step into the GIF (default: at most 100 frames an episode).
    pub render_every: Option<u32>,
    /// A single frame (SVG or PNG by extension) of the first episode's last step.
    pub frame: Option<PathBuf>,
}

/// Runs the episodes; prints each one's statistics as a JSON line.
pub fn simulate(args: &Simulation) -> anyhow::Result<()> {
    let config = load_config(args.config.as_deref(), args.level)?;
    let mut controller: Box<dyn Controller> = match args.controller.as_str() {
        "random" => Box::new(RandomController::new(args.seed)),
        "mpc" => Box::new(MpcController::default()),
        "fuzzy" => Box::new(FuzzyController::with_defaults(config.vehicle.dt)),
        other => bail!(
            "unknown controller `{other}`: `relform sim` knows `random`, `mpc` and `fuzzy` \
             (`relform eval --controller` also runs trained policies)"
        ),
    };
    let level = config.scenario.level;
    let params = Arc::new(WorldParams::new(config)?);
    let mut world = World::new(params, level, args.seed)?;
    for path in [Some(&args.trace), args.render.as_ref(), args.frame.as_ref()]
        .into_iter()
        .flatten()
    {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
    }
    let mut trace = TraceWriter::create(&args.trace)?;
    let (every, frame_ms) = gif_timing(&world, args.render_every);
    let mut gif = args
        .render
        .as_deref()
        .map(|p| GifRecorder::create(p, frame_ms))
        .transpose()?;
    for k in 0..args.episodes {
        world.reset(args.seed + k);
        trace.episode(&world)?;
        let stats = run_episode(&mut world, controller.as_mut(), |w| {
            trace.step(w)?;
            if let Some(gif) = gif.as_mut().filter(|_| k == 0 && w.t() % every == 0) {
                gif.add_frame(w)?;
            }
            Ok(())
        })?;
        if let Some(frame) = args.frame.as_ref().filter(|_| k == 0) {
            save_frame(&world, frame)?;
        }
        println!("{}", serde_json::to_string(&stats)?);
    }
    trace.finish()?;
    Ok(())
}
