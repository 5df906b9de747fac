//! Per-episode statistics: the return and each reward component, formation error, collisions,
//! arrival and length — what training curves and evaluation tables are made of.

use serde::{Deserialize, Serialize};

use crate::reward::RewardParts;

/// The statistics of one finished episode.
///
/// Returns are sums over the episode's steps of the mean over the agents active in that step;
/// the components are unweighted (the total applies α and β).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// The episode's seed: `World::reset(seed)` replays it.
    pub seed: u64,
    pub level: usize,
    /// Decision steps.
    pub length: u32,
    /// Σ_t mean_i r_i.
    pub return_total: f64,
    /// Σ_t r_form (= −Σ_t E/G).
    pub return_form: f64,
    /// Σ_t mean_i r_navi,i, m.
    pub return_navi: f64,
    /// Σ_t mean_i r_avoid,i.
    pub return_avoid: f64,
    /// E/G averaged over the episode's steps.
    pub mean_formation_error_normalized: f64,
    /// E/G averaged over the second half of the episode's steps.
    pub second_half_formation_error_normalized: f64,
    /// E/G after the last step.
    pub final_formation_error_normalized: f64,
    /// Collisions counted over the episode (agent–entity pairs per step, as in r_avoid).
    pub collisions: u64,
    /// Whether the team reached the destination.
    pub arrived: bool,
    /// Mean progress toward the destination, m/s: Σ_t mean_i r_navi,i over the episode's time.
    pub mean_progress_mps: f64,
    /// Agents still active at the end.
    pub agents_at_end: usize,
}

/// Running sums of the current episode (buffers reused across episodes).
#[derive(Debug, Clone, Default)]
pub(crate) struct EpisodeAccumulator {
    seed: u64,
    level: usize,
    length: u32,
    sums: [f64; 4],
    collisions: u64,
    arrived: bool,
    errors: Vec<f32>,
}

impl EpisodeAccumulator {
    pub(crate) fn begin(&mut self, seed: u64, level: usize) {
        self.seed = seed;
        self.level = level;
        self.length = 0;
        self.sums = [0.0; 4];
        self.collisions = 0;
        self.arrived = false;
        self.errors.clear();
    }

    pub(crate) fn record_step(
        &mut self,
        rewards: &[RewardParts],
        active: &[bool],
        collisions: &[u32],
        normalized_error: f64,
        arrived: bool,
    ) {
        let mut step = [0.0f64; 4];
        let mut k = 0usize;
        for (r, _) in rewards.iter().zip(active).filter(|(_, a)| **a) {
            step[0] += r.total as f64;
            step[1] += r.form as f64;
            step[2] += r.navi as f64;
            step[3] += r.avoid as f64;
            k += 1;
        }
        if k > 0 {
            for (s, x) in self.sums.iter_mut().zip(step) {
                *s += x / k as f64;
            }
        }
        self.collisions += collisions.iter().map(|&c| c as u64).sum::<u64>();
        self.errors.push(normalized_error as f32);
        self.length += 1;
        self.arrived |= arrived;
    }

    pub(crate) fn finish(&self, dt: f32, agents_at_end: usize) -> EpisodeStats {
        let mean = |xs: &[f32]| {
            if xs.is_empty() {
                0.0
            } else {
                xs.iter().map(|&x| x as f64).sum::<f64>() / xs.len() as f64
            }
        };
        let duration = self.length as f64 * dt as f64;
        EpisodeStats {
            seed: self.seed,
            level: self.level,
            length: self.length,
            return_total: self.sums[0],
            return_form: self.sums[1],
            return_navi: self.sums[2],
            return_avoid: self.sums[3],
            mean_formation_error_normalized: mean(&self.errors),
            second_half_formation_error_normalized: mean(&self.errors[self.errors.len() / 2..]),
            final_formation_error_normalized: self.errors.last().copied().unwrap_or(0.0) as f64,
            collisions: self.collisions,
            arrived: self.arrived,
            mean_progress_mps: if duration > 0.0 {
                self.sums[2] / duration
            } else {
                0.0
            },
            agents_at_end,
        }
    }
}
