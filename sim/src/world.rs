//! One environment: N vehicles, circular obstacles, a destination, the ideal formation.
//!
//! A decision step ([`World::step`]) runs, in order: scheduled and random disconnections,
//! kinematics of every active vehicle (sub-stepped, see [`crate::kinematics`]), collision
//! counting with parry2d distance queries, the formation error, the rewards (see
//! [`crate::reward`]) and termination. [`World::observe`] then writes the relative
//! observations (see [`crate::observation`]). Everything random comes from the episode's own
//! generator, seeded by [`World::reset`], so an episode is a function of its seed alone.
//!
//! The leader-follower task (`scenario.task`, the paper's RL baseline of §IV-C.2): a virtual
//! leader carries each agent's slot of the ideal formation, fitted onto the spawn positions,
//! from their centroid to the destination; each agent observes the leader and its target and
//! is rewarded for tracking it. E/G and the destination progress r_navi are still what the
//! statistics report, so both tasks are measured alike.

use parry2d::math::{Pose, Vector};
use parry2d::shape::{Ball, Cuboid, Shape};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::f32::consts::PI;
use std::sync::Arc;

use crate::config::{
    CollisionResponse, FormationCredit, NavigationCredit, NavigationTarget, SimConfig, Task,
};
use crate::error::{Error, Result};
use crate::formation::{ErrorOptions, IdealFormation};
use crate::kinematics::{ActionTable, Kinematics, VehicleState, length};
use crate::leader::VirtualLeader;
use crate::lidar::{Circle, Lidar, Nearest, NearestReturn, ObstacleGrid, Target};
use crate::observation::{
    FeatureLengths, LidarReadings, ObsLayout, ObservationWriter, Presence, Scene,
};
use crate::reward::{self, Reward};
use crate::stats::{EpisodeAccumulator, EpisodeStats};

/// What [`World::reward`] returns (defined in [`crate::reward`]).
pub use crate::reward::RewardParts;

/// Everything derived once from a validated configuration and shared by all environments.
#[derive(Debug)]
pub struct WorldParams {
    config: SimConfig,
    pub kinematics: Kinematics,
    pub actions: ActionTable,
    pub lidar: Lidar,
    pub layout: ObsLayout,
    /// The ideal formation of each team size n (index n), `None` below 2 agents.
    ideals: Vec<Option<IdealFormation>>,
    pub error_options: ErrorOptions,
    /// Half length and half width of a body.
    pub half_extents: [f32; 2],
    /// Radius of the circle around a body.
    pub bounding_radius: f32,
    body: Cuboid,
    /// The schedule of disconnections, sorted by step.
    schedule: Vec<(u32, usize)>,
    observations: ObservationWriter,
    reward: Reward,
}

impl WorldParams {
    /// Validates `config` and derives the shared parts of every world built from it.
    pub fn new(config: SimConfig) -> Result<Self> {
        config.validate()?;
        let f = &config.formation;
        let mut ideals = vec![None, None];
        for n in 2..=config.agents {
            let preset = f.presets.iter().find(|p| p.agents == n);
            let ideal = match (preset, n == config.agents, f.shape) {
                (Some(p), _, _) => IdealFormation::from_points(&p.points)?,
                (None, true, crate::config::FormationShape::Points) => {
                    IdealFormation::from_points(&f.points)?
                }
                (None, _, _) => IdealFormation::regular_polygon(n, f.side)?,
            };
            ideals.push(Some(ideal));
        }
        let half_extents = [0.5 * config.vehicle.body[0], 0.5 * config.vehicle.body[1]];
        let mut schedule: Vec<(u32, usize)> = config
            .disconnection
            .schedule
            .iter()
            .map(|e| (e.step, e.agent))
            .collect();
        schedule.sort_unstable();
        let lidar = Lidar::of(&config);
        let layout = ObsLayout::of(&config);
        Ok(WorldParams {
            kinematics: Kinematics::new(&config.vehicle),
            actions: ActionTable::new(&config.vehicle),
            observations: ObservationWriter::new(
                layout,
                &config.sensing,
                config.observation.neighbour_order,
                lidar.range(),
            ),
            reward: Reward::new(&config.reward, &config.vehicle),
            lidar,
            layout,
            ideals,
            error_options: ErrorOptions {
                allow_reflection: f.allow_reflection,
                optimal_assignment: f.optimal_assignment,
            },
            half_extents,
            bounding_radius: half_extents[0].hypot(half_extents[1]),
            body: Cuboid::new(Vector::new(half_extents[0], half_extents[1])),
            schedule,
            config,
        })
    }

    /// The validated configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Cell side of the obstacle grid: one lidar range (a scan then visits at most 3 × 3
    /// cells), and at least a body plus the largest obstacle, its margin and its clearance.
    fn grid_cell(&self, max_radius: f32) -> f32 {
        let collision_reach = self.bounding_radius
            + max_radius
            + self.config.reward.margins.agent_obstacle
            + self.config.reward.clearance.agent_obstacle;
        self.lidar.range().max(collision_reach)
    }

    /// The ideal formation for a team of `n` agents.
    pub fn ideal(&self, n: usize) -> Option<&IdealFormation> {
        self.ideals.get(n).and_then(Option::as_ref)
    }

    /// The characteristic lengths of this scenario's observed ranges
    /// ([`ObsLayout::feature_scales`]).
    pub fn feature_lengths(&self) -> FeatureLengths {
        let c = &self.config;
        let team = self
            .ideal(c.agents)
            .map_or(c.formation.side as f64, |q| q.scale().sqrt()) as f32;
        FeatureLengths {
            neighbour: team,
            // A follower's "destination" is its target, within a formation's size.
            destination: match c.scenario.task {
                Task::Formation => c.scenario.destination_distance[1],
                Task::LeaderFollower => team,
            },
            lidar: c.lidar.range,
        }
    }
}

/// How a step ended the episode, if it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    Running,
    /// The team arrived at the destination.
    Terminated,
    /// The episode reached its length limit.
    Truncated,
}

/// One environment.
#[derive(Debug, Clone)]
pub struct World {
    params: Arc<WorldParams>,
    /// The curriculum level episodes start at ([`World::set_level`]).
    curriculum_level: usize,
    /// The level of the current episode: the curriculum's, or a lower one drawn by the
    /// rehearsal.
    level: usize,
    /// Share of episodes started at a lower level ([`World::set_rehearsal`]).
    rehearsal: f32,
    seed: u64,
    rng: Pcg64Mcg,
    t: u32,
    vehicles: Vec<VehicleState>,
    centres: Vec<[f32; 2]>,
    /// Where each body was as the step started (`reward.navigation_credit = "own_move"`).
    centres_before: Vec<[f32; 2]>,
    active: Vec<bool>,
    frozen: Vec<bool>,
    destination: [f32; 2],
    navigation_distance_before: Vec<f32>,
    obstacles: ObstacleGrid,
    obstacle_scratch: Vec<Circle>,
    rewards: Vec<RewardParts>,
    collisions: Vec<u32>,
    /// Bodies within margin plus `reward.clearance` this step, the collisions among them.
    within_clearance: Vec<u32>,
    last_actions: Vec<u32>,
    commands: Vec<[f32; 2]>,
    lidar_nearest: Vec<Option<NearestReturn>>,
    /// Each agent's whole scan, kept between steps (`lidar.mask_teammates` only).
    lidar_scans: Vec<Vec<f32>>,
    formation_error: f64,
    formation_scale: f64,
    next_scheduled: usize,
    ideal_changed: bool,
    positions_scratch: Vec<[f64; 2]>,
    /// Each active agent's part of E, in the order of `positions_scratch` (filled with
    /// `reward.formation_credit = "own_slot"` only).
    formation_shares: Vec<f64>,
    episode: EpisodeAccumulator,
    /// The leader-follower task's state, `None` in the formation task.
    leader: Option<VirtualLeader>,
}

impl World {
    /// A world at curriculum `level`, reset with episode seed `seed`.
    pub fn new(params: Arc<WorldParams>, level: usize, seed: u64) -> Result<Self> {
        params.config.density(level)?;
        let n = params.config.agents;
        let mut world = World {
            curriculum_level: level,
            level,
            rehearsal: 0.0,
            seed,
            rng: Pcg64Mcg::seed_from_u64(seed),
            t: 0,
            vehicles: vec![VehicleState::default(); n],
            centres: vec![[0.0; 2]; n],
            centres_before: vec![[0.0; 2]; n],
            active: vec![true; n],
            frozen: vec![false; n],
            destination: [0.0; 2],
            navigation_distance_before: vec![0.0; n],
            obstacles: ObstacleGrid::default(),
            obstacle_scratch: Vec::new(),
            rewards: vec![RewardParts::default(); n],
            collisions: vec![0; n],
            within_clearance: vec![0; n],
            last_actions: vec![0; n],
            commands: vec![[0.0; 2]; n],
            lidar_nearest: vec![None; n],
            lidar_scans: Vec::new(),
            formation_error: 0.0,
            formation_scale: 1.0,
            next_scheduled: 0,
            ideal_changed: false,
            positions_scratch: Vec::with_capacity(n),
            formation_shares: Vec::with_capacity(n),
            episode: EpisodeAccumulator::default(),
            leader: (params.config.scenario.task == Task::LeaderFollower)
                .then(VirtualLeader::default),
            params,
        };
        world.reset(seed);
        Ok(world)
    }

    /// Sets the curriculum level of the next episodes (the current one keeps its obstacles).
    pub fn set_level(&mut self, level: usize) -> Result<()> {
        self.params.config.density(level)?;
        self.curriculum_level = level;
        Ok(())
    }

    /// Starts a share of the next episodes (drawn from each episode's seed) at a level below the
    /// curriculum's, uniformly among the lower ones, so that training at level k keeps meeting
    /// the rooms of the levels it has left: a policy trained on into obstacle fields forgets
    /// the empty room otherwise (docs/experiments/cars.md). Training's, not evaluation's:
    /// `relform eval` runs every episode at the level it is given. 0 (the default) turns it off.
    pub fn set_rehearsal(&mut self, share: f32) -> Result<()> {
        if !(share.is_finite() && (0.0..1.0).contains(&share)) {
            return Err(Error::config(
                "rehearsal",
                share,
                "a share of episodes in [0, 1)",
            ));
        }
        self.rehearsal = share;
        Ok(())
    }

    /// Starts a new episode from `seed`: spawn, destination, obstacles.
    pub fn reset(&mut self, seed: u64) {
        let p = Arc::clone(&self.params);
        let cfg = &p.config;
        let s = &cfg.scenario;
        self.seed = seed;
        self.rng = Pcg64Mcg::seed_from_u64(seed);
        self.level = self.curriculum_level;
        if self.rehearsal > 0.0 && self.level > 0 && self.rng.random::<f32>() < self.rehearsal {
            self.level = self.rng.random_range(0..self.curriculum_level);
        }
        self.clear_team();

        // Spawn: uniform in the square, random heading, bounding circles apart by spawn_gap.
        let half = s.spawn_half_extent;
        let min_sep = 2.0 * p.bounding_radius + s.spawn_gap;
        for i in 0..self.vehicles.len() {
            let centre = loop {
                let c = [
                    self.rng.random_range(-half..=half),
                    self.rng.random_range(-half..=half),
                ];
                let clear = self.centres[..i]
                    .iter()
                    .all(|o| (o[0] - c[0]).hypot(o[1] - c[1]) >= min_sep);
                if clear {
                    break c;
                }
            };
            let theta = self.rng.random_range(-PI..PI);
            let back = 0.5 * p.kinematics.wheelbase;
            self.vehicles[i] = VehicleState {
                x: centre[0] - back * theta.cos(),
                y: centre[1] - back * theta.sin(),
                theta,
                v: 0.0,
                steer: 0.0,
            };
            self.centres[i] = centre;
        }

        // Destination along +x from the spawn centre.
        let [d_lo, d_hi] = s.destination_distance;
        self.destination = [self.rng.random_range(d_lo..=d_hi), 0.0];

        // Obstacles: uniform over the band between start and destination, rejected near both;
        // as many as the density asks for over the area that is left.
        let density = cfg
            .density(self.level)
            .expect("level validated by new/set_level");
        let region = self.obstacle_region();
        let count = (density * s.obstacle_area(self.destination[0])).round() as usize;
        let [r_lo, r_hi] = s.obstacle_radius;
        self.obstacle_scratch.clear();
        while self.obstacle_scratch.len() < count {
            let c = [
                self.rng.random_range(region[0]..=region[2]),
                self.rng.random_range(region[1]..=region[3]),
            ];
            let radius = if r_lo < r_hi {
                self.rng.random_range(r_lo..=r_hi)
            } else {
                r_lo
            };
            let near_spawn = c[0].abs().max(c[1].abs()) < half + s.obstacle_clearance;
            let near_goal = (c[0] - self.destination[0]).hypot(c[1] - self.destination[1])
                < s.obstacle_clearance;
            if !near_spawn && !near_goal {
                self.obstacle_scratch.push(Circle { centre: c, radius });
            }
        }
        self.obstacles
            .rebuild(&self.obstacle_scratch, p.grid_cell(r_hi));
        self.begin_episode();
    }

    /// Replaces the current episode's state: every agent present at `vehicles` (one per agent,
    /// rear-axle states), the obstacles and the destination. For tests, scripted scenarios and a
    /// simulator that mirrors real cars; the episode clock and statistics restart.
    pub fn place(
        &mut self,
        vehicles: &[VehicleState],
        obstacles: &[Circle],
        destination: [f32; 2],
    ) -> Result<()> {
        if vehicles.len() != self.vehicles.len() {
            return Err(Error::BufferLength {
                name: "vehicles",
                expected: self.vehicles.len(),
                got: vehicles.len(),
            });
        }
        let p = Arc::clone(&self.params);
        self.clear_team();
        self.vehicles.copy_from_slice(vehicles);
        for (i, v) in vehicles.iter().enumerate() {
            self.centres[i] = p.kinematics.centre(v);
        }
        self.destination = destination;
        let r_hi = obstacles.iter().map(|c| c.radius).fold(0.0, f32::max);
        self.obstacles.rebuild(obstacles, p.grid_cell(r_hi));
        self.begin_episode();
        Ok(())
    }

    /// Every agent present and moving, the clock at 0, nothing done yet.
    fn clear_team(&mut self) {
        self.t = 0;
        self.next_scheduled = 0;
        self.ideal_changed = false;
        self.active.fill(true);
        self.frozen.fill(false);
        self.last_actions.fill(0);
        self.rewards.fill(RewardParts::default());
        self.collisions.fill(0);
        self.within_clearance.fill(0);
        self.lidar_nearest.fill(None);
    }

    fn begin_episode(&mut self) {
        self.disconnect_scheduled();
        self.ideal_changed = false;
        self.reset_navigation_distances();
        self.update_formation_error();
        self.place_leader();
        self.episode.begin(self.seed, self.level);
    }

    /// The leader-follower task: fits the ideal formation onto the spawn positions and puts the
    /// leader at their centroid, heading for the destination.
    fn place_leader(&mut self) {
        if self.leader.is_none() {
            return;
        }
        let p = Arc::clone(&self.params);
        let positions = self.active_positions();
        let ideal = p
            .ideal(positions.len())
            .expect("a validated team has ≥ 2 agents");
        let fit = ideal.fit(&positions, p.error_options);
        let slots = fit
            .slots
            .iter()
            .map(|s| [s[0] as f32, s[1] as f32])
            .collect();
        let c = crate::formation::centroid(&positions);
        let start = [c[0] as f32, c[1] as f32];
        self.leader = Some(VirtualLeader::new(
            start,
            self.destination,
            slots,
            &self.centres,
        ));
    }

    /// The virtual leader's position now, in the leader-follower task.
    pub fn leader(&self) -> Option<[f32; 2]> {
        let s = &self.params.config.scenario;
        let dt = self.params.kinematics.dt;
        self.leader
            .as_ref()
            .map(|l| l.at(self.t, dt, s.leader_speed))
    }

    /// Agent i's target now, in the leader-follower task.
    pub fn follow_target(&self, i: usize) -> Option<[f32; 2]> {
        let leader = self.leader()?;
        self.leader.as_ref().map(|l| l.target(i, leader))
    }

    /// The axis-aligned region obstacles are drawn from: [x_min, y_min, x_max, y_max].
    pub fn obstacle_region(&self) -> [f32; 4] {
        let w = 0.5 * self.params.config.scenario.obstacle_band_width;
        [0.0, -w, self.destination[0], w]
    }

    /// The D^t every agent's r_navi shares, measured once per step: the team centroid's
    /// distance to the destination with `reward.navigation = "centroid"`, none otherwise.
    fn shared_navigation_distance(&self) -> Option<f32> {
        match self.params.config.reward.navigation {
            NavigationTarget::Agent => None,
            NavigationTarget::Centroid => Some(self.centroid_distance_to_destination()),
        }
    }

    /// D_i^t of r_navi: the shared distance if there is one, else agent i's own.
    fn navigation_distance(&self, i: usize, shared: Option<f32>) -> f32 {
        shared.unwrap_or_else(|| self.distance_to(i, self.destination))
    }

    /// D^{t−1} for the next step's r_navi, from where the agents are now: at the start, and after
    /// a disconnection, which moves the centroid without anyone moving.
    fn reset_navigation_distances(&mut self) {
        let shared = self.shared_navigation_distance();
        for i in 0..self.vehicles.len() {
            self.navigation_distance_before[i] = self.navigation_distance(i, shared);
        }
    }

    fn distance_to(&self, i: usize, target: [f32; 2]) -> f32 {
        let c = self.centres[i];
        length(target[0] - c[0], target[1] - c[1])
    }

    /// Advances one decision step under `actions` (one per agent; ignored for absent agents).
    /// `env` only names this world in errors.
    pub fn step(&mut self, actions: &[u32], env: usize) -> Result<StepOutcome> {
        let p = Arc::clone(&self.params);
        let cfg = &p.config;
        let n = self.vehicles.len();
        if actions.len() != n {
            return Err(Error::BufferLength {
                name: "actions",
                expected: n,
                got: actions.len(),
            });
        }
        // Validate every action before anything moves, so an error leaves the world untouched.
        for (i, &a) in actions.iter().enumerate() {
            self.commands[i] = p.actions.command(a, env, i)?;
        }
        self.last_actions.copy_from_slice(actions);

        self.ideal_changed = false;
        let team_way = (cfg.reward.navigation_credit == NavigationCredit::OwnMove).then(|| {
            self.centres_before.copy_from_slice(&self.centres);
            self.centroid_way_to_destination()
        });

        for i in 0..n {
            if self.active[i] && !self.frozen[i] {
                p.kinematics
                    .advance(&mut self.vehicles[i], self.commands[i]);
                self.centres[i] = p.kinematics.centre(&self.vehicles[i]);
            }
        }

        self.count_collisions();
        if cfg.vehicle.on_collision == CollisionResponse::Freeze {
            for i in 0..n {
                if self.active[i] && self.collisions[i] > 0 {
                    self.frozen[i] = true;
                    self.vehicles[i].v = 0.0;
                    self.vehicles[i].steer = 0.0;
                }
            }
        }

        self.update_formation_error();
        let team_formation = p.reward.team_formation(
            self.formation_error,
            self.formation_scale,
            &self.formation_shares,
            self.positions_scratch.len(),
        );
        let mut active_index = 0;
        let shared_navigation = self.shared_navigation_distance();
        // Leader-follower: where the leader will be, and G(q) of the whole team.
        let follow = self.leader.as_ref().map(|l| {
            let at = l.at(self.t + 1, cfg.vehicle.dt, cfg.scenario.leader_speed);
            (at, p.ideal(n).map_or(1.0, |q| q.scale() as f32))
        });
        for i in 0..n {
            if !self.active[i] {
                self.rewards[i] = RewardParts::default();
                continue;
            }
            let formation_pay = team_formation.pay(active_index);
            active_index += 1;
            let d = self.navigation_distance(i, shared_navigation);
            let navi = reward::progress(self.navigation_distance_before[i], d);
            self.navigation_distance_before[i] = d;
            let avoid = reward::avoidance(self.within_clearance[i]);
            let total = match (self.leader.as_mut(), follow) {
                (Some(leader), Some((at, team_scale))) => {
                    let target = leader.target(i, at);
                    let c = self.centres[i];
                    let d_target = length(target[0] - c[0], target[1] - c[1]);
                    let closed = reward::progress(leader.distance_to_target[i], d_target);
                    leader.distance_to_target[i] = d_target;
                    p.reward
                        .leader_follower_total(d_target, closed, team_scale, avoid)
                }
                _ => {
                    let own_move = team_way
                        .map(|u| reward::own_move(self.centres[i], self.centres_before[i], u));
                    p.reward
                        .formation_task_total(formation_pay, navi, own_move, avoid)
                }
            };
            self.rewards[i] = RewardParts {
                form: team_formation.r_form,
                navi,
                avoid,
                total,
            };
        }
        self.t += 1;

        let arrived = self.centroid_distance_to_destination() <= cfg.scenario.arrival_radius;
        let outcome = if arrived {
            StepOutcome::Terminated
        } else if self.t >= cfg.scenario.episode_length {
            StepOutcome::Truncated
        } else {
            StepOutcome::Running
        };
        self.episode.record_step(
            &self.rewards,
            &self.active,
            &self.collisions,
            self.normalized_formation_error(),
            arrived,
        );
        // Agents leave between decisions: one that leaves at step s acted (and moved) at step
        // s − 1 and is absent from observation s on, so no action of it is ever discarded.
        if outcome == StepOutcome::Running {
            self.disconnect_scheduled();
            self.disconnect_at_random();
            if self.ideal_changed {
                // What the survivors' formation error is now, against their own preset.
                self.update_formation_error();
            }
        }
        Ok(outcome)
    }

    /// The schedule's disconnections at the current step.
    fn disconnect_scheduled(&mut self) {
        let p = Arc::clone(&self.params);
        while let Some(&(step, agent)) = p.schedule.get(self.next_scheduled) {
            if step > self.t {
                break;
            }
            self.next_scheduled += 1;
            if step == self.t && self.active[agent] {
                self.disconnect(agent);
            }
        }
    }

    /// With probability `disconnection.random_rate`, one active agent leaves.
    fn disconnect_at_random(&mut self) {
        let p = Arc::clone(&self.params);
        let d = &p.config.disconnection;
        if d.random_rate > 0.0
            && self.active_count() > d.min_agents
            && self.rng.random::<f32>() < d.random_rate
        {
            let k = self.rng.random_range(0..self.active_count());
            let agent = (0..self.active.len())
                .filter(|&i| self.active[i])
                .nth(k)
                .expect("k < active count");
            self.disconnect(agent);
        }
    }

    fn disconnect(&mut self, agent: usize) {
        self.active[agent] = false;
        self.vehicles[agent].v = 0.0;
        self.vehicles[agent].steer = 0.0;
        self.collisions[agent] = 0;
        self.within_clearance[agent] = 0;
        self.lidar_nearest[agent] = None;
        self.ideal_changed = true;
        self.reset_navigation_distances();
    }

    /// Counts, for every active agent, the bodies within its collision margins (`collisions`)
    /// and those within margin plus clearance (`within_clearance`, what r_avoid pays for; the
    /// collisions are among them).
    fn count_collisions(&mut self) {
        let p = &*self.params;
        let margins = &p.config.reward.margins;
        let clearance = &p.config.reward.clearance;
        let obstacle_reach = margins.agent_obstacle + clearance.agent_obstacle;
        let agent_reach = margins.agent_agent + clearance.agent_agent;
        let n = self.vehicles.len();
        self.collisions.fill(0);
        self.within_clearance.fill(0);
        for i in 0..n {
            if !self.active[i] {
                continue;
            }
            let pose_i = self.body_pose(i);
            let (mut hits, mut near) = (0, 0);
            self.obstacles.for_each_near(
                self.centres[i],
                p.bounding_radius + obstacle_reach,
                |c| {
                    let g = gap(
                        &pose_i,
                        &p.body,
                        &Pose::translation(c.centre[0], c.centre[1]),
                        &Ball::new(c.radius),
                    );
                    hits += (g <= margins.agent_obstacle) as u32;
                    near += (g <= obstacle_reach) as u32;
                },
            );
            self.collisions[i] += hits;
            self.within_clearance[i] += near;
            for j in i + 1..n {
                if !self.active[j] {
                    continue;
                }
                let (a, b) = (self.centres[i], self.centres[j]);
                if length(a[0] - b[0], a[1] - b[1]) > 2.0 * p.bounding_radius + agent_reach {
                    continue;
                }
                let g = gap(&pose_i, &p.body, &self.body_pose(j), &p.body);
                let hit = (g <= margins.agent_agent) as u32;
                let near = (g <= agent_reach) as u32;
                self.collisions[i] += hit;
                self.collisions[j] += hit;
                self.within_clearance[i] += near;
                self.within_clearance[j] += near;
            }
        }
        // A crashed, frozen vehicle paid for its crash on the step it happened; it stays where it
        // stopped (an obstacle to the others, who still pay for hitting it) without paying again
        // on every later step it keeps touching.
        for i in (0..n).filter(|&i| self.frozen[i]) {
            self.collisions[i] = 0;
            self.within_clearance[i] = 0;
        }
    }

    fn body_pose(&self, i: usize) -> Pose {
        let c = self.centres[i];
        Pose::new(Vector::new(c[0], c[1]), self.vehicles[i].theta)
    }

    fn update_formation_error(&mut self) {
        let p = &*self.params;
        self.positions_scratch.clear();
        for i in 0..self.vehicles.len() {
            if self.active[i] {
                let c = self.centres[i];
                self.positions_scratch.push([c[0] as f64, c[1] as f64]);
            }
        }
        match p.ideal(self.positions_scratch.len()) {
            Some(ideal) => {
                self.formation_error = match p.config.reward.formation_credit {
                    FormationCredit::Team => ideal.error(&self.positions_scratch, p.error_options),
                    FormationCredit::OwnSlot => ideal.error_shares(
                        &self.positions_scratch,
                        p.error_options,
                        &mut self.formation_shares,
                    ),
                };
                self.formation_scale = ideal.scale();
            }
            None => {
                self.formation_error = 0.0;
                self.formation_scale = 1.0;
                self.formation_shares.clear();
                self.formation_shares
                    .resize(self.positions_scratch.len(), 0.0);
            }
        }
    }

    /// The active agents' centroid; `None` when no agent is active.
    fn active_centroid(&self) -> Option<[f32; 2]> {
        let (mut sx, mut sy, mut k) = (0.0, 0.0, 0.0);
        for (c, &a) in self.centres.iter().zip(&self.active) {
            if a {
                sx += c[0];
                sy += c[1];
                k += 1.0;
            }
        }
        (k > 0.0).then(|| [sx / k, sy / k])
    }

    /// The unit vector from the active agents' centroid toward the destination; zero where the
    /// centroid is on the destination or no agent is active.
    fn centroid_way_to_destination(&self) -> [f32; 2] {
        let Some(c) = self.active_centroid() else {
            return [0.0; 2];
        };
        let (dx, dy) = (self.destination[0] - c[0], self.destination[1] - c[1]);
        let d = length(dx, dy);
        if d == 0.0 {
            return [0.0; 2];
        }
        [dx / d, dy / d]
    }

    /// The distance of the active agents' centroid from the destination, m (what arrival is
    /// judged by); ∞ when no agent is active.
    pub fn centroid_distance_to_destination(&self) -> f32 {
        self.active_centroid().map_or(f32::INFINITY, |c| {
            length(self.destination[0] - c[0], self.destination[1] - c[1])
        })
    }

    /// Writes every slot's observation (N_max rows of `layout.width()`), shared observation
    /// (N_max rows of `layout.shared_width()`) and active mask (N_max entries, each a
    /// [`Presence`]): `Acts` for an agent that acts, `Absent` for one that left, `Frozen` for a
    /// car frozen where it crashed (`vehicle.on_collision = "freeze"`), which stays in the world
    /// as an obstacle, seen by the others, and keeps being paid, but whose actions do nothing.
    pub fn observe(&mut self, obs: &mut [f32], shared: &mut [f32], active: &mut [u8]) {
        // With a teammate mask the writer reads each whole scan past the neighbours it hears
        // (a car inside an obstacle keeps its contact reading, and needs no scan).
        let masking = self.params.lidar.masks_teammates();
        for i in 0..self.vehicles.len() {
            if self.active[i] {
                self.lidar_nearest[i] = if masking {
                    self.contact_reading(i)
                } else {
                    self.scan_nearest(i)
                };
            }
        }
        let mut scans = std::mem::take(&mut self.lidar_scans);
        if masking {
            scans.resize_with(self.vehicles.len(), Vec::new);
            for (i, scan) in scans.iter_mut().enumerate() {
                if self.active[i] && self.lidar_nearest[i].is_none() {
                    self.scan_into(i, scan);
                }
            }
        }
        let p = &*self.params;
        let leader = self.leader.as_ref().map(|l| {
            let at = l.at(self.t, p.kinematics.dt, p.config.scenario.leader_speed);
            (l, at)
        });
        let scene = Scene {
            vehicles: &self.vehicles,
            centres: &self.centres,
            active: &self.active,
            destination: self.destination,
            leader,
            lidar: if masking {
                LidarReadings::PastHeardTeammates {
                    lidar: &p.lidar,
                    scans: &scans,
                    readings: &mut self.lidar_nearest,
                }
            } else {
                LidarReadings::Nearest(&self.lidar_nearest)
            },
        };
        p.observations
            .write(scene, &mut self.rng, obs, shared, active);
        self.lidar_scans = scans;
        for (presence, &frozen) in active.iter_mut().zip(&self.frozen) {
            if frozen {
                *presence = Presence::Frozen as u8;
            }
        }
    }

    /// The targets agent i's lidar can see: obstacles within reach and the other active agents.
    fn for_each_lidar_target(&self, i: usize, mut visit: impl FnMut(&Target)) {
        let p = &*self.params;
        let range = p.lidar.range();
        self.obstacles
            .for_each_near(self.centres[i], range, |c| visit(&Target::Circle(*c)));
        for j in 0..self.vehicles.len() {
            if j != i && self.active[j] {
                visit(&Target::Body {
                    centre: self.centres[j],
                    heading: self.vehicles[j].theta,
                    half_extents: p.half_extents,
                });
            }
        }
    }

    fn scan_nearest(&self, i: usize) -> Option<NearestReturn> {
        let p = &*self.params;
        if p.lidar.rays() == 0 {
            return None;
        }
        let (origin, heading) = (self.centres[i], self.vehicles[i].theta);
        let mut nearest = Nearest::new(p.lidar.range());
        self.for_each_lidar_target(i, |t| match p.lidar.contact_ray(origin, heading, t) {
            Some(ray) => nearest.offer(ray, 0.0),
            None => p
                .lidar
                .cast(origin, heading, t, &mut |ray, d| nearest.offer(ray, d)),
        });
        nearest.get(&p.lidar)
    }

    /// Agent i's contact reading when its centre is inside an obstacle ([`Lidar::contact_ray`]).
    fn contact_reading(&self, i: usize) -> Option<NearestReturn> {
        let lidar = &self.params.lidar;
        let (origin, heading) = (self.centres[i], self.vehicles[i].theta);
        let mut contact = None;
        self.obstacles.for_each_near(origin, lidar.range(), |c| {
            contact = contact.or_else(|| lidar.contact_ray(origin, heading, &Target::Circle(*c)));
        });
        contact.map(|ray| NearestReturn {
            distance: 0.0,
            bearing: lidar.bearing(ray),
        })
    }

    /// Agent i's full scan: the distance of every ray (the range where nothing is hit).
    pub fn scan(&self, i: usize) -> Vec<f32> {
        let mut ranges = Vec::new();
        self.scan_into(i, &mut ranges);
        ranges
    }

    /// [`World::scan`] into `ranges`, reusing its buffer.
    fn scan_into(&self, i: usize, ranges: &mut Vec<f32>) {
        let p = &*self.params;
        ranges.clear();
        ranges.resize(p.lidar.rays(), p.lidar.range());
        let (origin, heading) = (self.centres[i], self.vehicles[i].theta);
        self.for_each_lidar_target(i, |t| {
            p.lidar.cast(origin, heading, t, &mut |ray, d| {
                ranges[ray] = ranges[ray].min(d)
            })
        });
    }

    /// The statistics of the episode so far (complete once a step returned an end).
    pub fn episode_stats(&self) -> EpisodeStats {
        self.episode
            .finish(self.params.config.vehicle.dt, self.active_count())
    }

    pub fn params(&self) -> &Arc<WorldParams> {
        &self.params
    }

    /// Decision steps taken in this episode.
    pub fn t(&self) -> u32 {
        self.t
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The curriculum level of the current episode (below the one set while it rehearses).
    pub fn level(&self) -> usize {
        self.level
    }

    /// Number of agents present at the episode start, N.
    pub fn agents(&self) -> usize {
        self.vehicles.len()
    }

    pub fn vehicle(&self, i: usize) -> &VehicleState {
        &self.vehicles[i]
    }

    /// The body centre of agent i.
    pub fn centre(&self, i: usize) -> [f32; 2] {
        self.centres[i]
    }

    pub fn is_active(&self, i: usize) -> bool {
        self.active[i]
    }

    pub fn is_frozen(&self, i: usize) -> bool {
        self.frozen[i]
    }

    pub fn active_count(&self) -> usize {
        self.active.iter().filter(|&&a| a).count()
    }

    pub fn destination(&self) -> [f32; 2] {
        self.destination
    }

    pub fn obstacles(&self) -> &[Circle] {
        self.obstacles.circles()
    }

    /// Agent i's reward of the last step, by component.
    pub fn reward(&self, i: usize) -> RewardParts {
        self.rewards[i]
    }

    /// The rewards the agents learn from after the last step, one per slot of `out`: the mean
    /// total over the active agents when `reward.shared` (the team's), else each agent's own
    /// total; 0 for an absent or disconnected slot. The team mean is computed once per call.
    pub fn learning_rewards(&self, out: &mut [f32]) {
        let agents = self.vehicles.len();
        let own = |i: usize| (i < agents && self.is_active(i)).then(|| self.rewards[i].total);
        let team = self.params.config.reward.shared.then(|| {
            let (sum, n) = (0..agents)
                .filter_map(own)
                .fold((0.0, 0), |(s, n), r| (s + r, n + 1));
            sum / n as f32
        });
        for (i, r) in out.iter_mut().enumerate() {
            *r = own(i).map_or(0.0, |total| team.unwrap_or(total));
        }
    }

    /// Agent i's collisions in the last step.
    pub fn collisions(&self, i: usize) -> u32 {
        self.collisions[i]
    }

    /// The bodies within agent i's margins plus `reward.clearance` in the last step, its
    /// collisions among them: what its r_avoid paid for.
    pub fn within_clearance(&self, i: usize) -> u32 {
        self.within_clearance[i]
    }

    /// Agent i's last action.
    pub fn last_action(&self, i: usize) -> u32 {
        self.last_actions[i]
    }

    /// Agent i's shortest lidar return at its last observation.
    pub fn lidar_nearest(&self, i: usize) -> Option<NearestReturn> {
        self.lidar_nearest[i]
    }

    /// E(p, q) of the active agents, m².
    pub fn formation_error(&self) -> f64 {
        self.formation_error
    }

    /// E/G.
    pub fn normalized_formation_error(&self) -> f64 {
        self.formation_error / self.formation_scale
    }

    /// The ideal formation of the team as it is now.
    pub fn ideal(&self) -> Option<&IdealFormation> {
        self.params.ideal(self.active_count())
    }

    /// Whether the last step changed the ideal formation (an agent left).
    pub fn ideal_changed(&self) -> bool {
        self.ideal_changed
    }

    /// Centres of the active agents, in index order (the p of E(p, q)).
    pub fn active_positions(&self) -> Vec<[f64; 2]> {
        (0..self.vehicles.len())
            .filter(|&i| self.active[i])
            .map(|i| [self.centres[i][0] as f64, self.centres[i][1] as f64])
            .collect()
    }
}

/// Surface gap between two shapes, 0 when they overlap.
fn gap(pose_a: &Pose, a: &dyn Shape, pose_b: &Pose, b: &dyn Shape) -> f32 {
    parry2d::query::distance(pose_a, a, pose_b, b)
        .expect("parry2d implements distance between balls and cuboids")
        .distance
}
