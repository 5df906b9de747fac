//! The MPC baseline (paper §IV-C.2, after Li et al. 2019): each agent tracks the reference of
//! the priority scheme ([`super::guidance`]) with a receding-horizon optimization on its own
//! vehicle model, linearized, under its input limits; the QP is solved by Clarabel.
//!
//! Per agent and decision, with H = [`MpcSettings::horizon`] steps of the decision period:
//!
//! - **Model**: the simulator's own kinematics ([`sim::kinematics::Kinematics::advance`],
//!   unicycle or Ackermann, with its rate limits and sub-steps), linearized along a nominal input
//!   sequence ū: z̄_{k+1} = f(z̄_k, ū_k), A_k = ∂f/∂z, B_k = ∂f/∂u for the state
//!   z = (x, y, θ, v, steering). A_k's position columns are the identity (the model is
//!   translation invariant); the other columns are forward differences. The body centre c_k,
//!   what formations are made of, is linearized analytically. Condensed: δc_k = M_k δu with
//!   S_{k+1} = A_k S_k + B_k E_k, M_k = C_k S_k.
//! - **QP** in δu (2H variables): minimize Σ_k w_k ‖c̄_k + M_k δu − g_k‖² (w_k = 1, and
//!   [`MpcSettings::terminal_weight`] at k = H) + λ_u Σ_k ‖u_k ⊘ u_max‖² +
//!   λ_Δ Σ_k ‖(u_k − u_{k−1}) ⊘ u_max‖², subject to |u_k| ≤ u_max and a trust region
//!   |δu_k| ≤ ρ·u_max that keeps the step where the linearization holds.
//! - **Reach**: a reference point farther than k steps at v_max is pulled back along the line
//!   from the agent to the farthest it could be; asked the impossible, the linear model would
//!   chase it through its own errors.
//! - **Real-time iterations**: the nominal is the last decision's solution shifted by one step
//!   (a pursuit guess toward the reference at an episode's start), re-linearized and re-solved
//!   [`MpcSettings::iterations`] times.
//!
//! The first input of the solution is the command; [`super::quantizer`] turns it into an action.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use faer::Mat;
use sim::kinematics::{Kinematics, VehicleState, wrap_angle};
use sim::{Controller, Error, World};

use super::guidance::{Guidance, Thresholds, bearing_and_range};
use super::quantizer::Quantizer;

/// The MPC's parameters; defaults are our choices, tuned on level-0 and level-3 episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcSettings {
    /// Prediction horizon H in decision steps. (default 10: 1 s in MPE.)
    pub horizon: usize,
    /// Weight of the last predicted position. (default 5.)
    pub terminal_weight: f64,
    /// λ_u, on the normalized inputs. (default 0.001: a centimetre of lag costs about as
    /// much as full speed.)
    pub input_weight: f64,
    /// λ_Δ, on the normalized input changes. (default 0.1.)
    pub smoothness_weight: f64,
    /// ρ, the trust region as a fraction of the limits. (default 0.5.)
    pub trust_region: f64,
    /// Linearize-and-solve rounds per decision. (default 2.)
    pub iterations: usize,
    pub thresholds: Thresholds,
}

impl Default for MpcSettings {
    fn default() -> Self {
        MpcSettings {
            horizon: 10,
            terminal_weight: 5.0,
            input_weight: 0.001,
            smoothness_weight: 0.1,
            trust_region: 0.5,
            iterations: 2,
            thresholds: Thresholds::default(),
        }
    }
}

/// The MPC controller of every agent (each optimizes alone, given the shared references).
pub struct MpcController {
    settings: MpcSettings,
    guidance: Guidance,
    quantizer: Quantizer,
    /// Each agent's nominal input sequence (absolute units), empty before its first decision.
    nominal: Vec<Vec<[f64; 2]>>,
}

impl MpcController {
    pub fn new(settings: MpcSettings) -> Self {
        MpcController {
            guidance: Guidance::new(settings.thresholds),
            settings,
            quantizer: Quantizer::default(),
            nominal: Vec::new(),
        }
    }

    /// Agent i's command (absolute units) tracking `points`.
    fn command(&mut self, world: &World, i: usize, points: &[[f32; 2]]) -> sim::Result<[f64; 2]> {
        let kin = &world.params().kinematics;
        let limits = [kin.v_max as f64, kin.steer_max as f64];
        let horizon = self.settings.horizon;
        let start = *world.vehicle(i);
        let nominal = &mut self.nominal[i];
        if nominal.len() == horizon {
            nominal.rotate_left(1);
        } else {
            *nominal = vec![pursuit_guess(world, i, points[horizon - 1], limits); horizon];
        }
        // What cannot be reached at full speed is pulled back to where it can be: the
        // linearization, asked the impossible, would chase it with second-order effects.
        let c0 = world.centre(i);
        let reach = kin.v_max * kin.dt;
        let points: Vec<[f32; 2]> = points
            .iter()
            .enumerate()
            .map(|(k, g)| {
                let (dx, dy) = (g[0] - c0[0], g[1] - c0[1]);
                let d = dx.hypot(dy);
                let f = ((k + 1) as f32 * reach / d).min(1.0);
                if d > 0.0 {
                    [c0[0] + f * dx, c0[1] + f * dy]
                } else {
                    *g
                }
            })
            .collect();
        for _ in 0..self.settings.iterations {
            let (centres, m) = linearize(kin, start, nominal);
            let step = solve_qp(&self.settings, &centres, &m, &points, nominal, limits).map_err(
                |message| Error::Controller {
                    controller: "mpc".into(),
                    message: format!("agent {i} at step {}: {message}", world.t()),
                },
            )?;
            for (u, du) in nominal.iter_mut().zip(step.chunks_exact(2)) {
                u[0] = (u[0] + du[0]).clamp(-limits[0], limits[0]);
                u[1] = (u[1] + du[1]).clamp(-limits[1], limits[1]);
            }
        }
        Ok(nominal[0])
    }
}

impl Default for MpcController {
    fn default() -> Self {
        MpcController::new(MpcSettings::default())
    }
}

impl Controller for MpcController {
    fn begin_episode(&mut self, world: &World) {
        self.guidance.reset();
        self.quantizer.reset(world.agents());
        self.nominal = vec![Vec::new(); world.agents()];
    }

    fn act(&mut self, world: &World, _obs: &[f32], actions: &mut [u32]) -> sim::Result<()> {
        if self.nominal.len() != world.agents() {
            self.begin_episode(world);
        }
        let plans = self.guidance.plan(world, self.settings.horizon);
        let kin = &world.params().kinematics;
        for (i, plan) in plans.iter().enumerate() {
            actions[i] = match plan {
                Some(reference) => {
                    let u = self.command(world, i, &reference.points)?;
                    let fraction = [
                        (u[0] / kin.v_max as f64) as f32,
                        (u[1] / kin.steer_max as f64) as f32,
                    ];
                    self.quantizer.action(world, i, fraction)
                }
                None => 0,
            };
        }
        Ok(())
    }
}

/// A first nominal input: toward `target` at half speed (slower when it is behind), steering
/// fully beyond 45° of bearing.
fn pursuit_guess(world: &World, i: usize, target: [f32; 2], limits: [f64; 2]) -> [f64; 2] {
    let (bearing, _) = bearing_and_range(world, i, target);
    let bearing = bearing as f64;
    [
        limits[0] * (0.5 * bearing.cos()).max(0.2),
        limits[1] * (bearing / std::f64::consts::FRAC_PI_4).clamp(-1.0, 1.0),
    ]
}

/// States as (x, y, θ, v, steering) in f64.
fn to_vector(s: &VehicleState) -> [f64; 5] {
    [
        s.x as f64,
        s.y as f64,
        s.theta as f64,
        s.v as f64,
        s.steer as f64,
    ]
}

fn advanced(kin: &Kinematics, mut s: VehicleState, u: [f64; 2]) -> VehicleState {
    kin.advance(&mut s, [u[0] as f32, u[1] as f32]);
    s
}

/// The nominal centres c̄_1..c̄_H and their sensitivity M (2H × 2H: rows 2(k−1), 2(k−1)+1 are
/// c_k's, columns 2j, 2j+1 are u_j's).
fn linearize(
    kin: &Kinematics,
    start: VehicleState,
    nominal: &[[f64; 2]],
) -> (Vec<[f64; 2]>, Mat<f64>) {
    const EPS: f32 = 1e-3;
    let h = nominal.len();
    let mut s = Mat::<f64>::zeros(5, 2 * h);
    let mut m = Mat::<f64>::zeros(2 * h, 2 * h);
    let mut centres = Vec::with_capacity(h);
    let mut z = start;
    let diff = |a: &VehicleState, b: &VehicleState| {
        let (va, vb) = (to_vector(a), to_vector(b));
        let mut d = [0.0; 5];
        for k in 0..5 {
            d[k] = (va[k] - vb[k]) / EPS as f64;
        }
        d[2] = wrap_angle(a.theta - b.theta) as f64 / EPS as f64;
        d
    };
    for (k, &u) in nominal.iter().enumerate() {
        let next = advanced(kin, z, u);
        // A_k: identity on x, y; differences on θ, v, steering.
        let mut a = Mat::<f64>::identity(5, 5);
        for (col, perturb) in [
            (
                2,
                VehicleState {
                    theta: z.theta + EPS,
                    ..z
                },
            ),
            (3, VehicleState { v: z.v + EPS, ..z }),
            (
                4,
                VehicleState {
                    steer: z.steer + EPS,
                    ..z
                },
            ),
        ] {
            let d = diff(&advanced(kin, perturb, u), &next);
            for row in 0..5 {
                a[(row, col)] = d[row];
            }
        }
        let mut b = Mat::<f64>::zeros(5, 2);
        for input in 0..2 {
            let mut up = u;
            up[input] += EPS as f64;
            let d = diff(&advanced(kin, z, up), &next);
            for row in 0..5 {
                b[(row, input)] = d[row];
            }
        }
        s = &a * &s;
        for row in 0..5 {
            for input in 0..2 {
                s[(row, 2 * k + input)] += b[(row, input)];
            }
        }
        // c = rear axle + (L/2)(cos θ, sin θ).
        let half = 0.5 * kin.wheelbase as f64;
        let (sin_t, cos_t) = (next.theta as f64).sin_cos();
        for col in 0..2 * h {
            m[(2 * k, col)] = s[(0, col)] - half * sin_t * s[(2, col)];
            m[(2 * k + 1, col)] = s[(1, col)] + half * cos_t * s[(2, col)];
        }
        let c = kin.centre(&next);
        centres.push([c[0] as f64, c[1] as f64]);
        z = next;
    }
    (centres, m)
}

/// Solves the QP of the module docs for δu (2H values).
fn solve_qp(
    settings: &MpcSettings,
    centres: &[[f64; 2]],
    m: &Mat<f64>,
    points: &[[f32; 2]],
    nominal: &[[f64; 2]],
    limits: [f64; 2],
) -> Result<Vec<f64>, String> {
    let h = nominal.len();
    let n = 2 * h;
    // Tracking: Σ_k w_k ‖c̄_k − g_k + M_k δu‖², as rows W^½ (M δu + r).
    let mut weighted = m.clone();
    let mut residual = vec![0.0; n];
    for k in 0..h {
        let w = if k + 1 == h {
            settings.terminal_weight
        } else {
            1.0
        }
        .sqrt();
        for d in 0..2 {
            residual[2 * k + d] = w * (centres[k][d] - points[k][d] as f64);
            for col in 0..n {
                weighted[(2 * k + d, col)] *= w;
            }
        }
    }
    let mut p = weighted.transpose() * &weighted;
    let mut q = vec![0.0; n];
    for (col, qc) in q.iter_mut().enumerate() {
        *qc = (0..n).map(|row| weighted[(row, col)] * residual[row]).sum();
    }
    // λ_u ‖u ⊘ u_max‖² and λ_Δ ‖Δu ⊘ u_max‖² at u = ū + δu.
    for k in 0..h {
        for d in 0..2 {
            let j = 2 * k + d;
            let scale = 1.0 / (limits[d] * limits[d]);
            p[(j, j)] += settings.input_weight * scale;
            q[j] += settings.input_weight * scale * nominal[k][d];
            if k > 0 {
                let i = j - 2;
                let lam = settings.smoothness_weight * scale;
                let change = nominal[k][d] - nominal[k - 1][d];
                p[(j, j)] += lam;
                p[(i, i)] += lam;
                p[(i, j)] -= lam;
                p[(j, i)] -= lam;
                q[j] += lam * change;
                q[i] -= lam * change;
            }
        }
    }
    // Clarabel minimizes ½ xᵀPx + qᵀx: the sum of squares is ½ of 2× that.
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for col in 0..n {
        for row in 0..=col {
            rowval.push(row);
            nzval.push(2.0 * p[(row, col)]);
        }
        colptr.push(rowval.len());
    }
    let p_csc = CscMatrix::new(n, n, colptr, rowval, nzval);
    let q: Vec<f64> = q.iter().map(|x| 2.0 * x).collect();
    // Bounds as [I; −I] δu + s = [hi; −lo], s ≥ 0.
    let a_csc = CscMatrix::new(
        2 * n,
        n,
        (0..=n).map(|j| 2 * j).collect(),
        (0..n).flat_map(|j| [j, n + j]).collect(),
        (0..n).flat_map(|_| [1.0, -1.0]).collect(),
    );
    let mut b = vec![0.0; 2 * n];
    for (k, u) in nominal.iter().enumerate() {
        for d in 0..2 {
            let j = 2 * k + d;
            let region = settings.trust_region * limits[d];
            b[j] = (limits[d] - u[d]).min(region);
            b[n + j] = (limits[d] + u[d]).min(region);
        }
    }
    let cones = [SupportedConeT::NonnegativeConeT(2 * n)];
    let solver_settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .map_err(|e| format!("solver settings: {e}"))?;
    let mut solver = DefaultSolver::new(&p_csc, &q, &a_csc, &b, &cones, solver_settings)
        .map_err(|e| format!("QP setup: {e}"))?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(solver.solution.x.clone()),
        status => Err(format!("the QP ended {status:?}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn kinematics(config: sim::SimConfig) -> Kinematics {
        Kinematics::new(&config.vehicle)
    }

    /// The linearized prediction against the simulator: a small input change moves the
    /// predicted centres by M δu, for the unicycle and for an Ackermann car.
    #[test]
    fn the_linearization_predicts_the_simulators_response() {
        let mve = {
            let text = std::fs::read_to_string(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../configs/mve-3-triangle.toml"
            ))
            .unwrap();
            sim::SimConfig::from_toml_str(&text, "mve").unwrap()
        };
        for kin in [kinematics(sim::SimConfig::default()), kinematics(mve)] {
            let start = VehicleState {
                x: 1.0,
                y: -2.0,
                theta: 0.7,
                v: 0.3 * kin.v_max,
                steer: 0.2 * kin.steer_max,
            };
            let nominal: Vec<[f64; 2]> = (0..6)
                .map(|k| {
                    [
                        kin.v_max as f64 * (0.6 - 0.05 * k as f64),
                        kin.steer_max as f64 * (0.3 - 0.1 * k as f64),
                    ]
                })
                .collect();
            let (centres, m) = linearize(&kin, start, &nominal);
            let du: Vec<f64> = (0..12)
                .map(|j| {
                    let scale = if j % 2 == 0 { kin.v_max } else { kin.steer_max } as f64;
                    0.01 * scale * ((j as f64 * 1.7).sin())
                })
                .collect();
            let perturbed: Vec<[f64; 2]> = nominal
                .iter()
                .zip(du.chunks_exact(2))
                .map(|(u, d)| [u[0] + d[0], u[1] + d[1]])
                .collect();
            let mut z = start;
            for (k, &u) in perturbed.iter().enumerate() {
                z = advanced(&kin, z, u);
                let c = kin.centre(&z);
                for d in 0..2 {
                    let predicted =
                        centres[k][d] + (0..12).map(|j| m[(2 * k + d, j)] * du[j]).sum::<f64>();
                    let moved = (c[d] as f64 - centres[k][d]).abs();
                    assert!(
                        (c[d] as f64 - predicted).abs() < 0.05 * moved.max(1e-3) + 2e-4,
                        "L = {}: step {k}, axis {d}: simulated {} predicted {predicted} (moved {moved})",
                        kin.wheelbase,
                        c[d]
                    );
                }
            }
        }
    }

    /// With an unconstrained optimum inside the limits the QP returns it: tracking a reference
    /// that the nominal already reaches gives δu ≈ 0.
    #[test]
    fn a_reachable_reference_needs_no_correction() {
        let kin = kinematics(sim::SimConfig::default());
        let start = VehicleState::default();
        let nominal = vec![[0.5, 0.4]; 10];
        let (centres, m) = linearize(&kin, start, &nominal);
        let points: Vec<[f32; 2]> = centres.iter().map(|c| [c[0] as f32, c[1] as f32]).collect();
        let settings = MpcSettings {
            input_weight: 0.0,
            smoothness_weight: 0.0,
            ..MpcSettings::default()
        };
        let du = solve_qp(&settings, &centres, &m, &points, &nominal, [1.0, 2.0]).unwrap();
        assert!(du.iter().all(|d| d.abs() < 1e-4), "{du:?}");
    }

    /// A world for controller tests.
    pub(crate) fn world() -> World {
        World::new(
            Arc::new(sim::WorldParams::new(sim::SimConfig::default()).unwrap()),
            0,
            3,
        )
        .unwrap()
    }

    /// A reference straight ahead, out of reach: (nearly) full speed forward, no turn.
    #[test]
    fn a_far_reference_ahead_is_driven_to_at_full_speed() {
        let mut world = world();
        let v = VehicleState::default();
        world
            .place(
                &[
                    v,
                    VehicleState { y: 5.0, ..v },
                    VehicleState { y: -5.0, ..v },
                    VehicleState { x: -5.0, ..v },
                ],
                &[],
                [40.0, 0.0],
            )
            .unwrap();
        let mut mpc = MpcController::default();
        mpc.begin_episode(&world);
        let points: Vec<[f32; 2]> = (1..=10).map(|k| [2.0 * k as f32, 0.0]).collect();
        let u = mpc.command(&world, 0, &points).unwrap();
        assert!(u[0] > 0.95 && u[1].abs() < 1e-3, "{u:?}");
    }
}
