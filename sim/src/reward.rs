//! The rewards of paper §III-A and their variants: what one agent is paid for one decision step.
//!
//! The paper's reward (eq. 3) is r_i = r_form + α·r_navi,i + β·r_avoid,i with
//!
//! - r_form = −E(p, q)/G(q) (eq. 4), shared by the team: E the formation error of eq. 2, G(q) the
//!   ideal formation's largest squared distance;
//! - r_navi,i = D_i^{t−1} − D_i^t, the progress toward the destination ([`progress`]; D_i^t the
//!   agent's own distance, or with `reward.navigation = "centroid"` the team centroid's, the
//!   same for every agent);
//! - r_avoid,i = −Σ_j 1(gap_ij ≤ δ_ij) over the other agents and the obstacles
//!   ([`avoidance`]; the paper's R_avoid is the team's sum of these).
//!
//! The paper numbers eq. 3 and 4; r_navi and R_avoid are defined in the text after them. The
//! paper's α = 5 and β = 10 (§IV-C.3) with none of the variants below is
//! [`RewardConfig::paper`]; relform's default is α = 2, β = 10 with all five of them
//! ([`RewardConfig::default`]).
//!
//! Variants, each a `reward.*` key (ours; [`RewardParts::form`] and [`RewardParts::navi`]
//! always report the paper's r_form and r_navi):
//!
//! - `cruise_fraction` f: the navigation term pays α·p(x) with p(x) = x up to x = v_c·Δt and
//!   2·v_c·Δt − x beyond it, v_c = f·v_max, so progress pays most at cruise speed;
//! - `formation_penalty = "root_normalized_error"`: the formation term pays −√(E/G) instead of
//!   −E/G;
//! - `formation_credit = "own_slot"`: agent i's formation term measures n·e_i/G instead of E/G,
//!   e_i = ‖p_i − s_i‖² its squared distance to its slot s_i in eq. 2's best fit, n the active
//!   agents: Σ e_i = E, so the team's mean of n·e_i/G is E/G;
//! - `navigation_credit = "own_move"`: agent i's navigation term measures its own move
//!   (c_i^t − c_i^{t−1})·u instead of r_navi ([`own_move`]), u the unit vector from the centroid
//!   toward the destination as the step starts: the team's mean is the centroid's move along u;
//! - `clearance` c_ij: r_avoid,i counts the bodies with gap_ij ≤ δ_ij + c_ij, so passing closer
//!   than the clearance costs what a collision does ([`RewardParts::avoid`] is then this count;
//!   the collisions that statistics report stay those within δ_ij).
//!
//! The leader-follower task (`scenario.task = "leader_follower"`, the paper's RL baseline of
//! §IV-C.2) pays each follower for tracking its target, its fitted slot carried by the virtual
//! leader: r_i = −d_i²/G(q) + α·(d_i^{t−1} − d_i^t) + β·r_avoid,i, d_i the distance to the
//! target.

use crate::config::{FormationCredit, FormationPenalty, RewardConfig, VehicleConfig};

/// The reward of one agent in one step, by component (paper eq. 3).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct RewardParts {
    /// r_form = −E/G.
    pub form: f32,
    /// r_navi = D^{t−1} − D^t, m.
    pub navi: f32,
    /// r_avoid = −(bodies within margin plus `reward.clearance` this step): the paper's
    /// −(collisions this step) at clearance 0.
    pub avoid: f32,
    /// What the agent learns from: r_form + α r_navi + β r_avoid in the formation task (r_navi
    /// paid most at `reward.cruise_fraction` of v_max and credited as `reward.navigation_credit` says, r_form
    /// as `reward.formation_penalty` and `reward.formation_credit` shape it), the tracking
    /// reward in the leader-follower task (module docs).
    pub total: f32,
}

/// The reward of a scenario: its weights and variants, resolved once from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reward {
    alpha: f32,
    beta: f32,
    /// v_c·Δt, m: one decision step's progress at cruise speed; ∞ without a cruise speed.
    cruise_step: f32,
    penalty: FormationPenalty,
    credit: FormationCredit,
}

impl Reward {
    /// The reward `config` describes, for `vehicle`'s speed limit and decision step.
    pub fn new(config: &RewardConfig, vehicle: &VehicleConfig) -> Self {
        Reward {
            alpha: config.alpha,
            beta: config.beta,
            cruise_step: config.cruise_fraction * vehicle.v_max * vehicle.dt,
            penalty: config.formation_penalty,
            credit: config.formation_credit,
        }
    }

    /// The formation term of one step for the whole team, from E (`error`, m²), G(q)
    /// (`scale`, m²), the active agents' parts of E in index order (`shares`, read only with
    /// `reward.formation_credit = "own_slot"`) and the number of active agents. The team's pay
    /// is computed here, once a step: with the root penalty, one square root per step.
    pub fn team_formation<'a>(
        &self,
        error: f64,
        scale: f64,
        shares: &'a [f64],
        active_agents: usize,
    ) -> TeamFormation<'a> {
        let normalized_error = error / scale;
        TeamFormation {
            r_form: -normalized_error as f32,
            team_pay: paid_formation(self.penalty, normalized_error),
            shares,
            active_agents: active_agents as f64,
            scale,
            penalty: self.penalty,
            credit: self.credit,
        }
    }

    /// An agent's total in the formation task: its formation term `formation_pay`
    /// ([`TeamFormation::pay`]), its progress r_navi (or its own move along the team's way,
    /// where `own_move` is given) paid as `reward.cruise_fraction` says, and its r_avoid.
    pub fn formation_task_total(
        &self,
        formation_pay: f32,
        progress: f32,
        own_move: Option<f32>,
        avoid: f32,
    ) -> f32 {
        let credited = own_move.unwrap_or(progress);
        formation_pay + self.alpha * paid_progress(credited, self.cruise_step) + self.beta * avoid
    }

    /// A follower's total in the leader-follower task: −d²/G + α·progress + β·r_avoid, from its
    /// distance d to its target (m), its progress toward it this step (m), G(q) of the whole
    /// team (m²) and its r_avoid.
    pub fn leader_follower_total(
        &self,
        distance_to_target: f32,
        progress_to_target: f32,
        team_scale: f32,
        avoid: f32,
    ) -> f32 {
        -distance_to_target * distance_to_target / team_scale
            + self.alpha * progress_to_target
            + self.beta * avoid
    }
}

/// The formation term of one step, computed once for the team ([`Reward::team_formation`]).
#[derive(Debug, Clone, Copy)]
pub struct TeamFormation<'a> {
    /// r_form = −E/G (eq. 4), what every active agent reports.
    pub r_form: f32,
    /// What the formation term pays the team: −E/G, or −√(E/G) with the root penalty.
    team_pay: f32,
    shares: &'a [f64],
    active_agents: f64,
    scale: f64,
    penalty: FormationPenalty,
    credit: FormationCredit,
}

impl TeamFormation<'_> {
    /// The formation term of the `k`-th active agent (counted in index order): the team's pay,
    /// or with `reward.formation_credit = "own_slot"` the pay for n·e_k/G.
    pub fn pay(&self, k: usize) -> f32 {
        match self.credit {
            FormationCredit::Team => self.team_pay,
            FormationCredit::OwnSlot => paid_formation(
                self.penalty,
                self.active_agents * self.shares[k] / self.scale,
            ),
        }
    }
}

/// r_navi = D^{t−1} − D^t: how much nearer a step brought its goal, m (negative when it went
/// away).
pub fn progress(distance_before: f32, distance_now: f32) -> f32 {
    distance_before - distance_now
}

/// r_avoid = −(bodies within margin plus clearance this step), the paper's −(collisions) at
/// clearance 0.
pub fn avoidance(within_clearance: u32) -> f32 {
    -(within_clearance as f32)
}

/// An agent's own move along the team's way, (c^t − c^{t−1})·u, m: `now` and `before` its body
/// centre after and before the step, `way` the unit vector u from the team's centroid toward
/// the destination as the step started.
pub fn own_move(now: [f32; 2], before: [f32; 2], way: [f32; 2]) -> f32 {
    (now[0] - before[0]) * way[0] + (now[1] - before[1]) * way[1]
}

/// The progress the navigation term pays for (`reward.cruise_fraction`): r_navi up to one step at
/// cruise speed, then as much less as it exceeds it, so the pay peaks at cruise speed.
fn paid_progress(navi: f32, cruise_step: f32) -> f32 {
    if navi <= cruise_step {
        navi
    } else {
        2.0 * cruise_step - navi
    }
}

/// What the formation term pays for a normalized error x (`reward.formation_penalty`): −x or
/// −√x.
fn paid_formation(penalty: FormationPenalty, x: f64) -> f32 {
    match penalty {
        FormationPenalty::NormalizedError => -x as f32,
        FormationPenalty::RootNormalizedError => -x.sqrt() as f32,
    }
}

#[cfg(test)]
mod tests {
    //! Every expected value is worked out by hand beside its test, from the formulas of the
    //! module docs; the inputs are chosen so that the arithmetic is exact in binary floating
    //! point, and the comparisons are exact.

    use super::*;

    /// The paper's weights (α = 5, β = 10), v_max = 1 m/s, decision steps of 0.5 s, and the
    /// given variants.
    fn sut(cruise_fraction: f32, penalty: FormationPenalty, credit: FormationCredit) -> Reward {
        let config = RewardConfig {
            alpha: 5.0,
            beta: 10.0,
            cruise_fraction,
            formation_penalty: penalty,
            formation_credit: credit,
            ..RewardConfig::paper()
        };
        let vehicle = VehicleConfig {
            v_max: 1.0,
            dt: 0.5,
            ..VehicleConfig::default()
        };
        Reward::new(&config, &vehicle)
    }

    fn paper() -> Reward {
        sut(
            f32::INFINITY,
            FormationPenalty::NormalizedError,
            FormationCredit::Team,
        )
    }

    #[test]
    fn the_formation_term_is_minus_the_error_over_the_formation_scale() {
        // E = 1 m², G = 4 m² (a square of side √2: its diagonal² = 4): r_form = −1/4.
        let team = paper().team_formation(1.0, 4.0, &[], 4);
        assert_eq!(team.r_form, -0.25);
        assert_eq!(team.pay(0), -0.25);
        assert_eq!(team.pay(3), -0.25, "every agent is paid the team's term");
    }

    #[test]
    fn the_root_penalty_pays_minus_the_root_and_still_reports_r_form() {
        // E/G = 1/4: −√(1/4) = −1/2; r_form stays −1/4.
        let sut = sut(
            f32::INFINITY,
            FormationPenalty::RootNormalizedError,
            FormationCredit::Team,
        );
        let team = sut.team_formation(1.0, 4.0, &[], 4);
        assert_eq!(team.pay(2), -0.5);
        assert_eq!(team.r_form, -0.25);
    }

    #[test]
    fn own_slot_credit_pays_each_agent_n_times_its_share_over_g() {
        // n = 4, G = 4, shares e = (0.25, 0.5, 0, 0.25) with Σ e = E = 1:
        // n·e/G = (0.25, 0.5, 0, 0.25), paid as their negatives; r_form = −E/G = −0.25.
        let shares = [0.25, 0.5, 0.0, 0.25];
        let linear = sut(
            f32::INFINITY,
            FormationPenalty::NormalizedError,
            FormationCredit::OwnSlot,
        );
        let team = linear.team_formation(1.0, 4.0, &shares, 4);
        let pays: Vec<f32> = (0..4).map(|k| team.pay(k)).collect();
        assert_eq!(pays, [-0.25, -0.5, 0.0, -0.25]);
        assert_eq!(team.r_form, -0.25);
        // The team's mean of the linear shares is −E/G: (−0.25 − 0.5 − 0 − 0.25)/4 = −0.25.
        assert_eq!(pays.iter().sum::<f32>() / 4.0, team.r_form);

        // With the root penalty: −√0.25 = −0.5, −√0.5 = −0.70710677 (f32 of 1/√2), −√0 = 0.
        let root = sut(
            f32::INFINITY,
            FormationPenalty::RootNormalizedError,
            FormationCredit::OwnSlot,
        );
        let team = root.team_formation(1.0, 4.0, &shares, 4);
        assert_eq!(team.pay(0), -0.5);
        assert_eq!(team.pay(1), -std::f32::consts::FRAC_1_SQRT_2);
        assert_eq!(team.pay(2), 0.0);
    }

    #[test]
    fn progress_is_the_distance_gained() {
        // D^{t−1} = 10 m, D^t = 9.25 m: 0.75 m of progress; going back 0.5 m is −0.5.
        assert_eq!(progress(10.0, 9.25), 0.75);
        assert_eq!(progress(9.25, 9.75), -0.5);
    }

    #[test]
    fn avoidance_counts_one_penalty_per_collision() {
        assert_eq!(avoidance(0), 0.0);
        assert_eq!(avoidance(3), -3.0);
    }

    #[test]
    fn the_total_weights_the_terms_as_equation_three_says() {
        // r = r_form + α·r_navi + β·r_avoid = −0.25 + 5·0.75 + 10·(−1) = −6.5.
        assert_eq!(paper().formation_task_total(-0.25, 0.75, None, -1.0), -6.5);
        // No cruise speed: fast progress is paid in full, 5·2 = 10.
        assert_eq!(paper().formation_task_total(0.0, 2.0, None, 0.0), 10.0);
    }

    #[test]
    fn cruise_speed_pays_most_at_one_cruise_step_and_as_much_less_beyond() {
        // v_c = 0.5 · 1 m/s, Δt = 0.5 s: a cruise step is 0.25 m.
        let sut = sut(
            0.5,
            FormationPenalty::NormalizedError,
            FormationCredit::Team,
        );
        // Below: paid as it is, 5·0.125 = 0.625. At: 5·0.25 = 1.25.
        assert_eq!(sut.formation_task_total(0.0, 0.125, None, 0.0), 0.625);
        assert_eq!(sut.formation_task_total(0.0, 0.25, None, 0.0), 1.25);
        // Beyond: 2·0.25 − 0.375 = 0.125 → 0.625, the same as as much below cruise.
        assert_eq!(sut.formation_task_total(0.0, 0.375, None, 0.0), 0.625);
        // Backward progress is paid as it is: 5·(−0.25) = −1.25.
        assert_eq!(sut.formation_task_total(0.0, -0.25, None, 0.0), -1.25);
    }

    #[test]
    fn the_cruise_speed_is_the_fraction_of_the_vehicles_speed_limit() {
        // A car's limits: v_max = 0.25 m/s, Δt = 2 s; f = 0.5 puts v_c at 0.125 m/s, a cruise
        // step of 0.25 m as above: at it 5·0.25 = 1.25, beyond it (0.375 m) 5·0.125 = 0.625.
        let config = RewardConfig {
            cruise_fraction: 0.5,
            ..RewardConfig::paper()
        };
        let car = VehicleConfig {
            v_max: 0.25,
            dt: 2.0,
            ..VehicleConfig::default()
        };
        let sut = Reward::new(&config, &car);
        assert_eq!(sut.formation_task_total(0.0, 0.25, None, 0.0), 1.25);
        assert_eq!(sut.formation_task_total(0.0, 0.375, None, 0.0), 0.625);
    }

    #[test]
    fn own_move_is_the_move_projected_on_the_teams_way() {
        // Moved (0.5, 1) with u = (0.6, 0.8): 0.3 + 0.8 = 1.1 (in f32: 0.3 and 0.8 are not
        // exact, so compare with the same two products summed).
        let moved = own_move([2.5, 3.0], [2.0, 2.0], [0.6, 0.8]);
        assert_eq!(moved, 0.5f32 * 0.6 + 1.0f32 * 0.8);
        assert!((moved - 1.1).abs() < 1e-6);
        // Sideways to u = (1, 0): nothing.
        assert_eq!(own_move([1.0, 4.0], [1.0, 2.0], [1.0, 0.0]), 0.0);
    }

    #[test]
    fn own_move_credit_replaces_the_progress_in_the_total() {
        // r_navi = 0.75 is ignored for an own move of 0.5: 5·0.5 = 2.5.
        assert_eq!(paper().formation_task_total(0.0, 0.75, Some(0.5), 0.0), 2.5);
        // The cruise shaping applies to the own move: cruise step 0.25, 2·0.25 − 0.5 = 0 → 0.
        let cruise = sut(
            0.5,
            FormationPenalty::NormalizedError,
            FormationCredit::Team,
        );
        assert_eq!(cruise.formation_task_total(0.0, 0.75, Some(0.5), 0.0), 0.0);
    }

    #[test]
    fn a_follower_pays_for_its_squared_distance_to_target_and_is_paid_for_closing_it() {
        // d = 1 m, G = 4 m², progress 0.5 m, one collision:
        // −1²/4 + 5·0.5 + 10·(−1) = −0.25 + 2.5 − 10 = −7.75.
        assert_eq!(paper().leader_follower_total(1.0, 0.5, 4.0, -1.0), -7.75);
        // On target and still: 0 (−0 counts as 0).
        assert_eq!(paper().leader_follower_total(0.0, 0.0, 4.0, 0.0), 0.0);
    }
}
