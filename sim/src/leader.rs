//! The virtual leader of the leader-follower task (`scenario.task = "leader_follower"`, the
//! paper's RL baseline of §IV-C.2).
//!
//! At the episode start the ideal formation is fitted onto the spawn positions (eq. 2's best
//! rotation, translation and assignment) and the leader starts at their centroid, moving
//! straight to the destination at `scenario.leader_speed` and stopping there. Agent i's target
//! is its fitted slot carried along by the leader: s_i + (leader − start).

use crate::kinematics::length;

/// The virtual leader and the slots it carries.
#[derive(Debug, Clone, Default)]
pub(crate) struct VirtualLeader {
    start: [f32; 2],
    /// Unit vector from `start` toward the destination.
    direction: [f32; 2],
    /// Distance from `start` to the destination, where the leader stops.
    travel: f32,
    /// Each agent's fitted slot at the episode start.
    slots: Vec<[f32; 2]>,
    /// Each agent's distance to its target after the last step (d_i^{t−1} of its reward).
    pub(crate) distance_to_target: Vec<f32>,
}

impl VirtualLeader {
    /// A leader at `start` heading for `destination` (along +x if it starts there), carrying
    /// each agent's fitted slot `slots`, the agents' body centres at `centres`.
    pub(crate) fn new(
        start: [f32; 2],
        destination: [f32; 2],
        slots: Vec<[f32; 2]>,
        centres: &[[f32; 2]],
    ) -> Self {
        let (dx, dy) = (destination[0] - start[0], destination[1] - start[1]);
        let travel = length(dx, dy);
        let direction = if travel > 0.0 {
            [dx / travel, dy / travel]
        } else {
            [1.0, 0.0]
        };
        VirtualLeader {
            start,
            direction,
            travel,
            distance_to_target: slots
                .iter()
                .zip(centres)
                .map(|(s, c)| length(s[0] - c[0], s[1] - c[1]))
                .collect(),
            slots,
        }
    }

    /// The leader's position after `t` decision steps of `dt` at `speed`.
    pub(crate) fn at(&self, t: u32, dt: f32, speed: f32) -> [f32; 2] {
        let s = (t as f32 * dt * speed).min(self.travel);
        [
            self.start[0] + s * self.direction[0],
            self.start[1] + s * self.direction[1],
        ]
    }

    /// Agent i's target when the leader is at `leader`.
    pub(crate) fn target(&self, i: usize, leader: [f32; 2]) -> [f32; 2] {
        let q = self.slots[i];
        [
            q[0] + leader[0] - self.start[0],
            q[1] + leader[1] - self.start[1],
        ]
    }
}
