//! `relform bench sim`: vectorized simulator steps per second.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sim::{StepBuffers, VecEnv, WorldParams};

use crate::run::bench::{WINDOWS, check_seconds};
use crate::run::scenario::load_config;

/// What is measured by `relform bench sim`.
#[derive(Debug, Clone)]
pub struct SimBench {
    /// Scenario configuration (TOML); default: the built-in MPE defaults.
    pub config: Option<std::path::PathBuf>,
    /// Agents per env (overrides the configuration).
    pub agents: usize,
    /// Lidar rays (0: no lidar).
    pub rays: usize,
    /// Curriculum level (obstacle density).
    pub level: usize,
    /// Comma-separated numbers of envs.
    pub envs: Vec<usize>,
    /// Comma-separated thread counts.
    pub threads: Vec<usize>,
    /// Seconds of timed stepping per measurement (after a warm-up of a quarter of it), split
    /// into `WINDOWS` windows whose median is reported.
    pub seconds: f64,
}

#[derive(Serialize)]
struct SimBenchLine {
    agents: usize,
    rays: usize,
    level: usize,
    envs: usize,
    threads: usize,
    env_steps_per_s: f64,
    agent_steps_per_s: f64,
}

/// Distinct pre-drawn action rows cycled through while timing, so drawing random numbers is not
/// part of the measurement.
const ACTION_ROWS: usize = 64;

pub fn sim(args: &SimBench) -> anyhow::Result<()> {
    check_seconds(args.seconds)?;
    let mut config = load_config(args.config.as_deref(), Some(args.level))?;
    config.agents = args.agents;
    config.lidar.rays = args.rays;
    // Agent i bound to slot i, as docs/BENCHMARKS.md measured: the peers compute no formation
    // error at all, and the permutation search would add E's cost N! times.
    config.formation.optimal_assignment = false;
    config.validate()?;
    let params = Arc::new(WorldParams::new(config)?);
    for &threads in &args.threads {
        for &envs in &args.envs {
            let mut env = VecEnv::new(Arc::clone(&params), envs, args.level, 0, threads)?;
            let (obs, shared, per_slot, dones) = env.buffer_lengths();
            let (mut obs, mut shared) = (vec![0.0f32; obs], vec![0.0f32; shared]);
            let (mut rewards, mut active, mut done) = (
                vec![0.0f32; per_slot],
                vec![0u8; per_slot],
                vec![0u8; dones],
            );
            let mut rng = Pcg64Mcg::seed_from_u64(1);
            let table = params.actions.len() as u32;
            let actions: Vec<Vec<u32>> = (0..ACTION_ROWS)
                .map(|_| (0..per_slot).map(|_| rng.random_range(0..table)).collect())
                .collect();
            let mut run_for = |budget: Duration| -> anyhow::Result<(u64, Duration)> {
                let start = Instant::now();
                let mut steps = 0u64;
                while start.elapsed() < budget {
                    let out = StepBuffers {
                        obs: &mut obs,
                        shared_obs: &mut shared,
                        rewards: &mut rewards,
                        active: &mut active,
                        dones: &mut done,
                    };
                    env.step(&actions[steps as usize % ACTION_ROWS], out)?;
                    env.drain_finished().for_each(drop);
                    steps += 1;
                }
                Ok((steps, start.elapsed()))
            };
            run_for(Duration::from_secs_f64(args.seconds / 4.0))?;
            let mut rates = (0..WINDOWS)
                .map(|_| {
                    let (steps, elapsed) =
                        run_for(Duration::from_secs_f64(args.seconds / WINDOWS as f64))?;
                    Ok((steps * envs as u64) as f64 / elapsed.as_secs_f64())
                })
                .collect::<anyhow::Result<Vec<f64>>>()?;
            rates.sort_by(f64::total_cmp);
            let env_steps_per_s = rates[WINDOWS / 2];
            let line = SimBenchLine {
                agents: args.agents,
                rays: args.rays,
                level: args.level,
                envs,
                threads,
                env_steps_per_s,
                agent_steps_per_s: env_steps_per_s * args.agents as f64,
            };
            println!("{}", serde_json::to_string(&line)?);
        }
    }
    Ok(())
}
