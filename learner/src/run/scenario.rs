//! The scenario a command names: a TOML file (validated) or the built-in defaults, at an
//! optional curriculum level; and the timing of a GIF of its episodes.

use sim::{SimConfig, World};

/// Loads the configuration of `path` (validated), or the defaults, with an optional level.
pub fn load_config(
    path: Option<&std::path::Path>,
    level: Option<usize>,
) -> anyhow::Result<SimConfig> {
    let config = match path {
        Some(p) => SimConfig::from_file(p)?,
        None => SimConfig::default(),
    };
    Ok(match level {
        Some(level) => config.at_level(level)?,
        None => config,
    })
}

/// Frames of an episode's GIF unless `--render-every` says otherwise.
const MAX_GIF_FRAMES: u32 = 100;

/// (draw every k-th step, milliseconds per frame) of a GIF of `world`'s episodes that plays in
/// real time: every `render_every` steps, or so that an episode has at most 100 frames.
pub fn gif_timing(world: &World, render_every: Option<u32>) -> (u32, u32) {
    let episode_length = world.params().config().scenario.episode_length;
    let every = render_every
        .unwrap_or(episode_length.div_ceil(MAX_GIF_FRAMES))
        .max(1);
    let frame_ms = (world.params().kinematics.dt * every as f32 * 1000.0) as u32;
    (every, frame_ms)
}
