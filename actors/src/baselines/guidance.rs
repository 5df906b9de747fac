//! What the classic baselines aim at: the paper's priority scheme (§IV-C.2) and the
//! stream-function path planner around the nearest circle.
//!
//! Each decision, for every active agent and with the world's global information:
//!
//! 1. **Avoid** when the gap between the agent's bounding circle and the nearest obstacle or
//!    other agent is under [`Thresholds::avoid_within_s`] of travel at v_max. The reference path
//!    is the streamline, from the agent, of the potential flow around that one circle (inflated
//!    by the agent's radius and [`Thresholds::clearance_s`] of travel at v_max) in a uniform
//!    stream toward where the agent was going (after Wang et al. 2014, the paper's stream-based
//!    planner). With the stream along the x axis of the
//!    circle's frame and ζ the position in that frame, the complex velocity is
//!    W(ζ) = 1 − a²/ζ² + iΓ/ζ (u − iv = W): the cylinder of radius a is a streamline, and the
//!    circulation Γ = ±[`Thresholds::circulation`]·a, signed by the side the agent is on, moves
//!    the front stagnation point away so that an agent heading straight at the circle is still
//!    sent around it, on its own side. Inside the inflated circle the direction is straight out.
//! 2. **Form** otherwise, unless the team is formed: each agent's reference is its slot of the
//!    ideal formation fitted onto the current positions (eq. 2's best rotation, translation and
//!    assignment), held still.
//! 3. **Navigate** when the team is formed: the slots move toward the destination at
//!    [`Thresholds::cruise`] of v_max. The team is formed once E/G < [`Thresholds::formed`] and
//!    stays so until E/G > [`Thresholds::unformed`] (hysteresis, so one noisy step does not stop
//!    the team).
//!
//! Navigation only starts once the formation has converged and no obstacle is near, as the
//! paper describes its MPC and fuzzy baselines.

use sim::World;
use sim::formation::centroid;
use sim::kinematics::length;

/// The priority scheme's thresholds (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thresholds {
    /// Avoidance takes over below the gap to the nearest circle that v_max covers in this
    /// time, s. (default 0.8: 0.8 m in MPE, 0.29 m for MVE's cars, under the 0.49 m between
    /// two cars of the 0.8 m triangle; our choice. Distances as times at v_max, so that one
    /// value serves every vehicle: in metres, the particle world's 0.8 m held the cars in
    /// avoidance of each other for good.)
    pub avoid_within_s: f32,
    /// Extra radius around an obstacle the streamlines keep, as the time v_max covers it, s.
    /// (default 0.25: 0.25 m in MPE; our choice.)
    pub clearance_s: f32,
    /// Circulation of the flow, in units of the inflated radius. (default 1: the far side
    /// flows 3× and the near side 1× the stream speed at the circle; our choice.)
    pub circulation: f32,
    /// E/G under which the team counts as formed. (default 0.02, our choice.)
    pub formed: f64,
    /// E/G over which a formed team forms again. (default 0.05, the E/G under which a trained
    /// policy counts as converged at curriculum level 3.)
    pub unformed: f64,
    /// Speed of the slots in navigation and along streamlines, a fraction of v_max.
    /// (default 0.9, our choice, as the leader-follower task's leader: room to catch up with a
    /// slot, and time to arrive within an MPE episode.)
    pub cruise: f32,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            avoid_within_s: 0.8,
            clearance_s: 0.25,
            circulation: 1.0,
            formed: 0.02,
            unformed: 0.05,
            cruise: 0.9,
        }
    }
}

/// One agent's reference for the coming steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// Where the agent's centre should be after 1, 2, … decision steps.
    pub points: Vec<[f32; 2]>,
    /// Gap to the nearest obstacle or other agent, m (∞ when there is none).
    pub hazard_gap: f32,
}

/// The priority scheme's state over an episode: whether the team counts as formed.
#[derive(Debug, Clone)]
pub struct Guidance {
    pub thresholds: Thresholds,
    formed: bool,
}

/// A circle to keep away from: its centre and radius inflated by the agent's own.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Hazard {
    centre: [f32; 2],
    radius: f32,
    gap: f32,
}

impl Guidance {
    pub fn new(thresholds: Thresholds) -> Self {
        Guidance {
            thresholds,
            formed: false,
        }
    }

    /// A new episode starts unformed.
    pub fn reset(&mut self) {
        self.formed = false;
    }

    /// Every agent's reference over `horizon` decision steps (`None` for absent agents).
    pub fn plan(&mut self, world: &World, horizon: usize) -> Vec<Option<Reference>> {
        let th = self.thresholds;
        let e_over_g = world.normalized_formation_error();
        if e_over_g < th.formed {
            self.formed = true;
        } else if e_over_g > th.unformed {
            self.formed = false;
        }
        let agents: Vec<usize> = (0..world.agents())
            .filter(|&i| world.is_active(i))
            .collect();
        let mut plans = vec![None; world.agents()];
        let positions = world.active_positions();
        let Some(ideal) = world.ideal() else {
            return plans;
        };
        let fit = ideal.fit(&positions, world.params().error_options);
        let c = centroid(&positions);
        let goal = world.destination();
        let heading = unit([goal[0] - c[0] as f32, goal[1] - c[1] as f32]);
        let params = world.params();
        let dt = params.kinematics.dt;
        let v_max = params.kinematics.v_max;
        let speed = th.cruise * v_max;
        let (avoid_gap, clearance) = (th.avoid_within_s * v_max, th.clearance_s * v_max);
        for (k, &i) in agents.iter().enumerate() {
            let slot = [fit.slots[k][0] as f32, fit.slots[k][1] as f32];
            // Form: the slot, held; navigate: the slot moving toward the destination.
            let mut points: Vec<[f32; 2]> = (1..=horizon)
                .map(|step| {
                    let s = if self.formed {
                        step as f32 * dt * speed
                    } else {
                        0.0
                    };
                    [slot[0] + s * heading[0], slot[1] + s * heading[1]]
                })
                .collect();
            let hazard = nearest_hazard(world, i, clearance);
            let hazard_gap = hazard.map_or(f32::INFINITY, |h| h.gap);
            // Avoid: the streamline from the agent, toward where it was going.
            if let Some(h) = hazard.filter(|h| h.gap < avoid_gap) {
                let me = world.centre(i);
                let aim = points.last().copied().unwrap_or(goal);
                let mut stream = unit([aim[0] - me[0], aim[1] - me[1]]);
                if stream == [0.0, 0.0] {
                    stream = heading;
                }
                let mut x = me;
                for p in &mut points {
                    let d = flow_direction(x, &h, stream, th.circulation);
                    x = [x[0] + dt * speed * d[0], x[1] + dt * speed * d[1]];
                    *p = x;
                }
            }
            plans[i] = Some(Reference { points, hazard_gap });
        }
        plans
    }
}

/// The nearest obstacle or other active agent to agent `i`, as a circle inflated by agent i's
/// bounding radius and `clearance`; its gap is measured between the bounding circles.
fn nearest_hazard(world: &World, i: usize, clearance: f32) -> Option<Hazard> {
    let me = world.centre(i);
    let own = world.params().bounding_radius;
    let others = (0..world.agents())
        .filter(|&j| j != i && world.is_active(j))
        .map(|j| (world.centre(j), own));
    let obstacles = world.obstacles().iter().map(|c| (c.centre, c.radius));
    obstacles
        .chain(others)
        .map(|(centre, radius)| Hazard {
            centre,
            radius: radius + own + clearance,
            gap: length(centre[0] - me[0], centre[1] - me[1]) - radius - own,
        })
        .min_by(|a, b| a.gap.total_cmp(&b.gap))
}

/// The unit direction of the potential flow at `x` around `hazard` in a unit stream along
/// `stream` (module docs).
fn flow_direction(x: [f32; 2], hazard: &Hazard, stream: [f32; 2], circulation: f32) -> [f32; 2] {
    let rel = [x[0] - hazard.centre[0], x[1] - hazard.centre[1]];
    let a = hazard.radius;
    // ζ in the circle's frame, stream along +x.
    let (zx, zy) = (
        rel[0] * stream[0] + rel[1] * stream[1],
        rel[1] * stream[0] - rel[0] * stream[1],
    );
    let r2 = zx * zx + zy * zy;
    if r2 < a * a {
        return unit(rel);
    }
    let gamma = if zy >= 0.0 {
        circulation * a
    } else {
        -circulation * a
    };
    let a2 = a * a;
    let w_re = 1.0 - a2 * (zx * zx - zy * zy) / (r2 * r2) + gamma * zy / r2;
    let w_im = 2.0 * a2 * zx * zy / (r2 * r2) + gamma * zx / r2;
    let (u, v) = (w_re, -w_im);
    unit([u * stream[0] - v * stream[1], u * stream[1] + v * stream[0]])
}

/// `v / |v|`, or zero for a zero vector.
fn unit(v: [f32; 2]) -> [f32; 2] {
    let n = length(v[0], v[1]);
    if n > 0.0 {
        [v[0] / n, v[1] / n]
    } else {
        [0.0, 0.0]
    }
}

/// The bearing and range of `target` from agent `i`, in the agent's frame (bearing in
/// (−π, π], positive to the left).
pub fn bearing_and_range(world: &World, i: usize, target: [f32; 2]) -> (f32, f32) {
    let me = world.centre(i);
    let (dx, dy) = (target[0] - me[0], target[1] - me[1]);
    let theta = world.vehicle(i).theta;
    let bearing = sim::kinematics::wrap_angle(dy.atan2(dx) - theta);
    (bearing, length(dx, dy))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hazard() -> Hazard {
        Hazard {
            centre: [0.0, 0.0],
            radius: 1.0,
            gap: 0.0,
        }
    }

    /// Three cars of MVE (v_max 0.361 m/s) formed in their 0.8 m triangle, nothing else in the
    /// room: the 0.49 m between two cars is no hazard at the cars' speed, so every car's
    /// reference is its slot moving toward the destination, not a streamline around a
    /// teammate (with the particle world's 0.8 m, the cars avoided each other for good).
    #[test]
    fn a_formed_car_team_navigates_rather_than_avoiding_its_members() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/mve-3-triangle.toml"
        ))
        .unwrap();
        let config = sim::SimConfig::from_toml_str(&text, "mve").unwrap();
        let params = std::sync::Arc::new(sim::WorldParams::new(config).unwrap());
        let (dt, v_max) = (params.kinematics.dt, params.kinematics.v_max);
        let mut world = World::new(params, 0, 3).unwrap();
        let circumradius = 0.8 / 3f32.sqrt();
        let cars: Vec<_> = [90f32, 210.0, 330.0]
            .iter()
            .map(|a| sim::kinematics::VehicleState {
                x: circumradius * a.to_radians().cos(),
                y: circumradius * a.to_radians().sin(),
                ..Default::default()
            })
            .collect();
        world.place(&cars, &[], [4.5, 0.0]).unwrap();
        let mut guidance = Guidance::new(Thresholds::default());
        let plans = guidance.plan(&world, 3);
        let step = Thresholds::default().cruise * v_max * dt;
        for (i, plan) in plans.iter().enumerate() {
            let plan = plan.as_ref().unwrap();
            assert!(
                (plan.hazard_gap - 0.49).abs() < 0.01,
                "car {i}: {}",
                plan.hazard_gap
            );
            let me = world.centre(i);
            for (k, p) in plan.points.iter().enumerate() {
                let ahead = (k + 1) as f32 * step;
                assert!(
                    (p[0] - me[0] - ahead).abs() < 1e-3 && (p[1] - me[1]).abs() < 1e-3,
                    "car {i}, step {k}: {p:?} from {me:?}"
                );
            }
        }
    }

    /// The flow of a cylinder in a uniform stream (no circulation) against the textbook field
    /// u = 1 − a²cos2θ/r², v = −a²sin2θ/r² at a few points, in a rotated stream.
    #[test]
    fn without_circulation_the_flow_is_the_cylinders() {
        let h = hazard();
        for (x, stream) in [
            ([-3.0f32, 0.5f32], [1.0f32, 0.0f32]),
            ([2.0, 2.0], [1.0, 0.0]),
            ([0.3, -1.7], [0.0, 1.0]),
        ] {
            // Textbook field in the stream's frame.
            let (zx, zy) = (
                x[0] * stream[0] + x[1] * stream[1],
                x[1] * stream[0] - x[0] * stream[1],
            );
            let (r2, th) = (zx * zx + zy * zy, zy.atan2(zx));
            let (u, v) = (1.0 - (2.0 * th).cos() / r2, -(2.0 * th).sin() / r2);
            let expected = unit([u * stream[0] - v * stream[1], u * stream[1] + v * stream[0]]);
            let got = flow_direction(x, &h, stream, 0.0);
            assert!(
                (got[0] - expected[0]).abs() < 1e-5 && (got[1] - expected[1]).abs() < 1e-5,
                "{x:?}: {got:?} vs {expected:?}"
            );
        }
    }

    /// On the circle the flow is tangent (the cylinder is a streamline), and a streamline from
    /// straight upstream, slightly to one side, passes on that side and never enters the circle.
    #[test]
    fn streamlines_go_around_the_circle_on_the_agents_side() {
        let h = hazard();
        for k in 0..16 {
            let t = k as f32 * std::f32::consts::TAU / 16.0 + 0.1;
            let x = [1.0001 * t.cos(), 1.0001 * t.sin()];
            let d = flow_direction(x, &h, [1.0, 0.0], 1.0);
            assert!(
                (d[0] * t.cos() + d[1] * t.sin()).abs() < 1e-2,
                "θ {t}: {d:?}"
            );
        }
        for side in [1.0f32, -1.0] {
            let mut x = [-4.0, side * 0.01];
            let mut closest = f32::INFINITY;
            for _ in 0..2000 {
                let d = flow_direction(x, &h, [1.0, 0.0], 1.0);
                x = [x[0] + 0.005 * d[0], x[1] + 0.005 * d[1]];
                closest = closest.min(length(x[0], x[1]));
                if (0.0..0.5).contains(&x[0]) {
                    assert!(x[1] * side > 1.0, "side {side}: passes at {x:?}");
                }
            }
            assert!(closest >= 0.999, "side {side}: came within {closest}");
            assert!(x[0] > 3.0, "side {side}: the streamline got past, at {x:?}");
        }
    }
}
