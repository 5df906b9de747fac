//! The observation layout (paper §II-B): everything relative, in the observing agent's frame.
//!
//! Agent i's observation, for N_max slots, is `width() = 4·(N_max − 1) + 9` floats by default,
//! and the paper's `4·(N_max − 1) + 6` with `observation.team_destination = false`:
//!
//! | offset                 | len            | content                                                    |
//! |------------------------|----------------|------------------------------------------------------------|
//! | `neighbour(k)`         | 4 per slot     | the k-th other agent, nearest first (`observation.neighbour_order`): d_ij, cos θ_ij, sin θ_ij, present |
//! | `destination()`        | 3              | D_i, cos Θ_i, sin Θ_i                                      |
//! | `team_destination()`   | 3 (default) or none | the destination seen from the team's centroid: D̄_i, cos Θ̄_i, sin Θ̄_i |
//! | `lidar()`              | 3              | d_im = min of the scan, cos θ_im, sin θ_im                 |
//!
//! Distances are in m, bearings relative to the agent's heading. The neighbours heard fill the
//! first slots nearest first by default, so a slot's content does not depend on which agent is
//! which; by index, agent j ≠ i always fills slot j (or j − 1 past i)
//! ([`ObsLayout::arrange_neighbours`]). A slot whose agent is absent
//! (disconnected, beyond the team, or dropped by the link) is all zeros, `present` = 0. A scan
//! with no return reads (R, 0, 0). An absent agent's whole row is zeros and its active mask 0.
//!
//! The team's destination block is computed from the row's own relative readings, so it needs
//! no sensing beyond the paper's §II-B: with p_j = d_ij (cos θ_ij, sin θ_ij) for each neighbour
//! heard and p_i = 0, the centroid estimate is c̄ = Σ p / (1 + heard), and the block is the
//! range and bearing of D_i (cos Θ_i, sin Θ_i) − c̄. It is the way the centroid-based navigation
//! term measures (`reward.navigation = "centroid"`, `navigation_credit = "own_move"`), which
//! the agent's own bearing stops giving once the agent has passed the destination point
//! (docs/experiments/one-recipe.md, "The shape loosens near the destination").
//!
//! Bearings are encoded as (cos, sin) rather than an angle: the pair is continuous where the
//! angle wraps at ±π (a neighbour straight behind would otherwise flip between −π and π), is
//! bounded like the other inputs after normalization, and is what the geometry gives directly —
//! the rotated unit vector — with no atan2 on the hot path.
//!
//! The centralized critic's shared observation of agent i is `shared_width() = N_max · width()`:
//! agent i's own observation first, then those of the other slots in index order (agent-specific
//! global state, as the MAPPO reference recommends), zeros for absent agents.
//!
//! In the leader-follower task (`scenario.task = "leader_follower"`) a follower sees the virtual
//! leader in neighbour slot 0 (the other neighbour slots stay empty), its target in the
//! destination block, and its lidar.
//!
//! [`World::observe`](crate::World::observe) fills the rows of one environment with the writer
//! beside this layout, drawing the optional sensing noise and link dropout (`sensing.*`) from
//! the episode's generator.

use rand::RngExt;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;
use std::ops::Range;

use crate::config::{NeighbourOrder, SensingConfig, SimConfig};
use crate::kinematics::{VehicleState, length};
use crate::leader::VirtualLeader;
use crate::lidar::{Lidar, NearestReturn};

/// The `active` value of a slot at an observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Presence {
    /// No agent: the slot is empty, or its agent disconnected. Nothing follows for it.
    Absent = 0,
    /// The agent acts on this observation.
    Acts = 1,
    /// A car frozen where it crashed (`vehicle.on_collision = "freeze"`): it stays in the world,
    /// an obstacle to the others, and is still paid (its slot's share of the formation), so its
    /// return runs on to the episode's end; its actions do nothing, so no policy trains on them.
    Frozen = 2,
}

impl Presence {
    /// Whether an active-mask byte holds an agent, acting or frozen: its return runs on.
    pub fn is_present(byte: u8) -> bool {
        byte != Presence::Absent as u8
    }

    /// Whether an active-mask byte's agent acts on its observation: a policy trains on it.
    pub fn acts(byte: u8) -> bool {
        byte == Presence::Acts as u8
    }
}

/// Floats per neighbour slot: range, cos, sin, present.
pub const NEIGHBOUR_WIDTH: usize = 4;
/// Floats of the destination block: range, cos, sin.
pub const DESTINATION_WIDTH: usize = 3;
/// Floats of the lidar block: shortest return, cos, sin.
pub const LIDAR_WIDTH: usize = 3;

/// Offsets of one agent's observation for a given number of slots, with or without the team's
/// destination block ([`ObsLayout::of`] reads both from a configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsLayout {
    slots: usize,
    team_destination: bool,
}

impl ObsLayout {
    pub fn new(slots: usize, team_destination: bool) -> Self {
        ObsLayout {
            slots,
            team_destination,
        }
    }

    /// The layout of one agent's observation in a scenario.
    pub fn of(config: &SimConfig) -> Self {
        ObsLayout::new(config.slots(), config.observation.team_destination)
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

    /// Lays out the neighbour blocks of one observation row, written by index
    /// ([`ObsLayout::slot_of`], an absent agent's block zero), in `order`: the one place the
    /// simulator and a deployed vehicle's runtime order what an agent hears.
    pub fn arrange_neighbours(&self, row: &mut [f32], order: NeighbourOrder) {
        let (blocks, _) =
            row[..(self.slots - 1) * NEIGHBOUR_WIDTH].as_chunks_mut::<NEIGHBOUR_WIDTH>();
        let absent = |block: &[f32; NEIGHBOUR_WIDTH]| block[3] != 1.0;
        // Both sorts are stable, so blocks that compare equal keep their index order.
        match order {
            NeighbourOrder::ByIndex => {}
            NeighbourOrder::Packed => blocks.sort_by_key(absent),
            NeighbourOrder::ByRange => {
                blocks.sort_by(|a, b| absent(a).cmp(&absent(b)).then(a[0].total_cmp(&b[0])))
            }
        }
    }

    /// The destination block.
    pub fn destination(&self) -> Range<usize> {
        let start = (self.slots - 1) * NEIGHBOUR_WIDTH;
        start..start + DESTINATION_WIDTH
    }

    /// The block of the destination seen from the team's centroid, if the layout has one.
    pub fn team_destination(&self) -> Option<Range<usize>> {
        let start = self.destination().end;
        self.team_destination
            .then_some(start..start + DESTINATION_WIDTH)
    }

    /// The lidar block.
    pub fn lidar(&self) -> Range<usize> {
        let start = self
            .team_destination()
            .map_or(self.destination().end, |block| block.end);
        start..start + LIDAR_WIDTH
    }

    /// Fills the team's destination block of one observation row (if the layout has one) from
    /// the row's neighbour and destination blocks, as the module documentation writes it.
    pub fn write_team_destination(&self, row: &mut [f32]) {
        let Some(block) = self.team_destination() else {
            return;
        };
        let point = |b: &[f32]| [b[0] * b[1], b[0] * b[2]];
        let (mut sum, mut members) = ([0.0f32; 2], 1.0f32);
        for k in 0..self.slots - 1 {
            let neighbour = &row[self.neighbour(k)];
            if neighbour[3] == 1.0 {
                let [x, y] = point(neighbour);
                sum = [sum[0] + x, sum[1] + y];
                members += 1.0;
            }
        }
        let destination = point(&row[self.destination()]);
        let (dx, dy) = (
            destination[0] - sum[0] / members,
            destination[1] - sum[1] / members,
        );
        let d = length(dx, dy);
        let bearing = if d > 0.0 {
            [dx / d, dy / d]
        } else {
            [1.0, 0.0]
        };
        row[block].copy_from_slice(&[d, bearing[0], bearing[1]]);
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
        if let Some(block) = self.team_destination() {
            scales[block.start] = 1.0 / lengths.destination;
        }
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

/// One environment as its agents sense it, read by [`ObservationWriter::write`].
pub(crate) struct Scene<'a> {
    /// Every agent's rear-axle state (for its heading), N of them.
    pub vehicles: &'a [VehicleState],
    /// Every agent's body centre.
    pub centres: &'a [[f32; 2]],
    pub active: &'a [bool],
    pub destination: [f32; 2],
    /// The leader-follower task's leader and where it is now; `None` in the formation task.
    pub leader: Option<(&'a VirtualLeader, [f32; 2])>,
    pub lidar: LidarReadings<'a>,
}

/// What the lidar blocks are written from.
pub(crate) enum LidarReadings<'a> {
    /// Every agent's shortest return (read for the active agents).
    Nearest(&'a [Option<NearestReturn>]),
    /// Every agent's whole scan, read past the teammates it hears this step, at the ranges and
    /// bearings its neighbour blocks give (`lidar.mask_teammates`), as a deployed car's
    /// runtime reads a scan past the neighbours of its message. A reading already in
    /// `readings` (the contact reading of an agent inside an obstacle) stands; the others are
    /// written there.
    PastHeardTeammates {
        lidar: &'a Lidar,
        scans: &'a [Vec<f32>],
        readings: &'a mut [Option<NearestReturn>],
    },
}

/// Writes the observations of the layout above, with the scenario's sensing, resolved once.
#[derive(Debug)]
pub(crate) struct ObservationWriter {
    layout: ObsLayout,
    range_noise: Option<Normal<f32>>,
    bearing_noise: Option<Normal<f32>>,
    /// Probability that an agent does not hear a given neighbour in a step.
    link_dropout: f32,
    neighbour_order: NeighbourOrder,
    /// What a scan with no return reads, m.
    lidar_range: f32,
}

impl ObservationWriter {
    pub(crate) fn new(
        layout: ObsLayout,
        sensing: &SensingConfig,
        neighbour_order: NeighbourOrder,
        lidar_range: f32,
    ) -> Self {
        let noise = |std: f32| {
            (std > 0.0).then(|| Normal::new(0.0, std).expect("std validated finite and > 0"))
        };
        ObservationWriter {
            layout,
            range_noise: noise(sensing.range_noise_std),
            bearing_noise: noise(sensing.bearing_noise_std),
            link_dropout: sensing.link_dropout,
            neighbour_order,
            lidar_range,
        }
    }

    /// Writes every slot's observation (N_max rows of `width()`), shared observation (N_max rows
    /// of `shared_width()`) and active mask (N_max entries) of `scene`; noise and dropout come
    /// from `rng`.
    pub(crate) fn write(
        &self,
        mut scene: Scene<'_>,
        rng: &mut Pcg64Mcg,
        obs: &mut [f32],
        shared: &mut [f32],
        active: &mut [u8],
    ) {
        let layout = self.layout;
        let (w, slots, n) = (layout.width(), layout.slots(), scene.centres.len());
        debug_assert_eq!(obs.len(), slots * w);
        debug_assert_eq!(shared.len(), slots * layout.shared_width());
        debug_assert_eq!(active.len(), slots);
        for i in 0..slots {
            let row = &mut obs[i * w..(i + 1) * w];
            if i >= n || !scene.active[i] {
                row.fill(0.0);
                active[i] = Presence::Absent as u8;
                continue;
            }
            active[i] = Presence::Acts as u8;
            let me = scene.centres[i];
            let (sin_t, cos_t) = scene.vehicles[i].theta.sin_cos();
            // (range, cos, sin) of a point in agent i's frame, with the configured sensing noise.
            let relative = |target: [f32; 2], rng: &mut Pcg64Mcg| -> [f32; 3] {
                let (dx, dy) = (target[0] - me[0], target[1] - me[1]);
                let d = length(dx, dy);
                let (mut c, mut s) = if d > 0.0 {
                    ((dx * cos_t + dy * sin_t) / d, (dy * cos_t - dx * sin_t) / d)
                } else {
                    (1.0, 0.0)
                };
                let mut range = d;
                if let Some(noise) = &self.range_noise {
                    // A measured range is never negative.
                    range = (range + noise.sample(rng)).max(0.0);
                }
                if let Some(noise) = &self.bearing_noise {
                    let (se, ce) = noise.sample(rng).sin_cos();
                    (c, s) = (c * ce - s * se, s * ce + c * se);
                }
                [range, c, s]
            };
            if let Some((leader, at)) = scene.leader {
                // Leader-follower: the leader in slot 0, the agent's target as its destination.
                row.fill(0.0);
                let [range, c, s] = relative(at, rng);
                row[layout.neighbour(0)].copy_from_slice(&[range, c, s, 1.0]);
                let target = relative(leader.target(i, at), rng);
                row[layout.destination()].copy_from_slice(&target);
            } else {
                for j in (0..slots).filter(|&j| j != i) {
                    let block = &mut row[layout.neighbour(ObsLayout::slot_of(i, j))];
                    let heard = j < n
                        && scene.active[j]
                        && !(self.link_dropout > 0.0 && rng.random::<f32>() < self.link_dropout);
                    if heard {
                        let [range, c, s] = relative(scene.centres[j], rng);
                        block.copy_from_slice(&[range, c, s, 1.0]);
                    } else {
                        block.fill(0.0);
                    }
                }
                layout.arrange_neighbours(row, self.neighbour_order);
                let dest = relative(scene.destination, rng);
                row[layout.destination()].copy_from_slice(&dest);
                layout.write_team_destination(row);
            }

            let reading = match &mut scene.lidar {
                LidarReadings::Nearest(nearest) => nearest[i],
                LidarReadings::PastHeardTeammates {
                    lidar,
                    scans,
                    readings,
                } => {
                    if readings[i].is_none() {
                        let heard: Vec<[f32; 2]> = (0..slots - 1)
                            .map(|k| &row[layout.neighbour(k)])
                            .filter(|block| block[3] == 1.0)
                            .map(|block| [block[0] * block[1], block[0] * block[2]])
                            .collect();
                        readings[i] = lidar.nearest_in(&scans[i], &heard);
                    }
                    readings[i]
                }
            };
            let lidar_block = match reading {
                Some(hit) => {
                    let (s, c) = hit.bearing.sin_cos();
                    [hit.distance, c, s]
                }
                None => [self.lidar_range, 0.0, 0.0],
            };
            row[layout.lidar()].copy_from_slice(&lidar_block);
        }
        let sw = layout.shared_width();
        for i in 0..slots {
            let out = &mut shared[i * sw..(i + 1) * sw];
            if !Presence::is_present(active[i]) {
                out.fill(0.0);
                continue;
            }
            out[..w].copy_from_slice(&obs[i * w..(i + 1) * w]);
            let others = (0..slots).filter(|&j| j != i);
            for (block, j) in out[w..].chunks_exact_mut(w).zip(others) {
                block.copy_from_slice(&obs[j * w..(j + 1) * w]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Six slots, so five neighbour blocks; agents heard at ranges 3, 1, 1 (slots 1, 2, 4) and
    /// slots 0 and 3 absent.
    fn row_by_index(layout: ObsLayout) -> Vec<f32> {
        let mut row = vec![0.0; layout.width()];
        for (slot, block) in [
            (1, [3.0, 1.0, 0.0, 1.0]),
            (2, [1.0, 0.0, 1.0, 1.0]),
            (4, [1.0, 0.0, -1.0, 1.0]),
        ] {
            row[layout.neighbour(slot)].copy_from_slice(&block);
        }
        row[layout.destination()].copy_from_slice(&[7.0, 0.6, 0.8]);
        row
    }

    fn blocks(layout: ObsLayout, row: &[f32]) -> Vec<Vec<f32>> {
        (0..layout.slots() - 1)
            .map(|k| row[layout.neighbour(k)].to_vec())
            .collect()
    }

    #[test]
    fn each_order_lays_out_the_neighbours_heard_and_leaves_the_rest_of_the_row() {
        let layout = ObsLayout::new(6, true);
        let zero = vec![0.0; NEIGHBOUR_WIDTH];
        let far = vec![3.0, 1.0, 0.0, 1.0];
        let (left, right) = (vec![1.0, 0.0, 1.0, 1.0], vec![1.0, 0.0, -1.0, 1.0]);
        for (order, expected) in [
            (NeighbourOrder::ByIndex, [&zero, &far, &left, &zero, &right]),
            (NeighbourOrder::Packed, [&far, &left, &right, &zero, &zero]),
            // Nearest first; the two at 1 m keep their index order.
            (NeighbourOrder::ByRange, [&left, &right, &far, &zero, &zero]),
        ] {
            let mut row = row_by_index(layout);
            layout.arrange_neighbours(&mut row, order);
            let expected: Vec<Vec<f32>> = expected.into_iter().cloned().collect();
            assert_eq!(blocks(layout, &row), expected, "{order:?}");
            let rest = layout.destination().start;
            assert_eq!(row[rest..], row_by_index(layout)[rest..], "{order:?}");
        }
    }
}
