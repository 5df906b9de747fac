//! Criterion benches of the simulator's hot parts: one lidar scan, one formation error, one
//! `VecEnv::step`. Whole-system throughput is `relform bench sim`.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::sync::Arc;

use sim::formation::{ErrorOptions, IdealFormation};
use sim::lidar::{Circle, Lidar, Nearest, ObstacleGrid, Target};
use sim::{SimConfig, StepBuffers, VecEnv, WorldParams};

fn lidar_scan(c: &mut Criterion) {
    // 50 obstacles scattered around the agent, 60 rays of 2 m: at 50 circles, culling by
    // distance before casting beat both brute force and a BVH.
    let circles: Vec<Circle> = (0..50)
        .map(|k| {
            let a = k as f32 * 2.399;
            let r = 0.5 + 0.08 * k as f32;
            Circle {
                centre: [r * a.cos(), r * a.sin()],
                radius: 0.1 + 0.008 * k as f32,
            }
        })
        .collect();
    let mut grid = ObstacleGrid::default();
    grid.rebuild(&circles, 2.0);
    let lidar = Lidar::new(60, 2.0);
    c.bench_function("lidar_scan_60_rays_50_circles", |b| {
        b.iter(|| {
            let mut nearest = Nearest::new(lidar.range());
            grid.for_each_near(black_box([0.1, 0.2]), lidar.range(), |circle| {
                lidar.cast([0.1, 0.2], 0.3, &Target::Circle(*circle), &mut |k, d| {
                    nearest.offer(k, d)
                })
            });
            nearest.get(&lidar)
        })
    });
}

fn formation_error(c: &mut Criterion) {
    let ideal = IdealFormation::regular_polygon(5, 4.0).unwrap();
    let p = [[0.1, 0.2], [3.9, 0.4], [5.0, 3.9], [2.0, 6.2], [-1.1, 3.8]];
    c.bench_function("formation_error_5_agents", |b| {
        b.iter(|| ideal.error(black_box(&p), ErrorOptions::default()))
    });
}

fn vec_env_step(c: &mut Criterion) {
    let mut config = SimConfig::default();
    config.scenario.level = 3;
    let params = Arc::new(WorldParams::new(config).unwrap());
    let mut env = VecEnv::new(params, 64, 3, 0, 1).unwrap();
    let (o, s, r, d) = env.buffer_lengths();
    let (mut obs, mut shared, mut rewards, mut active, mut dones) = (
        vec![0.0; o],
        vec![0.0; s],
        vec![0.0; r],
        vec![0; r],
        vec![0; d],
    );
    let actions: Vec<u32> = (0..r as u32).map(|k| (k * 5 + 1) % 7).collect();
    c.bench_function("vec_env_step_64_envs_4_agents_level_3", |b| {
        b.iter(|| {
            let out = StepBuffers {
                obs: &mut obs,
                shared_obs: &mut shared,
                rewards: &mut rewards,
                active: &mut active,
                dones: &mut dones,
            };
            env.step(&actions, out).unwrap();
            env.drain_finished().for_each(drop);
        })
    });
}

criterion_group!(benches, lidar_scan, formation_error, vec_env_step);
criterion_main!(benches);
