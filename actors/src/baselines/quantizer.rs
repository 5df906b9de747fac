//! From a continuous command to the discrete action table every controller acts through.
//!
//! The classic baselines compute a continuous (speed, steering) command but the world, like the
//! learned policies, takes an index into the action table (the paper's discrete controls), so
//! the comparison is one of decisions, not of actuators. A nearest-row rounding would lose every
//! command between rows (a gentle turn would never happen); error diffusion (the sigma-delta
//! idea) keeps, per agent, the residue of past roundings and adds it to the next command, so
//! that over a few steps the actions average to the commands. A learned policy acting `dither`
//! ([`crate::Acting::Dither`]) goes through it too, with its distribution's mean command.

use sim::World;

/// One residue per agent, in fractions of the limits.
#[derive(Debug, Clone, Default)]
pub struct Quantizer {
    residue: Vec<[f32; 2]>,
}

impl Quantizer {
    /// Forgets the residues (a new episode).
    pub fn reset(&mut self, agents: usize) {
        self.residue = vec![[0.0; 2]; agents];
    }

    /// The action for agent `i` closest to `command` (as fractions of (v_max, steer_max)) plus
    /// the agent's residue, which keeps the rest (bounded to one action's span).
    pub fn action(&mut self, world: &World, i: usize, command: [f32; 2]) -> u32 {
        if self.residue.len() != world.agents() {
            self.reset(world.agents());
        }
        self.choose(&world.params().config().vehicle.actions, i, command)
    }

    /// [`Quantizer::action`] on the action table `rows` (fractions of the limits) for slot `i`
    /// of the slots last [`reset`](Quantizer::reset); a slot past them is added.
    pub fn choose(&mut self, rows: &[[f32; 2]], i: usize, command: [f32; 2]) -> u32 {
        if i >= self.residue.len() {
            self.residue.resize(i + 1, [0.0; 2]);
        }
        let r = &mut self.residue[i];
        let want = [command[0] + r[0], command[1] + r[1]];
        let (best, row) = rows
            .iter()
            .enumerate()
            .min_by(|(_, a), (_, b)| {
                let d = |row: &[f32; 2]| (row[0] - want[0]).powi(2) + (row[1] - want[1]).powi(2);
                d(a).total_cmp(&d(b))
            })
            .expect("a validated action table has rows");
        *r = [
            (want[0] - row[0]).clamp(-1.0, 1.0),
            (want[1] - row[1]).clamp(-1.0, 1.0),
        ];
        best as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// Over many steps the mean of the chosen rows equals the command, for commands between
    /// rows of the MPE table.
    #[test]
    fn actions_average_to_the_command() {
        let params = Arc::new(sim::WorldParams::new(sim::SimConfig::default()).unwrap());
        let world = World::new(Arc::clone(&params), 0, 0).unwrap();
        let rows = params.config().vehicle.actions.clone();
        for command in [[0.8f32, 0.3f32], [0.5, -0.5], [0.0, 0.25], [-0.3, 0.0]] {
            let mut q = Quantizer::default();
            let steps = 400;
            let mut sum = [0.0f32; 2];
            for _ in 0..steps {
                let row = rows[q.action(&world, 0, command) as usize];
                sum = [sum[0] + row[0], sum[1] + row[1]];
            }
            let mean = [sum[0] / steps as f32, sum[1] / steps as f32];
            assert!(
                (mean[0] - command[0]).abs() < 0.01 && (mean[1] - command[1]).abs() < 0.01,
                "{command:?}: mean {mean:?}"
            );
        }
    }
}
