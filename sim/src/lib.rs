//! relform's world: the paper's vehicles, lidar, formation geometry, rewards and observations
//! (Yan et al., "Relative Distributed Formation and Obstacle Avoidance with Multi-agent
//! Reinforcement Learning", §II–IV), deterministic from a seed, stepped E environments at a time.
//!
//! - [`config`]: the TOML configuration and its validation;
//! - [`kinematics`]: one vehicle model, Ackermann (L > 0) or unicycle (L = 0);
//! - [`formation`]: the formation error E(p, q) of eq. 2 and G(q);
//! - [`lidar`]: ray casts and the obstacle broad phase;
//! - [`observation`]: the relative observation layout of §II-B and its writer;
//! - [`reward`]: the rewards of eq. 3–4 and their variants;
//! - [`world`]: one environment, stepped;
//! - [`vec_env`]: E environments in parallel, writing into caller-provided buffers;
//! - [`controller`], [`trace`], [`render`]: driving, recording and drawing episodes.

pub mod config;
pub mod controller;
mod error;
pub mod formation;
pub mod kinematics;
mod leader;
pub mod lidar;
pub mod observation;
pub mod render;
pub mod reward;
mod stats;
pub mod trace;
pub mod vec_env;
pub mod world;

pub use config::SimConfig;
pub use controller::{Controller, run_episode};
pub use error::{Error, Result};
pub use observation::{ObsLayout, Presence};
pub use stats::EpisodeStats;
pub use vec_env::{Done, StepBuffers, VecEnv};
pub use world::{World, WorldParams};
