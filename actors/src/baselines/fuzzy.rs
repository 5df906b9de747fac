//! The fuzzy-control baseline (paper §IV-C.2, after Naranjo et al. 2008): a Mamdani controller
//! for speed and turn that steers each agent to a point one lookahead ahead on the reference of
//! the priority scheme ([`super::guidance`]).
//!
//! Inputs, per agent: the **bearing** β of the point in the agent's frame (rad, positive to the
//! left), its **distance** ρ (m) and the **gap** to the nearest obstacle or other agent (m).
//! Outputs: **turn** in [−1, 1] and **speed** in [0, 1], fractions of the limits. Inference is
//! Mamdani's: a rule fires with the minimum of its antecedents' memberships, clips its
//! consequent's set at that strength, the clipped sets of each output are joined by maximum,
//! and the output is the centroid of the union, over a 201-point grid.
//!
//! Membership functions (trapezoids (a, b, c, d): 0 at a, 1 from b to c, 0 at d; a triangle has
//! b = c):
//!
//! | variable | set | a | b | c | d |
//! |---|---|---|---|---|---|
//! | β | right-big | −π | −π | −1.0 | −0.35 |
//! | β | right | −1.0 | −0.35 | −0.35 | 0 |
//! | β | ahead | −0.35 | 0 | 0 | 0.35 |
//! | β | left | 0 | 0.35 | 0.35 | 1.0 |
//! | β | left-big | 0.35 | 1.0 | π | π |
//! | ρ | near | 0 | 0 | 0.1 | 0.4 |
//! | ρ | mid | 0.1 | 0.4 | 0.4 | 1.0 |
//! | ρ | far | 0.4 | 1.0 | ∞ | ∞ |
//! | gap | close | 0 | 0 | 0.2 | 0.6 |
//! | gap | clear | 0.2 | 0.6 | ∞ | ∞ |
//! | turn | hard right / right / none / left / hard left | triangles of half-width 0.6 at −1, −0.4, 0, 0.4, 1 | | | |
//! | speed | stop / slow / medium / fast | triangles of half-width 0.3 at 0, 0.3, 0.6, 1 (stop and fast shouldered) | | | |
//!
//! Rules ([`TURN_RULES`], [`SPEED_RULES`]): the turn follows the bearing (right-big → hard
//! right … left-big → hard left). The speed: a point well to the side → stop (turn in place);
//! near → stop; ahead and far → fast, medium when an obstacle is close; ahead at mid distance →
//! medium, slow when close; slightly to a side → medium when far, slow at mid distance.

use sim::{Controller, World};

use super::guidance::{Guidance, Thresholds, bearing_and_range};
use super::quantizer::Quantizer;

/// A trapezoidal membership function (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Trapezoid([f32; 4]);

impl Trapezoid {
    const fn triangle(a: f32, b: f32, c: f32) -> Self {
        Trapezoid([a, b, b, c])
    }

    fn membership(&self, x: f32) -> f32 {
        let [a, b, c, d] = self.0;
        if x < b {
            if b > a {
                ((x - a) / (b - a)).clamp(0.0, 1.0)
            } else {
                (x >= a) as u8 as f32
            }
        } else if x <= c {
            1.0
        } else if d > c {
            ((d - x) / (d - c)).clamp(0.0, 1.0)
        } else {
            0.0
        }
    }
}

const PI: f32 = std::f32::consts::PI;
const INF: f32 = f32::INFINITY;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bearing {
    RightBig,
    Right,
    Ahead,
    Left,
    LeftBig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Distance {
    Near,
    Mid,
    Far,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Gap {
    Close,
    Clear,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Turn {
    HardRight,
    Right,
    None,
    Left,
    HardLeft,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Speed {
    Stop,
    Slow,
    Medium,
    Fast,
}

fn bearing_set(b: Bearing) -> Trapezoid {
    match b {
        Bearing::RightBig => Trapezoid([-PI, -PI, -1.0, -0.35]),
        Bearing::Right => Trapezoid::triangle(-1.0, -0.35, 0.0),
        Bearing::Ahead => Trapezoid::triangle(-0.35, 0.0, 0.35),
        Bearing::Left => Trapezoid::triangle(0.0, 0.35, 1.0),
        Bearing::LeftBig => Trapezoid([0.35, 1.0, PI, PI]),
    }
}

fn distance_set(d: Distance) -> Trapezoid {
    match d {
        Distance::Near => Trapezoid([0.0, 0.0, 0.1, 0.4]),
        Distance::Mid => Trapezoid::triangle(0.1, 0.4, 1.0),
        Distance::Far => Trapezoid([0.4, 1.0, INF, INF]),
    }
}

fn gap_set(g: Gap) -> Trapezoid {
    match g {
        Gap::Close => Trapezoid([0.0, 0.0, 0.2, 0.6]),
        Gap::Clear => Trapezoid([0.2, 0.6, INF, INF]),
    }
}

fn turn_set(t: Turn) -> Trapezoid {
    let centre = match t {
        Turn::HardRight => -1.0,
        Turn::Right => -0.4,
        Turn::None => 0.0,
        Turn::Left => 0.4,
        Turn::HardLeft => 1.0,
    };
    Trapezoid::triangle(centre - 0.6, centre, centre + 0.6)
}

fn speed_set(s: Speed) -> Trapezoid {
    match s {
        Speed::Stop => Trapezoid([-0.3, 0.0, 0.0, 0.3]),
        Speed::Slow => Trapezoid::triangle(0.0, 0.3, 0.6),
        Speed::Medium => Trapezoid::triangle(0.3, 0.6, 0.9),
        Speed::Fast => Trapezoid([0.7, 1.0, 1.0, 1.3]),
    }
}

/// Turn rules: bearing → turn.
const TURN_RULES: [(Bearing, Turn); 5] = [
    (Bearing::RightBig, Turn::HardRight),
    (Bearing::Right, Turn::Right),
    (Bearing::Ahead, Turn::None),
    (Bearing::Left, Turn::Left),
    (Bearing::LeftBig, Turn::HardLeft),
];

/// A speed rule: if the bearing is any of `bearings` and the distance and gap are as given
/// (`None` matches any value), then `speed`.
struct SpeedRule {
    bearings: &'static [Bearing],
    distance: Option<Distance>,
    gap: Option<Gap>,
    speed: Speed,
}

const fn rule(
    bearings: &'static [Bearing],
    distance: Option<Distance>,
    gap: Option<Gap>,
    speed: Speed,
) -> SpeedRule {
    SpeedRule {
        bearings,
        distance,
        gap,
        speed,
    }
}

const SIDE: &[Bearing] = &[Bearing::Right, Bearing::Left];
const AHEAD: &[Bearing] = &[Bearing::Ahead];
const FAR: Option<Distance> = Some(Distance::Far);
const MID: Option<Distance> = Some(Distance::Mid);
const CLOSE: Option<Gap> = Some(Gap::Close);
const CLEAR: Option<Gap> = Some(Gap::Clear);

/// The speed rules (module docs).
const SPEED_RULES: [SpeedRule; 10] = [
    rule(
        &[Bearing::RightBig, Bearing::LeftBig],
        None,
        None,
        Speed::Stop,
    ),
    rule(
        &[Bearing::Right, Bearing::Ahead, Bearing::Left],
        Some(Distance::Near),
        None,
        Speed::Stop,
    ),
    rule(AHEAD, FAR, CLEAR, Speed::Fast),
    rule(AHEAD, FAR, CLOSE, Speed::Medium),
    rule(AHEAD, MID, CLEAR, Speed::Medium),
    rule(AHEAD, MID, CLOSE, Speed::Slow),
    rule(SIDE, FAR, CLEAR, Speed::Medium),
    rule(SIDE, FAR, CLOSE, Speed::Slow),
    rule(SIDE, MID, CLEAR, Speed::Slow),
    rule(SIDE, MID, CLOSE, Speed::Stop),
];

/// Points of the output universes' grids.
const GRID: usize = 201;

/// The centroid of the union of `sets` clipped at their strengths, over [lo, hi].
fn centroid(fired: &[(Trapezoid, f32)], lo: f32, hi: f32) -> f32 {
    let (mut num, mut den) = (0.0, 0.0);
    for k in 0..GRID {
        let x = lo + (hi - lo) * k as f32 / (GRID - 1) as f32;
        let mu = fired
            .iter()
            .map(|(set, strength)| set.membership(x).min(*strength))
            .fold(0.0, f32::max);
        num += mu * x;
        den += mu;
    }
    if den > 0.0 { num / den } else { 0.0 }
}

/// (turn, speed) for bearing `b`, distance `rho` and obstacle gap `gap` (module docs).
fn infer(b: f32, rho: f32, gap: f32) -> (f32, f32) {
    let mu_b = |s: Bearing| bearing_set(s).membership(b);
    let turns: Vec<(Trapezoid, f32)> = TURN_RULES
        .iter()
        .map(|&(bs, t)| (turn_set(t), mu_b(bs)))
        .collect();
    let speeds: Vec<(Trapezoid, f32)> = SPEED_RULES
        .iter()
        .map(|r| {
            let mu = r.bearings.iter().map(|&bs| mu_b(bs)).fold(0.0, f32::max);
            let mu_d = r.distance.map_or(1.0, |d| distance_set(d).membership(rho));
            let mu_g = r.gap.map_or(1.0, |g| gap_set(g).membership(gap));
            (speed_set(r.speed), mu.min(mu_d).min(mu_g))
        })
        .collect();
    (centroid(&turns, -1.0, 1.0), centroid(&speeds, 0.0, 1.0))
}

/// How far ahead on the reference an agent steers by default, s (our choice: one second, the
/// MPC's horizon in MPE).
pub const DEFAULT_LOOKAHEAD_S: f32 = 1.0;

/// The fuzzy controller of every agent.
pub struct FuzzyController {
    guidance: Guidance,
    quantizer: Quantizer,
    /// Decision steps ahead on the reference the agent steers to.
    lookahead: usize,
}

impl FuzzyController {
    /// `lookahead_s`: how far ahead on the reference to steer, s; `dt`: the decision period.
    pub fn new(thresholds: Thresholds, lookahead_s: f32, dt: f32) -> Self {
        FuzzyController {
            guidance: Guidance::new(thresholds),
            quantizer: Quantizer::default(),
            lookahead: ((lookahead_s / dt).round() as usize).max(1),
        }
    }

    /// The default thresholds and lookahead ([`DEFAULT_LOOKAHEAD_S`]) for decision period `dt`.
    pub fn with_defaults(dt: f32) -> Self {
        FuzzyController::new(Thresholds::default(), DEFAULT_LOOKAHEAD_S, dt)
    }
}

impl Controller for FuzzyController {
    fn begin_episode(&mut self, world: &World) {
        self.guidance.reset();
        self.quantizer.reset(world.agents());
    }

    fn act(&mut self, world: &World, _obs: &[f32], actions: &mut [u32]) -> sim::Result<()> {
        let plans = self.guidance.plan(world, self.lookahead);
        for (i, plan) in plans.iter().enumerate() {
            actions[i] = match plan {
                Some(reference) => {
                    let target = *reference.points.last().expect("lookahead ≥ 1");
                    let (bearing, rho) = bearing_and_range(world, i, target);
                    let (turn, speed) = infer(bearing, rho, reference.hazard_gap);
                    self.quantizer.action(world, i, [speed, turn])
                }
                None => 0,
            };
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memberships_are_the_tables_trapezoids() {
        let t = Trapezoid([0.0, 1.0, 2.0, 4.0]);
        for (x, mu) in [(-1.0, 0.0), (0.5, 0.5), (1.5, 1.0), (3.0, 0.5), (5.0, 0.0)] {
            assert!((t.membership(x) - mu).abs() < 1e-6, "{x}");
        }
        assert_eq!(distance_set(Distance::Far).membership(100.0), 1.0);
        assert_eq!(distance_set(Distance::Near).membership(0.0), 1.0);
        assert_eq!(bearing_set(Bearing::RightBig).membership(-PI), 1.0);
        // The bearing sets cover [−π, π] with memberships summing to 1.
        for k in 0..=100 {
            let b = -PI + 2.0 * PI * k as f32 / 100.0;
            let sum: f32 = [
                Bearing::RightBig,
                Bearing::Right,
                Bearing::Ahead,
                Bearing::Left,
                Bearing::LeftBig,
            ]
            .iter()
            .map(|&s| bearing_set(s).membership(b))
            .sum();
            assert!((sum - 1.0).abs() < 1e-5, "β {b}: {sum}");
        }
    }

    /// Mamdani with one rule firing fully is that rule's set's centroid; the turn is odd in the
    /// bearing; speed falls as the point moves to the side or comes near.
    #[test]
    fn inference_follows_the_rules() {
        let (turn, speed) = infer(0.0, 5.0, 10.0);
        assert!(turn.abs() < 1e-4, "{turn}");
        // Only "fast" fires: the centroid of its shouldered triangle over [0, 1], 0.9.
        assert!((speed - 0.9).abs() < 0.01, "{speed}");
        for b in [0.2f32, 0.6, 1.5, 3.0] {
            let (left, _) = infer(b, 2.0, 10.0);
            let (right, _) = infer(-b, 2.0, 10.0);
            assert!(
                left > 0.0 && (left + right).abs() < 1e-4,
                "β {b}: {left} {right}"
            );
        }
        let (_, aside) = infer(1.5, 5.0, 10.0);
        assert!(
            aside < 0.1,
            "well to the side: turn in place, speed {aside}"
        );
        let (_, near) = infer(0.0, 0.05, 10.0);
        assert!(near < 0.1, "at the point: stop, speed {near}");
        let (_, close) = infer(0.0, 5.0, 0.1);
        assert!(
            close < speed - 0.2,
            "obstacle close: slower, {close} vs {speed}"
        );
    }
}
