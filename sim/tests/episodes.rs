//! How a run's episodes are laid out over its environments: the final state of a truncated
//! episode, staggered starts, the same episodes whatever the split into actors, and which
//! agents a learner trains on (the active mask).

use std::sync::Arc;

use sim::Presence;
use sim::lidar::Circle;
use sim::vec_env::Done;
use sim::world::World;
use sim::{SimConfig, StepBuffers, VecEnv, WorldParams};

fn params(config: SimConfig) -> Arc<WorldParams> {
    Arc::new(WorldParams::new(config).expect("valid configuration"))
}

fn with_length(episode_length: u32) -> SimConfig {
    let mut config = SimConfig::default();
    config.scenario.episode_length = episode_length;
    config
}

/// The buffers of one VecEnv step, and the steps taken so far.
struct Buffers {
    obs: Vec<f32>,
    shared: Vec<f32>,
    rewards: Vec<f32>,
    active: Vec<u8>,
    dones: Vec<u8>,
}

impl Buffers {
    fn for_env(env: &mut VecEnv) -> Self {
        let (o, s, r, d) = env.buffer_lengths();
        let mut b = Buffers {
            obs: vec![0.0; o],
            shared: vec![0.0; s],
            rewards: vec![0.0; r],
            active: vec![0; r],
            dones: vec![0; d],
        };
        env.observe(b.out()).unwrap();
        b
    }

    fn out(&mut self) -> StepBuffers<'_> {
        StepBuffers {
            obs: &mut self.obs,
            shared_obs: &mut self.shared,
            rewards: &mut self.rewards,
            active: &mut self.active,
            dones: &mut self.dones,
        }
    }

    /// One step with every agent driving straight ahead (action 1).
    fn step(&mut self, env: &mut VecEnv) {
        let actions = vec![1u32; self.rewards.len()];
        env.step(&actions, self.out()).unwrap();
    }
}

#[test]
fn a_truncated_episodes_final_state_stays_readable_after_the_reset() {
    // The same world twice, one with a limit of 3 steps and one of 4: after 3 steps the second
    // shows what the first's final state was.
    let mut cut = VecEnv::new(params(with_length(3)), 2, 1, 11, 1).unwrap();
    let mut runs_on = VecEnv::new(params(with_length(4)), 2, 1, 11, 1).unwrap();
    let (mut a, mut b) = (Buffers::for_env(&mut cut), Buffers::for_env(&mut runs_on));
    for _ in 0..3 {
        a.step(&mut cut);
        b.step(&mut runs_on);
    }
    assert_eq!(a.dones, [Done::Truncated as u8; 2]);
    assert_eq!(b.dones, [Done::Running as u8; 2]);
    assert_eq!(cut.final_shared_obs(), &b.shared[..]);
    assert_eq!(cut.final_obs(), &b.obs[..]);
    assert_ne!(a.shared, b.shared, "the cut env shows its next episode");
    // The step's rewards by component belong to the finished episode, as its rewards do.
    assert_eq!(cut.reward_parts(), runs_on.reward_parts());
    assert_eq!(a.rewards, b.rewards);
    let totals: Vec<f32> = cut.reward_parts().iter().map(|p| p.total).collect();
    assert_eq!(
        a.rewards, totals,
        "each agent learns from its own reward by default"
    );
}

#[test]
fn a_restart_begins_each_envs_next_episode_and_reports_none() {
    // Restarting after 2 steps gives the observations a fresh env shows after its first
    // episode ends (episode 1 of each env's sequence), and no statistics.
    let mut restarted = VecEnv::new(params(with_length(50)), 3, 0, 5, 1).unwrap();
    let mut a = Buffers::for_env(&mut restarted);
    a.step(&mut restarted);
    a.step(&mut restarted);
    restarted.restart();
    restarted.observe(a.out()).unwrap();
    let mut ends = VecEnv::new(params(with_length(1)), 3, 0, 5, 1).unwrap();
    let mut b = Buffers::for_env(&mut ends);
    b.step(&mut ends);
    assert_eq!(a.obs, b.obs);
    assert_eq!(restarted.drain_finished().count(), 0);
    let by_env: Vec<usize> = ends.drain_finished_by_env().map(|(e, _)| e).collect();
    assert_eq!(by_env, [0, 1, 2]);
}

#[test]
fn first_episodes_restarted_at_a_level_are_those_of_envs_built_at_it() {
    let config = with_length(30);
    let mut told = VecEnv::part_of_run(params(config.clone()), 0..3, 0, 21, 1).unwrap();
    told.restart_first_episodes_at(3).unwrap();
    let mut built = VecEnv::part_of_run(params(config), 0..3, 3, 21, 1).unwrap();
    let rooms = |env: &VecEnv| -> Vec<Vec<Circle>> {
        env.worlds()
            .iter()
            .map(|w| w.obstacles().to_vec())
            .collect()
    };
    assert_eq!(rooms(&told), rooms(&built));
    assert!(rooms(&told).iter().all(|room| !room.is_empty()));
    let (mut t, mut b) = (Buffers::for_env(&mut told), Buffers::for_env(&mut built));
    // Through the staggered cuts and into the second episodes.
    for _ in 0..40 {
        t.step(&mut told);
        b.step(&mut built);
        assert_eq!((&t.obs, &t.dones), (&b.obs, &b.dones));
    }
    let refused = told.restart_first_episodes_at(2).unwrap_err().to_string();
    assert!(refused.contains("`level` = 2"), "{refused}");
}

#[test]
fn staggered_first_episodes_spread_the_envs_over_the_episode() {
    let length = 40u32;
    let envs = 64;
    let mut env = VecEnv::part_of_run(params(with_length(length)), 0..envs, 0, 5, 1).unwrap();
    let mut b = Buffers::for_env(&mut env);
    let mut first_end = vec![None; envs];
    for step in 1..=length {
        b.step(&mut env);
        for (e, &done) in b.dones.iter().enumerate() {
            if done != Done::Running as u8 && first_end[e].is_none() {
                first_end[e] = Some(step);
            }
        }
    }
    // Warm-ups are truncations, and no finished episode is reported for them.
    let reported = env.drain_finished().count();
    let full_length = first_end.iter().filter(|&&s| s == Some(length)).count();
    assert!(
        reported <= full_length,
        "{reported} reported, {full_length} ran their length"
    );
    // After the warm-ups the envs sit at every phase of the episode: each quarter of it holds
    // some of them.
    let phases: Vec<u32> = env.worlds().iter().map(World::t).collect();
    for quarter in 0..4 {
        let range = quarter * length / 4..(quarter + 1) * length / 4;
        let count = phases.iter().filter(|t| range.contains(t)).count();
        assert!(
            count >= envs / 10,
            "quarter {quarter}: {count} of {envs} envs ({phases:?})"
        );
    }
    let distinct: std::collections::BTreeSet<_> = first_end.iter().flatten().collect();
    assert!(distinct.len() > 15, "first ends at {distinct:?}");
}

#[test]
fn a_runs_episodes_do_not_depend_on_how_many_actors_share_its_envs() {
    let config = with_length(30);
    let mut whole = VecEnv::part_of_run(params(config.clone()), 0..4, 1, 21, 1).unwrap();
    let mut halves = [
        VecEnv::part_of_run(params(config.clone()), 0..2, 1, 21, 1).unwrap(),
        VecEnv::part_of_run(params(config), 2..4, 1, 21, 1).unwrap(),
    ];
    let mut w = Buffers::for_env(&mut whole);
    let mut h: Vec<Buffers> = halves.iter_mut().map(Buffers::for_env).collect();
    for _ in 0..70 {
        w.step(&mut whole);
        for (env, b) in halves.iter_mut().zip(&mut h) {
            b.step(env);
        }
        let joined: Vec<f32> = h.iter().flat_map(|b| b.obs.iter().copied()).collect();
        assert_eq!(w.obs, joined);
        let dones: Vec<u8> = h.iter().flat_map(|b| b.dones.iter().copied()).collect();
        assert_eq!(w.dones, dones);
    }
    let seeds = |env: &mut VecEnv| env.drain_finished().map(|s| s.seed).collect::<Vec<_>>();
    let mut split: Vec<u64> = halves.iter_mut().flat_map(&seeds).collect();
    let mut all = seeds(&mut whole);
    split.sort_unstable();
    all.sort_unstable();
    assert!(!all.is_empty());
    assert_eq!(all, split, "the same episodes, by seed");
}

#[test]
fn a_frozen_car_stays_in_the_world_and_is_paid_but_does_not_act() {
    let mut config = SimConfig::default();
    config.vehicle.on_collision = sim::config::CollisionResponse::Freeze;
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let at = |x: f32, y: f32| sim::kinematics::VehicleState {
        x,
        y,
        theta: 0.0,
        v: 0.0,
        steer: 0.0,
    };
    world
        .place(
            &[at(0.0, 0.0), at(0.5, 0.0), at(0.0, 3.0), at(3.0, 3.0)],
            &[Circle {
                centre: [0.45, 0.0],
                radius: 0.2,
            }],
            [40.0, 0.0],
        )
        .unwrap();
    world.step(&[1; 4], 0).unwrap();
    assert!(world.is_frozen(1));
    let layout = p.layout;
    let (mut obs, mut shared, mut active) = (
        vec![0.0; 4 * layout.width()],
        vec![0.0; 4 * layout.shared_width()],
        vec![0u8; 4],
    );
    world.observe(&mut obs, &mut shared, &mut active);
    let (acts, frozen) = (Presence::Acts as u8, Presence::Frozen as u8);
    assert_eq!(active, [acts, frozen, acts, acts], "its actions do nothing");
    assert_eq!(world.active_count(), 4, "it is still in the world");
    // And still paid: its share of the formation, which its return runs on with.
    world.step(&[1; 4], 0).unwrap();
    let mut rewards = [0.0f32; 4];
    world.learning_rewards(&mut rewards);
    assert!(world.is_frozen(1));
    assert!(
        rewards[1] < 0.0,
        "the wreck pays its slot's share: {rewards:?}"
    );
}
