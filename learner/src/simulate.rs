//! `relform sim`: episodes under a controller, written as a trace and pictures.

use anyhow::{Context, bail};
use std::sync::Arc;

use actors::RandomController;
use actors::baselines::{FuzzyController, MpcController};
use sim::render::{GifRecorder, save_frame};
use sim::trace::TraceWriter;
use sim::{Controller, SimConfig, World, WorldParams, run_episode};

use crate::cli::SimArgs;

/// Loads the configuration of `path` (validated), or the defaults, with an optional level.
pub(crate) fn load_config(
    path: Option<&std::path::Path>,
    level: Option<usize>,
) -> anyhow::Result<SimConfig> {
    let mut config = match path {
        Some(p) => SimConfig::from_file(p)?,
        None => SimConfig::default(),
    };
    if let Some(level) = level {
        config.scenario.level = level;
        config.validate()?;
    }
    Ok(config)
}

/// Frames of an episode's GIF unless `--render-every` says otherwise.
const MAX_GIF_FRAMES: u32 = 100;

/// (draw every k-th step, milliseconds per frame) of a GIF of `world`'s episodes that plays in
/// real time: every `render_every` steps, or so that an episode has at most 100 frames.
pub(crate) fn gif_timing(world: &World, render_every: Option<u32>) -> (u32, u32) {
    let episode_length = world.params().config().scenario.episode_length;
    let every = render_every
        .unwrap_or(episode_length.div_ceil(MAX_GIF_FRAMES))
        .max(1);
    let frame_ms = (world.params().kinematics.dt * every as f32 * 1000.0) as u32;
    (every, frame_ms)
}

pub(crate) fn run(args: &SimArgs) -> anyhow::Result<()> {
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
