//! `relform eval` and `relform render`: a trained policy (a run's checkpoint or a shipped model)
//! driving seeded episodes, in-process.
//!
//! The actor network alone decides, from each agent's relative observation (the critic is a
//! training device). Actions are sampled from the policy, seeded, as in training; `--greedy`
//! takes the most probable instead (the MAPPO reference's evaluation). Sampling is the default
//! because a policy over a handful of discrete (speed, turn) actions steers finely by mixing
//! them: run d of docs/RESULTS.md held E/G 0.24 sampled and 1.36 greedy over the same 40
//! episodes, its greedy agents drifting apart on the one action each prefers.
//!
//! Episode k of a run with seed S is `World::reset(S + k)`, the same episode `relform sim --seed
//! S` shows under another controller.

use anyhow::Context;
use candle_core::Tensor;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use std::sync::Arc;

use actors::policy::{ActorCritic, log_softmax, sample_actions, zero_state};
use sim::controller::ObservationBuffers;
use sim::render::{GifRecorder, save_frame};
use sim::world::StepOutcome;
use sim::{EpisodeStats, World, WorldParams};

use crate::checkpoint::Checkpoint;
use crate::cli::{EvalArgs, RenderArgs};
use crate::simulate::{gif_timing, load_config};

/// A policy stepping one world.
pub struct PolicyDriver {
    net: ActorCritic,
    state: Tensor,
    starts: bool,
    /// `Some`: sample actions with this generator; `None`: take the most probable.
    sampling: Option<Pcg64Mcg>,
}

impl PolicyDriver {
    pub fn new(net: ActorCritic, sample_seed: Option<u64>) -> anyhow::Result<Self> {
        Ok(PolicyDriver {
            state: zero_state(1, &net.device)?,
            net,
            starts: true,
            sampling: sample_seed.map(Pcg64Mcg::seed_from_u64),
        })
    }

    /// Runs one episode of `world` (reset by the caller), calling `after_step` after the first
    /// observation and after every step.
    pub fn episode(
        &mut self,
        world: &mut World,
        mut after_step: impl FnMut(&World) -> anyhow::Result<()>,
    ) -> anyhow::Result<EpisodeStats> {
        let mut buffers = ObservationBuffers::for_world(world);
        let slots = world.params().layout.slots();
        let actions_n = self.net.shape.actions;
        self.state = zero_state(slots, &self.net.device)?;
        self.starts = true;
        let mut actions = vec![0u32; slots];
        let mut log_probs = vec![0f32; slots];
        buffers.observe(world);
        after_step(world)?;
        loop {
            let mask = self.net.masks(&vec![self.starts; slots])?;
            let obs = self.net.batch(&buffers.obs, slots)?;
            let (logits, h) = self.net.actor_sequence(&obs, &self.state, &mask, 1)?;
            self.state = h.detach();
            self.starts = false;
            let lp = log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?;
            match &mut self.sampling {
                Some(rng) => sample_actions(&lp, actions_n, rng, &mut actions, &mut log_probs),
                None => {
                    for (row, a) in lp.chunks_exact(actions_n).zip(&mut actions) {
                        *a = argmax(row) as u32;
                    }
                }
            }
            let outcome = world.step(&actions[..world.agents()], 0)?;
            buffers.observe(world);
            after_step(world)?;
            if outcome != StepOutcome::Running {
                return Ok(world.episode_stats());
            }
        }
    }
}

fn argmax(xs: &[f32]) -> usize {
    xs.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (k, &x)| {
            if x > best.1 { (k, x) } else { best }
        })
        .0
}

/// What `relform eval --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub checkpoint: String,
    pub level: usize,
    pub seed: u64,
    pub episodes: usize,
    /// E/G averaged over the second half of each episode, then over episodes.
    pub mean_formation_error_normalized: f64,
    /// E/G after each episode's last step, averaged.
    pub final_formation_error_normalized: f64,
    pub collision_free_rate: f64,
    pub arrival_rate: f64,
    pub mean_progress_mps: f64,
    pub mean_return: f64,
    pub mean_collisions: f64,
    pub mean_length: f64,
}

impl EvalSummary {
    fn of(checkpoint: String, level: usize, seed: u64, all: &[EpisodeStats]) -> Self {
        let n = all.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeStats) -> f64| all.iter().map(f).sum::<f64>() / n;
        EvalSummary {
            checkpoint,
            level,
            seed,
            episodes: all.len(),
            mean_formation_error_normalized: mean(&|s| s.second_half_formation_error_normalized),
            final_formation_error_normalized: mean(&|s| s.final_formation_error_normalized),
            collision_free_rate: mean(&|s| (s.collisions == 0) as u8 as f64),
            arrival_rate: mean(&|s| s.arrived as u8 as f64),
            mean_progress_mps: mean(&|s| s.mean_progress_mps),
            mean_return: mean(&|s| s.return_total),
            mean_collisions: mean(&|s| s.collisions as f64),
            mean_length: mean(&|s| s.length as f64),
        }
    }
}

/// The checkpoint's network and the world it runs in: the checkpoint's scenario unless
/// `--config` gives another, at `--level` if given. The network keeps what it was trained with
/// (its input scales come from the training scenario); another scenario must give observations
/// of the same shape.
fn setup(
    checkpoint: &std::path::Path,
    config: Option<&std::path::Path>,
    level: Option<usize>,
) -> anyhow::Result<(Checkpoint, ActorCritic, sim::SimConfig)> {
    let ckpt = Checkpoint::load(checkpoint)?;
    let mut sim = match config {
        Some(_) => load_config(config, None)?,
        None => ckpt.config.sim.clone(),
    };
    if let Some(l) = level {
        sim.scenario.level = l;
        sim.validate()?;
    }
    // The scenario's own network shape first, so a mismatch names the tensor that differs.
    crate::checkpoint::network_for(&sim, ckpt.config.mappo.per_agent_policies, 0)
        .and_then(|fresh| ckpt.load_params(&fresh.params))
        .context("the scenario's observations do not fit the checkpoint's network")?;
    let net = ckpt.network()?;
    Ok((ckpt, net, sim))
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let (ckpt, net, sim) = setup(&args.checkpoint, args.config.as_deref(), args.level)?;
    let level = sim.scenario.level;
    let mut world = World::new(Arc::new(WorldParams::new(sim)?), level, args.seed)?;
    let mut driver = PolicyDriver::new(net, (!args.greedy).then_some(args.seed))?;
    let mut all = Vec::with_capacity(args.episodes);
    for k in 0..args.episodes as u64 {
        world.reset(args.seed + k);
        all.push(driver.episode(&mut world, |_| Ok(()))?);
    }
    let summary = EvalSummary::of(ckpt.path.display().to_string(), level, args.seed, &all);
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_table(&summary);
    }
    Ok(())
}

fn print_table(s: &EvalSummary) {
    println!(
        "{} — level {}, {} episodes from seed {}",
        s.checkpoint, s.level, s.episodes, s.seed
    );
    let rows = [
        (
            "E/G, second half (mean)",
            format!("{:.4}", s.mean_formation_error_normalized),
        ),
        (
            "E/G, final",
            format!("{:.4}", s.final_formation_error_normalized),
        ),
        (
            "collision-free episodes",
            format!("{:.1} %", 100.0 * s.collision_free_rate),
        ),
        ("arrivals", format!("{:.1} %", 100.0 * s.arrival_rate)),
        (
            "progress toward the goal",
            format!("{:.3} m/s", s.mean_progress_mps),
        ),
        ("return", format!("{:.2}", s.mean_return)),
        (
            "collisions per episode",
            format!("{:.2}", s.mean_collisions),
        ),
        ("episode length (steps)", format!("{:.1}", s.mean_length)),
    ];
    for (name, value) in rows {
        println!("  {name:<26} {value:>12}");
    }
}

pub fn render(args: &RenderArgs) -> anyhow::Result<()> {
    let (_, net, sim) = setup(&args.checkpoint, args.config.as_deref(), args.level)?;
    let level = sim.scenario.level;
    let mut world = World::new(Arc::new(WorldParams::new(sim)?), level, args.seed)?;
    world.reset(args.seed);
    let (every, frame_ms) = gif_timing(&world, args.render_every);
    if let Some(dir) = args.output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut gif = GifRecorder::create(&args.output, frame_ms)?;
    let stats =
        PolicyDriver::new(net, (!args.greedy).then_some(args.seed))?.episode(&mut world, |w| {
            if w.t() % every == 0 {
                gif.add_frame(w)?;
            }
            Ok(())
        })?;
    if let Some(frame) = &args.frame {
        save_frame(&world, frame)?;
    }
    println!("{}", serde_json::to_string(&stats)?);
    eprintln!("wrote {}", args.output.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use actors::rollout::{Collector, CollectorSettings};
    use shm_schema::rollout_chunk::{ChunkLayout, carve};

    /// The driver sees what an actor sees: over one environment's first steps, the sampled
    /// driver and the collector compute the same log-probabilities for the same world.
    #[test]
    fn the_driver_computes_the_collectors_policy() {
        let config = sim::SimConfig::default();
        let settings = CollectorSettings {
            config: config.clone(),
            envs: 1,
            steps: 30,
            max_episodes: 2,
            seed: 5,
            sim_threads: 1,
            per_agent_policies: false,
        };
        let mut collector = Collector::new(&settings, 3).unwrap();
        let dims = collector.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let mut chunk = carve(&mut all[skip..skip + bytes], &dims).unwrap();
        collector.fill(&mut chunk).unwrap();

        // The same network and the same episode, replayed with the collector's actions.
        let params = Arc::new(WorldParams::new(config).unwrap());
        let net = ActorCritic::for_scenario(&params, false, 3).unwrap();
        let mut world = World::new(params, 0, 0).unwrap();
        world.reset(sim::vec_env::episode_seed(5, 0, 0));
        let slots = dims.slots as usize;
        let mut buffers = ObservationBuffers::for_world(&world);
        buffers.observe(&mut world);
        let mut state = zero_state(slots, &net.device).unwrap();
        for t in 0..dims.steps as usize {
            let obs_chunk = &chunk.obs[t * slots * dims.obs_width as usize..]
                [..slots * dims.obs_width as usize];
            assert_eq!(obs_chunk, &buffers.obs[..], "observation at step {t}");
            let mask = net.masks(&vec![t == 0; slots]).unwrap();
            let (logits, h) = net
                .actor_sequence(&net.batch(&buffers.obs, slots).unwrap(), &state, &mask, 1)
                .unwrap();
            state = h.detach();
            let lp = log_softmax(&logits)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let actions = &chunk.actions[t * slots..(t + 1) * slots];
            for (i, &a) in actions.iter().enumerate() {
                let expected = chunk.log_probs[t * slots + i];
                let got = lp[i * dims.actions as usize + a as usize];
                assert!(
                    (expected - got).abs() < 1e-5,
                    "step {t} agent {i}: {got} vs {expected}"
                );
            }
            world.step(&actions[..world.agents()], 0).unwrap();
            buffers.observe(&mut world);
        }
    }
}
