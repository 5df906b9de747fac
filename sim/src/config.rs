//! The simulator's configuration: serde structs whose `Default` is the paper's MPE setting.
//!
//! Every field documents its unit, its default and where that default comes from: the paper
//! (Yan et al., §IV), its public code (the MAPPO fork it trained with), the MVE simulator, or a
//! choice of ours. A preset TOML under `configs/` overrides only what differs; unknown keys are an
//! error that names the key. [`SimConfig::validate`] rejects values outside their domain with the
//! key's path, the value and the reason, before any world is built.

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::error::{Error, Result};

/// The whole simulator configuration (one TOML document).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Number of agents present at the start of an episode, N. (default: 4, the paper's
    /// baseline comparison.)
    pub agents: usize,
    /// Observation slots N_max, at least `agents`; slots beyond the present agents are zero with
    /// active mask 0, so policies for several team sizes share one input layout (paper §III-B).
    /// (default: absent = `agents`.)
    pub max_agents: Option<usize>,
    pub vehicle: VehicleConfig,
    pub lidar: LidarConfig,
    pub formation: FormationConfig,
    pub reward: RewardConfig,
    pub scenario: ScenarioConfig,
    pub curriculum: CurriculumConfig,
    pub disconnection: DisconnectionConfig,
    pub sensing: SensingConfig,
    pub observation: ObservationConfig,
}

/// How an agent's observation lays out the other agents and what it holds beyond the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObservationConfig {
    /// Which neighbour slot each other agent fills. (default: `by_range`, ours: a policy shared
    /// by 5 agents holds the pentagon 20 times tighter, docs/experiments/neighbour-order.md; the
    /// paper's and the MAPPO reference's: `by_index`.)
    pub neighbour_order: NeighbourOrder,
    /// Adds the destination as seen from the team's centroid, which each agent estimates from
    /// the neighbours it hears (`sim::observation`): the way the team's navigation term measures
    /// (`reward.navigation = "centroid"`), which an agent's own bearing to the destination no
    /// longer gives once the agent has passed the destination point. Part of relform's recipe
    /// (docs/experiments/team-destination.md); `false` is the paper's observation. (default:
    /// true.)
    pub team_destination: bool,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        ObservationConfig {
            neighbour_order: NeighbourOrder::default(),
            team_destination: true,
        }
    }
}

/// The order of the neighbour slots of an observation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NeighbourOrder {
    /// Agent j always fills the same slot (the other agents in index order); one that is
    /// absent leaves its slot zero, masked.
    ByIndex,
    /// The neighbours heard fill the first slots, in index order, and the zero slots follow:
    /// a team of n after disconnections looks like a team that started with n, whichever agents
    /// left — the observations teachers trained for n agents saw (by index, without gaps), so a
    /// student distilled from them meets what its teachers labelled (docs/RESULTS.md).
    Packed,
    /// The neighbours heard fill the first slots nearest first (by the range measured, ties in
    /// index order), and the zero slots follow: what a slot holds no longer depends on which
    /// agent is which, so a policy shared by n agents meets one of few orders of its neighbours
    /// instead of one of (n − 1)! (docs/experiments/neighbour-order.md).
    #[default]
    ByRange,
}

impl NeighbourOrder {
    /// The name `observation.neighbour_order` gives it in TOML.
    pub fn name(self) -> &'static str {
        match self {
            NeighbourOrder::ByIndex => "by_index",
            NeighbourOrder::Packed => "packed",
            NeighbourOrder::ByRange => "by_range",
        }
    }

    /// The order in which a team that lost agents looks, to a policy trained in this order, like
    /// a team that started smaller: packed for one trained by index (a whole team's rows are the
    /// same by index and packed), its own for the orders that already fill the first slots.
    pub fn without_gaps(self) -> Self {
        match self {
            NeighbourOrder::ByIndex => NeighbourOrder::Packed,
            packing => packing,
        }
    }
}

/// One vehicle model for both settings: wheelbase L > 0 is an Ackermann car commanded by
/// (v_b, φ); L = 0 is a unicycle commanded by (v, ω).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleConfig {
    /// Wheelbase L in m; 0 selects the unicycle. (default: 0, the paper's MPE; MVE: 0.20.)
    pub wheelbase: f32,
    /// Speed limit |v| ≤ v_max in m/s. (default: 1.0, paper §IV-B; MVE: 0.361.)
    pub v_max: f32,
    /// Steering limit: |φ| ≤ φ_max in rad when L > 0, |ω| ≤ ω_max in rad/s when L = 0.
    /// (default: 2.0 rad/s, our choice — the paper gives no MPE turn rate; MVE: 0.298 rad.)
    pub steer_max: f32,
    /// Rate at which the speed moves toward its command, m/s². (default: 10, so an MPE agent
    /// reaches v_max within one 0.1 s step as MPE's damped particles do; MVE: 2.17.)
    pub accel_max: f32,
    /// Rate at which the steering (φ, or ω when L = 0) moves toward its command, rad/s
    /// (rad/s² when L = 0). (default: 20, one step to full turn rate; MVE: 2.10.)
    pub steer_rate_max: f32,
    /// Decision period in s. (default: 0.1, MPE; MVE: 1.0, the paper's 1 Hz decisions.)
    pub dt: f32,
    /// Control sub-steps per decision (zero-order hold, exact arc per sub-step).
    /// (default: 1; MVE: 100, the paper's 100 Hz control.)
    pub substeps: u32,
    /// Body length (along the heading) and width in m; the vehicle's centre is the midpoint of
    /// its wheelbase. (default: 0.2 × 0.2, the paper's public code; its text says 0.01 m;
    /// MVE: 0.25 × 0.18.)
    pub body: [f32; 2],
    /// Discrete action table: one `[speed, steer]` row per action, as fractions of
    /// (v_max, steer_max) in [−1, 1]. (default: the paper's four MPE controls ω_L, ω_R, v_F, v_B
    /// and their combinations: stop, forward, forward-left, forward-right, backward,
    /// turn left, turn right.)
    pub actions: Vec<[f32; 2]>,
    /// What a collision does to a vehicle. (default: `count`, the paper's r_avoid; MVE: `freeze`.)
    pub on_collision: CollisionResponse,
}

/// What happens to a vehicle that collides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionResponse {
    /// The collision only counts in r_avoid; the vehicle keeps moving (paper eq. 5).
    Count,
    /// The vehicle stops for the rest of the episode (MVE's crashed cars).
    Freeze,
}

/// The 2-D lidar: `rays` rays evenly over 2π relative to the heading, range `range`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarConfig {
    /// Number of rays M, angle resolution 2π/M; 0 turns the lidar off (its observation then
    /// always reads "nothing within range"). (default: 60, the paper's code; MVE: 360.)
    pub rays: usize,
    /// Maximum range R in m. (default: 2.0, the paper's code; MVE: 12.)
    pub range: f32,
    /// Pass over the returns within this margin, m, of a heard teammate's body — its bounding
    /// circle around the centre the agent observes in its neighbour slot — so that the shortest
    /// return is the nearest thing that is not a teammate ([`crate::lidar::Lidar::nearest_in`];
    /// a deployed car's runtime masks the scan it is sent the same way, with the neighbours it is
    /// sent). A neighbour not heard (link dropout) is not masked. (default: none — the paper's
    /// lidar, which "can not distinguish whether the detected object is an agent or an
    /// obstacle", §II-B.)
    pub mask_teammates: Option<f32>,
}

/// The ideal formation q and how the formation error E(p, q) is computed (paper eq. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FormationConfig {
    /// Shape of the ideal formation for the full team. (default: `regular_polygon`.)
    pub shape: FormationShape,
    /// Side length in m of regular polygons (the full team's and, by default, the smaller
    /// teams' after disconnections). (default: 4.0, the paper's square of side 4 m.)
    pub side: f32,
    /// The ideal positions, one `[x, y]` per agent, when `shape = "points"`.
    pub points: Vec<[f32; 2]>,
    /// Ideal formations for smaller teams (after disconnections); a team size without a preset
    /// gets the regular polygon of side `side`. (default: none.)
    pub presets: Vec<FormationPreset>,
    /// Also accept the mirror image of q (the public code's SVD alignment does; the paper's
    /// eq. 2 rotates only). (default: false.)
    pub allow_reflection: bool,
    /// Minimize E over the assignment of agents to slots (exact, over all permutations; at most
    /// 8 agents). (default: true — agents that share one policy and see only relative
    /// information cannot tell which vertex is theirs, so which one takes which must not
    /// matter: with agent i bound to slot i, a parameter-shared MAPPO policy held E/G 0.79 where
    /// the free assignment reached 0.29 at the same 64 k env steps (docs/RESULTS.md). False binds
    /// agent i to slot i, for separated per-agent policies and asymmetric formations.)
    pub optimal_assignment: bool,
}

/// The kind of ideal formation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormationShape {
    /// A regular n-gon of side `side`.
    RegularPolygon,
    /// The list `points`, one per agent (asymmetric formations, paper §IV-C.5).
    Points,
}

/// The ideal formation of one smaller team size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FormationPreset {
    /// The team size this preset is for.
    pub agents: usize,
    /// Its ideal positions, one `[x, y]` per agent.
    pub points: Vec<[f32; 2]>,
}

/// Reward weights and collision margins (paper eq. 3–5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// α, the navigation weight in r = r_form + α r_navi + β r_avoid. (default: 2, ours, with the
    /// cruise speed and the agents' own credit below — docs/experiments/one-recipe.md; the
    /// paper's 5, §IV-C.3, is [`RewardConfig::paper`].)
    pub alpha: f32,
    /// β, the avoidance weight. (default: 10, paper §IV-C.3.)
    pub beta: f32,
    /// δ_ij per pair of kinds: a collision is counted when the gap between two bodies (0 when
    /// they overlap) is at most the margin.
    pub margins: CollisionMargins,
    /// How far beyond its margin r_avoid starts paying for a pair of bodies: −1 a step for
    /// each body within δ_ij + clearance, where the collision count, the crash response and
    /// every reported collision figure stay at δ_ij.
    pub clearance: Clearances,
    /// Every agent learns from the team's reward, the mean of r_i over the active agents, rather
    /// than its own. (default: false, each agent's own r_i, which the own-slot and own-move
    /// credits below need. The paper's eq. 3 is one r for the team, its R_avoid a sum over all
    /// agents, and the MAPPO reference shares rewards in the particle world: true. Unshared but
    /// with each agent paid for its own progress r_navi,i, the one ahead loses by waiting for
    /// the others: trained that way, the 4-agent team spread across its heading but never
    /// along it, and E/G stalled at 0.25 for 1 M env steps.)
    pub shared: bool,
    /// Whose distance D^t to the destination r_navi = D^{t−1} − D^t measures. (default:
    /// `centroid`, ours; the paper's eq. 4: `agent`.)
    pub navigation: NavigationTarget,
    /// The speed v_c at which progress pays most, as a fraction of `vehicle.v_max` (v_c =
    /// cruise_fraction · v_max, so one value serves every vehicle): the reward's navigation
    /// term becomes α·p with p = r_navi up to v_c·Δt and 2·v_c·Δt − r_navi beyond it, so driving
    /// faster than cruise costs as much as driving as much slower, and the team keeps the
    /// headroom below v_max that a lagging agent needs to catch up. (A cap alone, paying
    /// nothing beyond cruise, left the pentagon at 0.72 m/s: docs/RESULTS.md.) `inf` pays r_navi
    /// itself at any speed, the paper's eq. 3; a fraction above 1 would put the peak out of
    /// reach and is refused. r_navi itself, the progress that the statistics report, is
    /// unchanged. (default: 0.9 — 0.9 m/s in the particle world, 0.32 m/s for MVE's cars; our
    /// addition. The paper's: inf.)
    pub cruise_fraction: f32,
    /// What the reward's formation term pays for the normalized error E/G. (default:
    /// `root_normalized_error`, ours; the paper's eq. 4: `normalized_error`.)
    pub formation_penalty: FormationPenalty,
    /// Whose deviation the reward's formation term measures. (default: `own_slot`, ours; the
    /// paper's eq. 4: `team`.)
    pub formation_credit: FormationCredit,
    /// Whose move the reward's navigation term pays for. (default: `own_move`, ours; the
    /// paper's: `team`, r_navi itself.)
    pub navigation_credit: NavigationCredit,
}

/// The reward's formation term as a function of E/G. r_form, the paper's −E/G that the
/// statistics report, is the same with either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormationPenalty {
    /// −E/G (paper eq. 4). E sums squared deviations, so the pull toward the formation fades
    /// as they shrink: its slope in the RMS deviation is proportional to that deviation.
    NormalizedError,
    /// −√(E/G), the normalized RMS deviation: as steep near the formation as far from it.
    /// (Our addition.)
    RootNormalizedError,
}

/// Whose deviation from the formation an agent's reward pays for. r_form, the team's −E/G
/// that the statistics report, is the same with either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormationCredit {
    /// The team's E/G, the same for every agent (paper eq. 4).
    Team,
    /// Agent i's own share: n·e_i/G with e_i = ‖p_i − s_i‖², s_i its slot in the team's best
    /// fit (eq. 2's rotation, translation and assignment) and n the active agents. The shares
    /// sum to E, so the team's mean of the linear term is still −E/G, but each agent's term
    /// moves with its own position more than with the others' random actions. Needs
    /// `reward.shared = false`: the team's mean would average the shares back. (Our addition.)
    OwnSlot,
}

/// Whose move an agent's navigation term pays for. r_navi, the progress that the statistics
/// report, is the same with either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NavigationCredit {
    /// r_navi as `reward.navigation` measures it.
    Team,
    /// Agent i's own move along the team's way: (c_i^t − c_i^{t−1})·u, u the unit vector from
    /// the active agents' centroid toward the destination as the step starts. The team's mean
    /// is the centroid's move along u, so the moves add up to the centroid's progress (to first
    /// order; exactly when the centroid moves straight at the destination), but each agent's
    /// term moves with its own driving instead of a fifth of it in a team of five, as its
    /// own-slot formation term does. Needs `reward.navigation = "centroid"` (u is the
    /// centroid's way) and `reward.shared = false`. (Our addition.)
    OwnMove,
}

/// What r_navi measures the progress of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NavigationTarget {
    /// Each agent's own distance D_i to the destination (paper eq. 4). Near the destination
    /// this pays every agent for walking onto the destination point, and the formation
    /// collapses there.
    Agent,
    /// The distance of the active agents' centroid, the point that arrives: the same progress
    /// for every agent, and nothing to gain by leaving the formation at the end.
    Centroid,
}

/// Collision margins δ_ij in m, one per pair of kinds of entity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CollisionMargins {
    /// Agent–agent margin. (default: 0, bodies touching; MVE: 0.03.)
    pub agent_agent: f32,
    /// Agent–obstacle margin. (default: 0; MVE: 0.03, its 0.17 m safety radius around 0.14 m
    /// obstacles.)
    pub agent_obstacle: f32,
}

/// Where agents start, where they go, where obstacles are (paper §IV-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Agents spawn uniformly in the square [−s, s]² with s this half-extent, m, with a random
    /// heading. (default: 2.0, paper §IV-B.)
    pub spawn_half_extent: f32,
    /// Minimum gap between spawned bodies, m (rejection sampling). (default: 0.1, our choice.)
    pub spawn_gap: f32,
    /// Distance [min, max] of the destination from the spawn centre, m, along +x. (default:
    /// [40, 44]: at least 36 m from every spawn point, paper §IV-B.)
    pub destination_distance: [f32; 2],
    /// Obstacle radius range [min, max], m. (default: [0.1, 0.5], the paper's code; its text
    /// says [0.01, 0.05]; MVE: [0.14, 0.14].)
    pub obstacle_radius: [f32; 2],
    /// Width (across the path) of the band between start and destination where obstacles are
    /// placed uniformly, m. (default: 16, our choice: twice the square's diagonal plus margin.)
    pub obstacle_band_width: f32,
    /// No obstacle centre within this distance of the spawn square or of the destination, m;
    /// the curriculum's density counts obstacles over the area that remains
    /// ([`ScenarioConfig::obstacle_area`]). (default: 2.0, our choice.)
    pub obstacle_clearance: f32,
    /// Episode length in decision steps. (default: 500: 50 s of MPE time, enough for 40 m at
    /// 1 m/s.)
    pub episode_length: u32,
    /// The episode ends (terminated) when the active agents' centroid is within this distance
    /// of the destination, m. (default: 1.0, our choice.)
    pub arrival_radius: f32,
    /// Curriculum level 0–4 used when the world is built. (default: 0, paper §III-C.)
    pub level: usize,
    /// What the agents are asked to do. (default: `formation`, the paper's method.)
    pub task: Task,
    /// Speed of the virtual leader in the `leader_follower` task, m/s. (default: 0.9, our
    /// choice: 90 % of the MPE v_max, so followers that lag can catch up and the team still
    /// arrives within an episode.)
    pub leader_speed: f32,
}

/// The task the rewards and observations describe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// The paper's: hold the formation relative to each other, reach the destination, avoid
    /// obstacles (eq. 3–5), from relative observations of the team.
    Formation,
    /// The paper's RL leader-follower baseline (§IV-C.2, after Qiu et al. 2021): a virtual
    /// leader moves from the team's spawn centroid straight to the destination at
    /// `leader_speed`; each agent tracks its own point of the ideal formation fitted onto the
    /// spawn positions and carried along by the leader, and observes only that point, the
    /// leader and its lidar ([`crate::observation`] and [`crate::reward`] say how).
    LeaderFollower,
}

impl Task {
    /// The name `scenario.task` gives it in TOML.
    pub fn name(self) -> &'static str {
        match self {
            Task::Formation => "formation",
            Task::LeaderFollower => "leader_follower",
        }
    }
}

/// The obstacle curriculum (paper §III-C, §IV-C.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurriculumConfig {
    /// Obstacle density per m² of each level. (default: [0, 0.01, 0.02, 0.03, 0.05], paper
    /// §IV-C.4.)
    pub densities: Vec<f32>,
}

/// Agents leaving the team during an episode (paper §IV-C.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisconnectionConfig {
    /// Scheduled disconnections: at decision step `step`, agent `agent` leaves. (default: none;
    /// the adaptation experiment: steps 144 and 263.)
    pub schedule: Vec<ScheduledDisconnection>,
    /// Probability per step that one randomly chosen active agent leaves. (default: 0.)
    pub random_rate: f32,
    /// Random disconnections stop when this many agents remain. (default: 3, the smallest
    /// teacher team of the paper.)
    pub min_agents: usize,
}

/// One scheduled disconnection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduledDisconnection {
    /// Decision step (0-based, counted from the episode start) from which the agent is absent:
    /// it leaves after acting at step `step − 1`, so observation `step` no longer shows it.
    pub step: u32,
    /// Index of the agent that leaves.
    pub agent: usize,
}

/// Imperfect relative sensing, beyond the paper (all off by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensingConfig {
    /// Standard deviation of Gaussian noise on observed ranges to other agents and to the
    /// destination, m. (default: 0.)
    pub range_noise_std: f32,
    /// Standard deviation of Gaussian noise on observed bearings, rad. (default: 0.)
    pub bearing_noise_std: f32,
    /// Probability that an agent does not hear a given neighbour in a step: that slot reads as
    /// absent (zeros). (default: 0.)
    pub link_dropout: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            agents: 4,
            max_agents: None,
            vehicle: VehicleConfig::default(),
            lidar: LidarConfig::default(),
            formation: FormationConfig::default(),
            reward: RewardConfig::default(),
            scenario: ScenarioConfig::default(),
            curriculum: CurriculumConfig::default(),
            disconnection: DisconnectionConfig::default(),
            sensing: SensingConfig::default(),
            observation: ObservationConfig::default(),
        }
    }
}

impl Default for VehicleConfig {
    fn default() -> Self {
        VehicleConfig {
            wheelbase: 0.0,
            v_max: 1.0,
            steer_max: 2.0,
            accel_max: 10.0,
            steer_rate_max: 20.0,
            dt: 0.1,
            substeps: 1,
            body: [0.2, 0.2],
            actions: vec![
                [0.0, 0.0],
                [1.0, 0.0],
                [1.0, 1.0],
                [1.0, -1.0],
                [-1.0, 0.0],
                [0.0, 1.0],
                [0.0, -1.0],
            ],
            on_collision: CollisionResponse::Count,
        }
    }
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            rays: 60,
            range: 2.0,
            mask_teammates: None,
        }
    }
}

impl Default for FormationConfig {
    fn default() -> Self {
        FormationConfig {
            shape: FormationShape::RegularPolygon,
            side: 4.0,
            points: Vec::new(),
            presets: Vec::new(),
            allow_reflection: false,
            optimal_assignment: true,
        }
    }
}

impl RewardConfig {
    /// The paper's reward: eq. 3 with α = 5 and β = 10 (§IV-C.3), the team's −E/G and each
    /// agent's own progress r_navi,i (eq. 4) paid alike at any speed, shared by the team.
    /// `configs/paper.toml` spells it out.
    pub fn paper() -> Self {
        RewardConfig {
            alpha: 5.0,
            beta: 10.0,
            margins: CollisionMargins::default(),
            clearance: Clearances::none(),
            shared: true,
            navigation: NavigationTarget::Agent,
            cruise_fraction: f32::INFINITY,
            formation_penalty: FormationPenalty::NormalizedError,
            formation_credit: FormationCredit::Team,
            navigation_credit: NavigationCredit::Team,
        }
    }
}

/// relform's reward, the one recipe that holds the formation for 3, 4 and 5 agents
/// (docs/experiments/one-recipe.md): the paper's eq. 3 with α = 2, progress paid most at
/// 90 % of v_max, the formation paid as −√(E/G), each agent credited with its own slot and its
/// own move along the centroid's way, and obstacles paid for from 0.1 m away.
impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            alpha: 2.0,
            beta: 10.0,
            margins: CollisionMargins::default(),
            clearance: Clearances::default(),
            shared: false,
            navigation: NavigationTarget::Centroid,
            cruise_fraction: 0.9,
            formation_penalty: FormationPenalty::RootNormalizedError,
            formation_credit: FormationCredit::OwnSlot,
            navigation_credit: NavigationCredit::OwnMove,
        }
    }
}

/// The distances beyond the collision margins at which r_avoid starts paying, m, one per pair
/// of kinds of entity. (Our addition: the paper pays for collisions only.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Clearances {
    /// Agent–agent clearance. (default: 0: no collision traced in the main job was between
    /// agents.)
    pub agent_agent: f32,
    /// Agent–obstacle clearance. (default: 0.1 m, ours: trained at contact, the main job's
    /// team grazed obstacles with a front corner as it passed them and was 87.5–91.5 %
    /// collision-free at level 4, with the clearance 95–97 %, five training seeds each;
    /// docs/experiments/clearance.md. The paper's: 0.)
    pub agent_obstacle: f32,
}

impl Clearances {
    /// No clearance: r_avoid pays for collisions only, as the paper's eq. 5 does.
    pub fn none() -> Self {
        Clearances {
            agent_agent: 0.0,
            agent_obstacle: 0.0,
        }
    }
}

impl Default for Clearances {
    fn default() -> Self {
        Clearances {
            agent_agent: 0.0,
            agent_obstacle: 0.1,
        }
    }
}

impl Default for CollisionMargins {
    fn default() -> Self {
        CollisionMargins {
            agent_agent: 0.0,
            agent_obstacle: 0.0,
        }
    }
}

/// The upper bounds of the values whose size costs memory or time: beyond them a value is a
/// typo (an extra zero) that would exhaust the machine, and [`SimConfig::validate`] refuses it
/// by name.
pub mod limits {
    /// Agent slots N_max: every observation has 4·(N_max − 1) + 9 floats (4·(N_max − 1) + 6
    /// without the team's destination block) and the critic's N_max times that.
    pub const MAX_AGENTS: usize = 64;
    /// Control sub-steps per decision (the MVE setting uses 100).
    pub const MAX_SUBSTEPS: u32 = 10_000;
    /// Lidar rays: a 0.1° resolution (the MVE setting uses 360).
    pub const MAX_LIDAR_RAYS: usize = 3_600;
    /// Decision steps of an episode (the default is 500).
    pub const MAX_EPISODE_LENGTH: u32 = 100_000;
    /// Obstacles of one episode, at a level's density over the band to the farthest
    /// destination (level 4 puts about 30 there by default).
    pub const MAX_OBSTACLES: usize = 100_000;
}

impl ScenarioConfig {
    /// The area where obstacle centres may stand on the way to a destination `distance` m
    /// ahead, m²: the band [0, distance] × [−w/2, w/2] less the spawn square grown by the
    /// clearance and less the disc of the clearance's radius around the destination (the part
    /// of each inside the band). The two exclusions are apart whenever the destination is
    /// farther than the spawn square plus twice the clearance (36 m against 6 m by default);
    /// were they to overlap, the overlap would be subtracted twice.
    pub fn obstacle_area(&self, distance: f32) -> f32 {
        let half_width = 0.5 * self.obstacle_band_width;
        let band = distance * 2.0 * half_width;
        let spawn = self.spawn_half_extent + self.obstacle_clearance;
        let near_spawn = spawn.min(distance) * 2.0 * spawn.min(half_width);
        // The half disc behind the destination, cut to the band: ∫ √(r² − y²) dy over
        // |y| ≤ a = min(r, w/2), which is a·√(r² − a²) + r²·asin(a / r).
        let r = self.obstacle_clearance.min(distance);
        let a = r.min(half_width);
        let near_goal = if r > 0.0 {
            a * (r * r - a * a).max(0.0).sqrt() + r * r * (a / r).asin()
        } else {
            0.0
        };
        (band - near_spawn - near_goal).max(0.0)
    }
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig {
            spawn_half_extent: 2.0,
            spawn_gap: 0.1,
            destination_distance: [40.0, 44.0],
            obstacle_radius: [0.1, 0.5],
            obstacle_band_width: 16.0,
            obstacle_clearance: 2.0,
            episode_length: 500,
            arrival_radius: 1.0,
            level: 0,
            task: Task::Formation,
            leader_speed: 0.9,
        }
    }
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        CurriculumConfig {
            densities: vec![0.0, 0.01, 0.02, 0.03, 0.05],
        }
    }
}

impl Default for DisconnectionConfig {
    fn default() -> Self {
        DisconnectionConfig {
            schedule: Vec::new(),
            random_rate: 0.0,
            min_agents: 3,
        }
    }
}

impl Default for SensingConfig {
    fn default() -> Self {
        SensingConfig {
            range_noise_std: 0.0,
            bearing_noise_std: 0.0,
            link_dropout: 0.0,
        }
    }
}

/// The most agents `optimal_assignment` enumerates permutations for (8! = 40 320).
pub const MAX_ASSIGNMENT_AGENTS: usize = 8;

impl SimConfig {
    /// Parses a TOML document (layered on the defaults) and validates it.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let config: SimConfig = toml::from_str(text).map_err(|e| Error::ConfigParse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Reads and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// This configuration with its episodes starting at curriculum `level`, validated.
    pub fn at_level(mut self, level: usize) -> Result<Self> {
        self.scenario.level = level;
        self.validate()?;
        Ok(self)
    }

    /// Observation slots N_max.
    pub fn slots(&self) -> usize {
        self.max_agents.unwrap_or(self.agents)
    }

    /// Obstacle density of a curriculum level, per m².
    pub fn density(&self, level: usize) -> Result<f32> {
        self.curriculum
            .densities
            .get(level)
            .copied()
            .ok_or_else(|| {
                Error::config(
                    "scenario.level",
                    level,
                    format!(
                        "the curriculum has levels 0..={}",
                        self.curriculum.densities.len().saturating_sub(1)
                    ),
                )
            })
    }

    /// Checks every value against its domain; the error names the key, the value and the reason.
    /// Values whose size costs memory or time have the upper bounds of [`limits`].
    pub fn validate(&self) -> Result<()> {
        let c = self;
        check(
            c.agents >= 2,
            "agents",
            c.agents,
            "a formation needs at least 2 agents",
        )?;
        check(
            c.slots() <= limits::MAX_AGENTS,
            if c.max_agents.is_some() {
                "max_agents"
            } else {
                "agents"
            },
            c.slots(),
            format!(
                "at most {} agent slots (observations grow with the square of it)",
                limits::MAX_AGENTS
            ),
        )?;
        check(
            c.vehicle.substeps <= limits::MAX_SUBSTEPS,
            "vehicle.substeps",
            c.vehicle.substeps,
            format!(
                "at most {} control sub-steps a decision",
                limits::MAX_SUBSTEPS
            ),
        )?;
        check(
            c.lidar.rays <= limits::MAX_LIDAR_RAYS,
            "lidar.rays",
            c.lidar.rays,
            format!(
                "at most {} rays (a 0.1° resolution)",
                limits::MAX_LIDAR_RAYS
            ),
        )?;
        check(
            c.scenario.episode_length <= limits::MAX_EPISODE_LENGTH,
            "scenario.episode_length",
            c.scenario.episode_length,
            format!("at most {} decision steps", limits::MAX_EPISODE_LENGTH),
        )?;
        for (i, d) in c.curriculum.densities.iter().enumerate() {
            let most = c.scenario.obstacle_area(c.scenario.destination_distance[1]) * d;
            check(
                most.is_nan() || most <= limits::MAX_OBSTACLES as f32,
                format!("curriculum.densities[{i}]"),
                d,
                format!(
                    "at most {} obstacles an episode: this density puts {most:.0} in the band",
                    limits::MAX_OBSTACLES
                ),
            )?;
        }
        if let Some(slots) = c.max_agents {
            check(
                slots >= c.agents,
                "max_agents",
                slots,
                format!("must be at least agents = {}", c.agents),
            )?;
        }

        let v = &c.vehicle;
        check(
            finite_at_least(v.wheelbase, 0.0),
            "vehicle.wheelbase",
            v.wheelbase,
            "must be ≥ 0 (0 = unicycle)",
        )?;
        positive("vehicle.v_max", v.v_max)?;
        positive("vehicle.steer_max", v.steer_max)?;
        if v.wheelbase > 0.0 {
            check(
                v.steer_max < std::f32::consts::FRAC_PI_2,
                "vehicle.steer_max",
                v.steer_max,
                "a steering angle must be below π/2 rad when wheelbase > 0",
            )?;
        }
        positive("vehicle.accel_max", v.accel_max)?;
        positive("vehicle.steer_rate_max", v.steer_rate_max)?;
        positive("vehicle.dt", v.dt)?;
        check(
            v.substeps >= 1,
            "vehicle.substeps",
            v.substeps,
            "must be at least 1",
        )?;
        positive("vehicle.body[0] (length)", v.body[0])?;
        positive("vehicle.body[1] (width)", v.body[1])?;
        check(
            !v.actions.is_empty(),
            "vehicle.actions",
            &v.actions,
            "the action table needs at least one row",
        )?;
        for (i, row) in v.actions.iter().enumerate() {
            for (j, x) in row.iter().enumerate() {
                check(
                    x.is_finite() && (-1.0..=1.0).contains(x),
                    format!("vehicle.actions[{i}][{j}]"),
                    x,
                    "action rows are fractions of the limits, in [-1, 1]",
                )?;
            }
        }

        positive("lidar.range", c.lidar.range)?;
        if let Some(margin) = c.lidar.mask_teammates {
            non_negative("lidar.mask_teammates", margin)?;
            check(
                c.scenario.task != Task::LeaderFollower,
                "lidar.mask_teammates",
                margin,
                "the mask reads the neighbour slots, which in the leader-follower task hold the leader",
            )?;
        }

        let f = &c.formation;
        positive("formation.side", f.side)?;
        if f.shape == FormationShape::Points {
            check(
                f.points.len() == c.agents,
                "formation.points",
                &f.points,
                format!("has {} points but agents = {}", f.points.len(), c.agents),
            )?;
            finite_points("formation.points", &f.points)?;
        }
        for (i, p) in f.presets.iter().enumerate() {
            check(
                (2..=c.agents).contains(&p.agents),
                format!("formation.presets[{i}].agents"),
                p.agents,
                format!("a preset is for a team of 2..={} agents", c.agents),
            )?;
            check(
                p.points.len() == p.agents,
                format!("formation.presets[{i}].points"),
                &p.points,
                format!(
                    "has {} points but the preset is for {} agents",
                    p.points.len(),
                    p.agents
                ),
            )?;
            finite_points(&format!("formation.presets[{i}].points"), &p.points)?;
        }
        if f.optimal_assignment {
            check(
                c.agents <= MAX_ASSIGNMENT_AGENTS,
                "formation.optimal_assignment",
                true,
                format!(
                    "exact assignment enumerates permutations: at most {MAX_ASSIGNMENT_AGENTS} agents, got {}",
                    c.agents
                ),
            )?;
        }

        let r = &c.reward;
        check(
            r.alpha.is_finite(),
            "reward.alpha",
            r.alpha,
            "must be finite",
        )?;
        check(r.beta.is_finite(), "reward.beta", r.beta, "must be finite")?;
        check(
            r.cruise_fraction > 0.0
                && (r.cruise_fraction <= 1.0 || r.cruise_fraction == f32::INFINITY),
            "reward.cruise_fraction",
            r.cruise_fraction,
            "must be in (0, 1], a fraction of vehicle.v_max, or inf (progress paid alike at any speed, the paper's eq. 3)",
        )?;
        check(
            r.cruise_fraction == f32::INFINITY || c.scenario.task == Task::Formation,
            "reward.cruise_fraction",
            r.cruise_fraction,
            "pays the formation task's progress; scenario.task = \"leader_follower\" pays for tracking its slot instead: set reward.cruise_fraction = inf",
        )?;
        check(
            r.formation_penalty == FormationPenalty::NormalizedError
                || c.scenario.task == Task::Formation,
            "reward.formation_penalty",
            "root_normalized_error",
            "shapes the formation task's reward; scenario.task = \"leader_follower\" pays for tracking its slot instead",
        )?;
        if r.formation_credit == FormationCredit::OwnSlot {
            check(
                c.scenario.task == Task::Formation,
                "reward.formation_credit",
                "own_slot",
                "shapes the formation task's reward; scenario.task = \"leader_follower\" pays for tracking its slot instead",
            )?;
            check(
                !r.shared,
                "reward.formation_credit",
                "own_slot",
                "pays each agent for its own slot, and reward.shared = true averages the shares back into the team's E/G: set reward.shared = false",
            )?;
        }
        if r.navigation_credit == NavigationCredit::OwnMove {
            check(
                r.navigation == NavigationTarget::Centroid,
                "reward.navigation_credit",
                "own_move",
                "measures each move along the centroid's way to the destination: set reward.navigation = \"centroid\"",
            )?;
            check(
                !r.shared,
                "reward.navigation_credit",
                "own_move",
                "pays each agent for its own move, and reward.shared = true averages the moves back into the team's progress: set reward.shared = false",
            )?;
        }
        non_negative("reward.margins.agent_agent", r.margins.agent_agent)?;
        non_negative("reward.margins.agent_obstacle", r.margins.agent_obstacle)?;
        non_negative("reward.clearance.agent_agent", r.clearance.agent_agent)?;
        non_negative(
            "reward.clearance.agent_obstacle",
            r.clearance.agent_obstacle,
        )?;

        let s = &c.scenario;
        positive("scenario.spawn_half_extent", s.spawn_half_extent)?;
        non_negative("scenario.spawn_gap", s.spawn_gap)?;
        range_pair("scenario.destination_distance", s.destination_distance)?;
        range_pair("scenario.obstacle_radius", s.obstacle_radius)?;
        positive("scenario.obstacle_band_width", s.obstacle_band_width)?;
        non_negative("scenario.obstacle_clearance", s.obstacle_clearance)?;
        check(
            s.obstacle_area(s.destination_distance[0]) > 0.0,
            "scenario.obstacle_clearance",
            s.obstacle_clearance,
            format!(
                "leaves no area for obstacles in the band of {} m × {} m between the spawn square (half-extent {} m) and a destination {} m away",
                s.destination_distance[0],
                s.obstacle_band_width,
                s.spawn_half_extent,
                s.destination_distance[0]
            ),
        )?;
        check(
            s.episode_length >= 1,
            "scenario.episode_length",
            s.episode_length,
            "must be at least 1",
        )?;
        non_negative("scenario.arrival_radius", s.arrival_radius)?;
        positive("scenario.leader_speed", s.leader_speed)?;
        // The spawn square must fit the team with its gaps, or rejection sampling never ends.
        let body_diag = v.body[0].hypot(v.body[1]);
        let cell = body_diag + s.spawn_gap;
        let per_row = (2.0 * s.spawn_half_extent / cell).floor() as usize;
        check(
            per_row * per_row >= 2 * c.agents,
            "scenario.spawn_half_extent",
            s.spawn_half_extent,
            format!(
                "too small to place {} bodies of {:?} m with gap {} m",
                c.agents, v.body, s.spawn_gap
            ),
        )?;

        check(
            !c.curriculum.densities.is_empty(),
            "curriculum.densities",
            &c.curriculum.densities,
            "needs at least one level",
        )?;
        for (i, d) in c.curriculum.densities.iter().enumerate() {
            non_negative(&format!("curriculum.densities[{i}]"), *d)?;
        }
        c.density(s.level)?;

        let d = &c.disconnection;
        for (i, e) in d.schedule.iter().enumerate() {
            check(
                e.agent < c.agents,
                format!("disconnection.schedule[{i}].agent"),
                e.agent,
                format!("there are agents 0..{}", c.agents),
            )?;
        }
        probability("disconnection.random_rate", d.random_rate)?;
        // The floor only matters to random disconnections (a 2-agent team without them keeps
        // the default floor of 3).
        check(
            d.random_rate == 0.0 || (1..=c.agents).contains(&d.min_agents),
            "disconnection.min_agents",
            d.min_agents,
            format!("must be in 1..={} with random disconnections", c.agents),
        )?;

        let n = &c.sensing;
        non_negative("sensing.range_noise_std", n.range_noise_std)?;
        non_negative("sensing.bearing_noise_std", n.bearing_noise_std)?;
        probability("sensing.link_dropout", n.link_dropout)?;
        check(
            !c.observation.team_destination || c.scenario.task == Task::Formation,
            "observation.team_destination",
            true,
            "adds the formation task's destination seen from the team's centroid; scenario.task = \"leader_follower\" gives each follower its own target: set observation.team_destination = false",
        )?;
        Ok(())
    }
}

fn check(
    ok: bool,
    field: impl Into<String>,
    value: impl std::fmt::Debug,
    reason: impl Into<String>,
) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(Error::config(field, value, reason))
    }
}

fn finite_at_least(x: f32, min: f32) -> bool {
    x.is_finite() && x >= min
}

fn positive(field: &str, x: f32) -> Result<()> {
    check(
        x.is_finite() && x > 0.0,
        field,
        x,
        "must be a finite number > 0",
    )
}

fn non_negative(field: &str, x: f32) -> Result<()> {
    check(
        finite_at_least(x, 0.0),
        field,
        x,
        "must be a finite number ≥ 0",
    )
}

fn probability(field: &str, p: f32) -> Result<()> {
    check(
        p.is_finite() && (0.0..=1.0).contains(&p),
        field,
        p,
        "a probability is in [0, 1]",
    )
}

fn range_pair(field: &str, [lo, hi]: [f32; 2]) -> Result<()> {
    check(
        lo.is_finite() && hi.is_finite() && lo > 0.0,
        field,
        [lo, hi],
        "bounds must be finite and > 0",
    )?;
    check(lo <= hi, field, [lo, hi], "needs min ≤ max")
}

fn finite_points(field: &str, points: &[[f32; 2]]) -> Result<()> {
    for (i, p) in points.iter().enumerate() {
        check(
            p[0].is_finite() && p[1].is_finite(),
            format!("{field}[{i}]"),
            p,
            "coordinates must be finite",
        )?;
    }
    Ok(())
}
