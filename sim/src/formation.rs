//! Formation geometry: the formation error E(p, q) of paper eq. 2, its normalizer G(q) and the
//! ideal shapes.
//!
//! E(p, q) = min over rotations Γ and translations t of ‖p − (I ⊗ Γ) q − 1 ⊗ t‖². In 2-D it has a
//! closed form: with both sets centred on their centroids (p̃, q̃) and points read as
//! complex numbers, the best rotation is arg z with z = Σ conj(q̃_i)·p̃_i, and
//!
//! E = Σ|p̃_i|² + Σ|q̃_i|² − 2|z|.
//!
//! It is exact for every shape, unlike the public code's SVD alignment, which also admits mirror
//! images (kept here as the `allow_reflection` option: the mirrored q gives
//! z' = Σ q̃_i·p̃_i, and E is the smaller of the two). With `optimal_assignment`, E is also
//! minimized over which agent takes which slot, by enumerating every permutation (Heap's
//! algorithm; small teams only). G(q) = max_ij ‖q_i − q_j‖², and r_form = −E/G (eq. 4).
//!
//! Sums are accumulated in f64: E is a difference of sums of squares, and near a converged
//! formation (E/G ~ 1e-4) f32 would leave few correct digits.

use crate::error::{Error, Result};

/// An ideal formation q, stored centred on its centroid.
#[derive(Debug, Clone, PartialEq)]
pub struct IdealFormation {
    points: Vec<[f64; 2]>,
    norm_sq: f64,
    scale: f64,
}

/// How E is minimized beyond rotation and translation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ErrorOptions {
    /// Also minimize over the mirror image of q.
    pub allow_reflection: bool,
    /// Also minimize over the assignment of agents to slots.
    pub optimal_assignment: bool,
}

/// The best rigid placement of the ideal formation onto actual positions.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// E(p, q), m².
    pub error: f64,
    /// Rotation angle of q, rad.
    pub rotation: f64,
    /// Whether q was mirrored (only with `allow_reflection`).
    pub reflected: bool,
    /// Slot taken by agent i is `assignment[i]` (identity unless `optimal_assignment`).
    pub assignment: Vec<usize>,
    /// The fitted slots, in agent order: where each agent should be.
    pub slots: Vec<[f64; 2]>,
}

impl IdealFormation {
    /// A formation from arbitrary points (asymmetric shapes, paper §IV-C.5).
    pub fn from_points(points: &[[f32; 2]]) -> Result<Self> {
        if points.len() < 2 {
            return Err(Error::config(
                "formation.points",
                points,
                "a formation needs at least 2 points",
            ));
        }
        let points: Vec<[f64; 2]> = points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
        let scale = max_pairwise_sq(&points);
        if scale <= 0.0 {
            return Err(Error::config(
                "formation.points",
                &points,
                "all points coincide: G(q) = 0",
            ));
        }
        let c = centroid(&points);
        let points: Vec<[f64; 2]> = points.iter().map(|p| [p[0] - c[0], p[1] - c[1]]).collect();
        let norm_sq = points.iter().map(|p| p[0] * p[0] + p[1] * p[1]).sum();
        Ok(IdealFormation {
            points,
            norm_sq,
            scale,
        })
    }

    /// The regular n-gon with side `side`: circumradius side / (2 sin(π/n)).
    pub fn regular_polygon(n: usize, side: f32) -> Result<Self> {
        if n < 2 {
            return Err(Error::config(
                "agents",
                n,
                "a regular polygon needs at least 2 vertices",
            ));
        }
        let radius = side as f64 / (2.0 * (std::f64::consts::PI / n as f64).sin());
        let points: Vec<[f32; 2]> = (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                [(radius * a.cos()) as f32, (radius * a.sin()) as f32]
            })
            .collect();
        Self::from_points(&points)
    }

    /// Number of slots.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a formation has at least 2 slots.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The slots, centred on their centroid.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// G(q) = max_ij ‖q_i − q_j‖², m².
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// E(p, q). `p` holds one position per slot. Allocation-free unless `optimal_assignment`.
    pub fn error(&self, p: &[[f64; 2]], options: ErrorOptions) -> f64 {
        if options.optimal_assignment {
            return self.best(p, options).error;
        }
        let c = centroid(p);
        let cross = self.cross_sums(p, c, |i| i);
        let rotated = cross.sum_sq - 2.0 * modulus(cross.direct);
        let error = if options.allow_reflection {
            rotated.min(cross.sum_sq - 2.0 * modulus(cross.mirrored))
        } else {
            rotated
        };
        // Rounding can leave a tiny negative for an exact match; E is a squared distance.
        error.max(0.0)
    }

    /// E(p, q) / G(q), the negated formation reward.
    pub fn normalized_error(&self, p: &[[f64; 2]], options: ErrorOptions) -> f64 {
        self.error(p, options) / self.scale
    }

    /// The fitted placement (rotation, mirror, assignment and the slots in world coordinates).
    pub fn fit(&self, p: &[[f64; 2]], options: ErrorOptions) -> Fit {
        let best = self.best(p, options);
        let c = centroid(p);
        let (sin_r, cos_r) = best.rotation.sin_cos();
        let slots = best
            .assignment
            .iter()
            .map(|&slot| {
                let [qx, qy0] = self.points[slot];
                let qy = if best.reflected { -qy0 } else { qy0 };
                [
                    c[0] + cos_r * qx - sin_r * qy,
                    c[1] + sin_r * qx + cos_r * qy,
                ]
            })
            .collect();
        Fit {
            error: best.error,
            rotation: best.rotation,
            reflected: best.reflected,
            assignment: best.assignment,
            slots,
        }
    }

    /// E(p, q), and in `shares` each agent's part of it, ‖p_i − s_i‖² with s_i its slot in the
    /// best fit ([`IdealFormation::fit`]), in agent order. The parts sum to E: the best
    /// translation puts the centroids together, so the fitted slots are exactly what E measures
    /// p against.
    pub fn error_shares(
        &self,
        p: &[[f64; 2]],
        options: ErrorOptions,
        shares: &mut Vec<f64>,
    ) -> f64 {
        let fit = self.fit(p, options);
        shares.clear();
        shares.extend(
            p.iter()
                .zip(&fit.slots)
                .map(|(pi, si)| (pi[0] - si[0]).powi(2) + (pi[1] - si[1]).powi(2)),
        );
        fit.error
    }

    /// Σ|p̃|² + Σ|q̃|², z = Σ conj(q̃_slot(i))·p̃_i and z' = Σ q̃_slot(i)·p̃_i.
    #[inline]
    fn cross_sums(&self, p: &[[f64; 2]], c: [f64; 2], slot: impl Fn(usize) -> usize) -> CrossSums {
        debug_assert_eq!(p.len(), self.points.len(), "one position per slot");
        let mut sums = CrossSums {
            sum_sq: self.norm_sq,
            direct: (0.0, 0.0),
            mirrored: (0.0, 0.0),
        };
        for (i, pi) in p.iter().enumerate() {
            let (px, py) = (pi[0] - c[0], pi[1] - c[1]);
            let [qx, qy] = self.points[slot(i)];
            sums.sum_sq += px * px + py * py;
            sums.direct.0 += qx * px + qy * py;
            sums.direct.1 += qx * py - qy * px;
            sums.mirrored.0 += qx * px - qy * py;
            sums.mirrored.1 += qx * py + qy * px;
        }
        sums
    }

    fn best(&self, p: &[[f64; 2]], options: ErrorOptions) -> Best {
        let c = centroid(p);
        let mut assignment: Vec<usize> = (0..p.len()).collect();
        let mut best = Best::new(&assignment);
        let mut consider = |assignment: &[usize]| {
            let sums = self.cross_sums(p, c, |i| assignment[i]);
            best.offer(sums.sum_sq, sums.direct, false, assignment);
            if options.allow_reflection {
                best.offer(sums.sum_sq, sums.mirrored, true, assignment);
            }
        };
        if options.optimal_assignment {
            for_each_permutation(&mut assignment, &mut consider);
        } else {
            consider(&assignment);
        }
        best
    }
}

struct CrossSums {
    sum_sq: f64,
    direct: (f64, f64),
    mirrored: (f64, f64),
}

/// Running minimum over candidate (rotation, mirror, assignment) triples.
struct Best {
    modulus: f64,
    error: f64,
    rotation: f64,
    reflected: bool,
    assignment: Vec<usize>,
}

impl Best {
    fn new(assignment: &[usize]) -> Self {
        Best {
            modulus: f64::NEG_INFINITY,
            error: f64::INFINITY,
            rotation: 0.0,
            reflected: false,
            assignment: assignment.to_vec(),
        }
    }

    fn offer(&mut self, sum_sq: f64, (re, im): (f64, f64), reflected: bool, assignment: &[usize]) {
        let modulus = modulus((re, im));
        if modulus > self.modulus {
            self.modulus = modulus;
            // Rounding can leave a tiny negative for an exact match; E is a squared distance.
            self.error = (sum_sq - 2.0 * modulus).max(0.0);
            self.rotation = im.atan2(re);
            self.reflected = reflected;
            self.assignment.copy_from_slice(assignment);
        }
    }
}

/// Calls `visit` with every permutation of `items` (Heap's algorithm, iterative).
fn for_each_permutation(items: &mut [usize], visit: &mut impl FnMut(&[usize])) {
    let n = items.len();
    let mut counters = vec![0usize; n];
    visit(items);
    let mut i = 1;
    while i < n {
        if counters[i] < i {
            let j = if i % 2 == 0 { 0 } else { counters[i] };
            items.swap(j, i);
            visit(items);
            counters[i] += 1;
            i = 1;
        } else {
            counters[i] = 0;
            i += 1;
        }
    }
}

/// |z| of a complex number as (re, im), without libm's overflow-guarded `hypot`.
#[inline]
fn modulus((re, im): (f64, f64)) -> f64 {
    (re * re + im * im).sqrt()
}

/// The centroid of a set of points.
pub fn centroid(points: &[[f64; 2]]) -> [f64; 2] {
    let n = points.len() as f64;
    let (sx, sy) = points
        .iter()
        .fold((0.0, 0.0), |(sx, sy), p| (sx + p[0], sy + p[1]));
    [sx / n, sy / n]
}

fn max_pairwise_sq(points: &[[f64; 2]]) -> f64 {
    let mut best: f64 = 0.0;
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            best = best.max((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2));
        }
    }
    best
}
