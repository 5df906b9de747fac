//! One vehicle model with wheelbase L (paper §IV-D).
//!
//! The state is the rear-axle position (x, y), the heading θ, the speed v and the steering s.
//! For L > 0 (Ackermann, the MVE cars) s is the steering angle φ and the yaw rate is
//! ω = v·tan(φ)/L, so a constant φ traces a circle of radius R = L/tan φ. For L = 0 the model
//! degrades to a unicycle commanded directly by (v, ω): s is ω (the MPE agents).
//!
//! A decision of period `dt` is split into `substeps` control steps of h = dt/substeps (100 Hz
//! inside a 1 Hz decision in MVE). In each, v and s first move toward their commanded targets by
//! at most `accel_max·h` and `steer_rate_max·h`, then are held for h while the rear axle follows
//! the exact arc: with ω ≠ 0, x += (v/ω)(sin(θ+ωh) − sin θ), y −= (v/ω)(cos(θ+ωh) − cos θ).

use std::f32::consts::PI;

use crate::config::VehicleConfig;
use crate::error::{Error, Result};

/// Below this |ω·h| (rad) an arc is integrated as a straight segment: the arc formula's
/// (v/ω)·(sin(θ+ωh) − sin θ) loses all precision as ω → 0, its limit is v·h·cos θ.
const STRAIGHT_ARC: f32 = 1e-5;

/// A vehicle's motion state; (x, y) is the rear axle (the centre of rotation for L > 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleState {
    pub x: f32,
    pub y: f32,
    /// Heading θ in rad, kept in [−π, π).
    pub theta: f32,
    /// Speed v along the heading, m/s (negative when reversing).
    pub v: f32,
    /// Steering: φ in rad when L > 0, ω in rad/s when L = 0.
    pub steer: f32,
}

/// The integrator of one vehicle model, built from its configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Kinematics {
    pub wheelbase: f32,
    pub v_max: f32,
    pub steer_max: f32,
    pub accel_max: f32,
    pub steer_rate_max: f32,
    pub dt: f32,
    pub substeps: u32,
}

impl Kinematics {
    pub fn new(cfg: &VehicleConfig) -> Self {
        Kinematics {
            wheelbase: cfg.wheelbase,
            v_max: cfg.v_max,
            steer_max: cfg.steer_max,
            accel_max: cfg.accel_max,
            steer_rate_max: cfg.steer_rate_max,
            dt: cfg.dt,
            substeps: cfg.substeps,
        }
    }

    /// The centre of the body (midpoint of the wheelbase): the point formations are made of.
    #[inline]
    pub fn centre(&self, s: &VehicleState) -> [f32; 2] {
        if self.wheelbase == 0.0 {
            return [s.x, s.y];
        }
        let half = 0.5 * self.wheelbase;
        [s.x + half * s.theta.cos(), s.y + half * s.theta.sin()]
    }

    /// Yaw rate ω for speed `v` and steering `steer`.
    #[inline]
    pub fn yaw_rate(&self, v: f32, steer: f32) -> f32 {
        if self.wheelbase > 0.0 {
            v * steer.tan() / self.wheelbase
        } else {
            steer
        }
    }

    /// Advances one decision period under the command `(v_cmd, steer_cmd)` (absolute units,
    /// within the limits).
    pub fn advance(&self, s: &mut VehicleState, [v_cmd, steer_cmd]: [f32; 2]) {
        let h = self.dt / self.substeps as f32;
        let dv = self.accel_max * h;
        let ds = self.steer_rate_max * h;
        let (mut sin_t, mut cos_t) = s.theta.sin_cos();
        for _ in 0..self.substeps {
            s.v += (v_cmd - s.v).clamp(-dv, dv);
            s.steer += (steer_cmd - s.steer).clamp(-ds, ds);
            let omega = self.yaw_rate(s.v, s.steer);
            let turn = omega * h;
            if turn.abs() < STRAIGHT_ARC {
                s.x += s.v * h * cos_t;
                s.y += s.v * h * sin_t;
                s.theta += turn;
                // The heading barely moved; refresh its sine and cosine only when it did.
                if turn != 0.0 {
                    (sin_t, cos_t) = s.theta.sin_cos();
                }
            } else {
                let radius = s.v / omega;
                let theta_next = s.theta + turn;
                let (sin_n, cos_n) = theta_next.sin_cos();
                s.x += radius * (sin_n - sin_t);
                s.y -= radius * (cos_n - cos_t);
                s.theta = theta_next;
                (sin_t, cos_t) = (sin_n, cos_n);
            }
        }
        s.theta = wrap_angle(s.theta);
    }
}

/// Length of (dx, dy). `f32::hypot` guards against overflow at ~1e19 m, which costs a libm call
/// in the hot loop; world coordinates never come near that.
#[inline]
pub fn length(dx: f32, dy: f32) -> f32 {
    (dx * dx + dy * dy).sqrt()
}

/// Wraps an angle into [−π, π).
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// The discrete action table, in absolute units: row k commands (v_cmd, steer_cmd).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionTable {
    rows: Vec<[f32; 2]>,
}

impl ActionTable {
    /// Scales the configured fractions by the vehicle's limits.
    pub fn new(cfg: &VehicleConfig) -> Self {
        ActionTable {
            rows: cfg
                .actions
                .iter()
                .map(|[v, s]| [v * cfg.v_max, s * cfg.steer_max])
                .collect(),
        }
    }

    /// Number of actions.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Always false: a validated table has at least one row.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The command of action `action`, or the error naming where it came from.
    #[inline]
    pub fn command(&self, action: u32, env: usize, agent: usize) -> Result<[f32; 2]> {
        self.rows
            .get(action as usize)
            .copied()
            .ok_or(Error::ActionOutOfRange {
                env,
                agent,
                action,
                table_len: self.rows.len(),
            })
    }
}
