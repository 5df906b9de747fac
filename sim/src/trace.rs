//! Episode traces: JSON lines that describe an episode completely enough to check it after the
//! fact (documented key by key in `docs/TRACE.md`).
//!
//! Per episode, one `{"type":"episode"}` line (the scenario: kinematics, bodies, margins, lidar,
//! reward weights, ideal formation, obstacles, destination), then one `{"type":"step"}` line per
//! decision step, starting with t = 0 (the initial state, no action or reward yet).

use serde::Serialize;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::reward::RewardParts;
use crate::world::World;

#[derive(Serialize)]
struct EpisodeLine<'a> {
    r#type: &'static str,
    seed: u64,
    level: usize,
    obstacle_density: f32,
    obstacle_region: [f32; 4],
    agents: usize,
    max_agents: usize,
    kinematics: KinematicsLine,
    agent_body: [f32; 2],
    margins: &'a crate::config::CollisionMargins,
    lidar: LidarLine,
    alpha: f32,
    beta: f32,
    navigation: crate::config::NavigationTarget,
    ideal: Vec<[f64; 2]>,
    obstacles: Vec<[f32; 3]>,
    destination: [f32; 2],
    episode_length: u32,
}

#[derive(Serialize)]
struct KinematicsLine {
    wheelbase: f32,
    v_max: f32,
    steer_max: f32,
    dt: f32,
    substeps: u32,
}

#[derive(Serialize)]
struct LidarLine {
    rays: usize,
    range: f32,
}

#[derive(Serialize)]
struct StepLine {
    r#type: &'static str,
    t: u32,
    formation_error: f64,
    formation_error_normalized: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    ideal: Option<Vec<[f64; 2]>>,
    agents: Vec<AgentLine>,
}

#[derive(Serialize)]
struct AgentLine {
    id: usize,
    x: f32,
    y: f32,
    theta: f32,
    v: f32,
    steer: f32,
    active: bool,
    frozen: bool,
    action: Option<u32>,
    reward: Option<RewardParts>,
    lidar_min: Option<[f32; 2]>,
    collisions: u32,
}

/// Writes traces to a JSON-lines file.
pub struct TraceWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl TraceWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        Ok(TraceWriter {
            out: BufWriter::new(file),
            path: path.to_path_buf(),
        })
    }

    /// The `{"type":"episode"}` line of the world's current episode.
    pub fn episode(&mut self, world: &World) -> Result<()> {
        let p = world.params();
        let cfg = p.config();
        let k = &p.kinematics;
        let line = EpisodeLine {
            r#type: "episode",
            seed: world.seed(),
            level: world.level(),
            obstacle_density: cfg.density(world.level())?,
            obstacle_region: world.obstacle_region(),
            agents: cfg.agents,
            max_agents: cfg.slots(),
            kinematics: KinematicsLine {
                wheelbase: k.wheelbase,
                v_max: k.v_max,
                steer_max: k.steer_max,
                dt: k.dt,
                substeps: k.substeps,
            },
            agent_body: cfg.vehicle.body,
            margins: &cfg.reward.margins,
            lidar: LidarLine {
                rays: cfg.lidar.rays,
                range: cfg.lidar.range,
            },
            alpha: cfg.reward.alpha,
            beta: cfg.reward.beta,
            navigation: cfg.reward.navigation,
            ideal: ideal_points(world),
            obstacles: world
                .obstacles()
                .iter()
                .map(|c| [c.centre[0], c.centre[1], c.radius])
                .collect(),
            destination: world.destination(),
            episode_length: cfg.scenario.episode_length,
        };
        self.write(&line)
    }

    /// The `{"type":"step"}` line of the world's current state.
    pub fn step(&mut self, world: &World) -> Result<()> {
        let t = world.t();
        let started = t > 0;
        let agents = (0..world.agents())
            .map(|i| {
                let s = world.vehicle(i);
                let c = world.centre(i);
                AgentLine {
                    id: i,
                    x: c[0],
                    y: c[1],
                    theta: s.theta,
                    v: s.v,
                    steer: s.steer,
                    active: world.is_active(i),
                    frozen: world.is_frozen(i),
                    action: started.then(|| world.last_action(i)),
                    reward: started.then(|| world.reward(i)),
                    lidar_min: world.lidar_nearest(i).map(|h| [h.distance, h.bearing]),
                    collisions: world.collisions(i),
                }
            })
            .collect();
        let line = StepLine {
            r#type: "step",
            t,
            formation_error: world.formation_error(),
            formation_error_normalized: world.normalized_formation_error(),
            ideal: world.ideal_changed().then(|| ideal_points(world)),
            agents,
        };
        self.write(&line)
    }

    /// Flushes the file.
    pub fn finish(mut self) -> Result<()> {
        self.out.flush().map_err(|e| Error::io(&self.path, e))
    }

    fn write(&mut self, line: &impl Serialize) -> Result<()> {
        serde_json::to_writer(&mut self.out, line)
            .map_err(|e| Error::io(&self.path, std::io::Error::other(e)))?;
        self.out
            .write_all(b"\n")
            .map_err(|e| Error::io(&self.path, e))
    }
}

fn ideal_points(world: &World) -> Vec<[f64; 2]> {
    world
        .ideal()
        .map(|q| q.points().to_vec())
        .unwrap_or_default()
}
