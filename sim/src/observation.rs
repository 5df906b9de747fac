//! The observation layout (paper §II-B): everything relative, in the observing agent's frame.
//!
//! Agent i's observation, for N_max slots, is `width() = 4·(N_max − 1) + 6` floats:
//!
//! | offset                 | len            | content                                                    |
//! |------------------------|----------------|------------------------------------------------------------|
//! | `neighbour(k)`         | 4 per slot     | other agent k (agents j ≠ i in index order): d_ij, cos θ_ij, sin θ_ij, present |
//! | `destination()`        | 3              | D_i, cos Θ_i, sin Θ_i                                      |
//! | `lidar()`              | 3              | d_im = min of the scan, cos θ_im, sin θ_im                 |
//!
//! Distances are in m, bearings relative to the agent's heading. A slot whose agent is absent
//! (disconnected, beyond the team, or dropped by the link) is all zeros, `present` = 0. A scan
//! with no return reads (R, 0, 0). An absent agent's whole row is zeros and its active mask 0.
//!
//! Bearings are encoded as (cos, sin) rather than an angle: the pair is continuous where the
//! angle wraps at ±π (a neighbour straight behind would otherwise flip between −π and π), is
//! bounded like the other inputs after normalization, and is what the geometry gives directly —
//! the rotated unit vector — with no atan2 on the hot path.
//!
//! The centralized critic's shared observation of agent i is `shared_width() = N_max · width()`:
//! agent i's own observation first, then those of the other slots in index order (agent-specific
//! global state, as the MAPPO reference recommends), zeros for absent agents.

use std::ops::Range;

/// Floats per neighbour slot: range, cos, sin, present.
pub const NEIGHBOUR_WIDTH: usize = 4;
/// Floats of the destination block: range, cos, sin.
pub const DESTINATION_WIDTH: usize = 3;
/// Floats of the lidar block: shortest return, cos, sin.
pub const LIDAR_WIDTH: usize = 3;

/// Offsets of one agent's observation for a given number of slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsLayout {
    slots: usize,
}

impl ObsLayout {
    pub fn new(slots: usize) -> Self {
        ObsLayout { slots }
    }

    /// N_max.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The block of neighbour slot k (0 ≤ k < N_max − 1).
    pub fn neighbour(&self, k: usize) -> Range<usize> {
        let start = k * NEIGHBOUR_WIDTH;
        start..start + NEIGHBOUR_WIDTH
    }

    /// The neighbour slot under which agent `i` sees agent `j` (j ≠ i).
    #[inline]
    pub fn slot_of(i: usize, j: usize) -> usize {
        if j < i { j } else { j - 1 }
    }

    /// The destination block.
    pub fn destination(&self) -> Range<usize> {
        let start = (self.slots - 1) * NEIGHBOUR_WIDTH;
        start..start + DESTINATION_WIDTH
    }

    /// The lidar block.
    pub fn lidar(&self) -> Range<usize> {
        let start = self.destination().end;
        start..start + LIDAR_WIDTH
    }

    /// Floats of one agent's observation.
    pub fn width(&self) -> usize {
        self.lidar().end
    }

    /// Floats of one agent's shared (critic) observation.
    pub fn shared_width(&self) -> usize {
        self.slots * self.width()
    }

    /// A factor per feature of an observation that brings it to order one, for the networks'
    /// observation normalization (paper §IV-A): each range divided by the characteristic length
    /// of what it measures, bearings and presence flags as they are. The input LayerNorm then
    /// normalizes features of one scale; raw, the destination range (tens of metres) would
    /// dominate its statistics and squash the neighbour ranges (metres) toward zero.
    pub fn feature_scales(&self, lengths: FeatureLengths) -> Vec<f32> {
        let mut scales = vec![1.0; self.width()];
        for k in 0..self.slots - 1 {
            scales[self.neighbour(k).start] = 1.0 / lengths.neighbour;
        }
        scales[self.destination().start] = 1.0 / lengths.destination;
        scales[self.lidar().start] = 1.0 / lengths.lidar;
        scales
    }

    /// The same for a shared observation: the scales of each slot's block.
    pub fn shared_feature_scales(&self, lengths: FeatureLengths) -> Vec<f32> {
        self.feature_scales(lengths).repeat(self.slots)
    }
}

/// Characteristic lengths of the ranges an observation holds, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureLengths {
    /// Of neighbour ranges: the ideal formation's largest distance, √G(q).
    pub neighbour: f32,
    /// Of the destination range: the farthest a destination is placed.
    pub destination: f32,
    /// Of the lidar return: the lidar's range.
    pub lidar: f32,
}
