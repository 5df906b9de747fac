//! Generalized advantage estimation (Schulman et al. 2016), per agent row of a rollout chunk.
//!
//! δ_t = r_t + γ V_next − V(o_t) and A_t = δ_t + γλ c_t A_{t+1} (computed backwards), value
//! targets A_t + V(o_t), where what follows step t decides V_next and whether the sum goes on
//! (c_t = 1) or stops (c_t = 0):
//!
//! | after step t | V_next | c_t |
//! |---|---|---|
//! | the episode goes on and the agent is still present | V(o_{t+1}) | 1 |
//! | the episode was **terminated** (the team arrived) | 0 | 0 |
//! | the episode was **truncated** by the time limit | V(s_T), the critic's value of the final observation | 0 |
//! | the agent left (disconnected): present at t, absent at t + 1 | 0 | 0 |
//!
//! A truncated episode would have gone on: its continuation is worth V(s_T), which the actor
//! computes before the environment resets (the chunk's `truncation_values`); treating it as an
//! end (as the MAPPO reference does) teaches the critic that the time limit is a wall, and in the
//! many episodes that end by the limit biases every advantage near it. An agent that leaves
//! has nothing after its last step; bootstrapping it from the value of its zeroed slot would
//! use a number no loss ever trained. The chunk's last value V(o_T) bootstraps its tail.
//!
//! A car frozen where it crashed ([`sim::Presence::Frozen`]) has not left: it stays in the world
//! and is paid its slot's share of the formation every step to the episode's end, so its return
//! runs on through its frozen steps, and the crash costs what the wreck costs the car. Were its
//! return to end at the crash, the crash would cost β once and end every later penalty — worth
//! more than driving on in a team that formed badly, an incentive that fed on itself and made a
//! car team's training collapse (docs/experiments/cars.md).

use sim::Presence;

/// One chunk's inputs to [`advantages`]; rows are `env · slots + slot`.
#[derive(Debug, Clone, Copy)]
pub struct ChunkReturns<'a> {
    /// T·rows rewards.
    pub rewards: &'a [f32],
    /// (T+1)·rows values of the observations (un-normalized).
    pub values: &'a [f32],
    /// T·rows values of the final observation of an episode truncated after step t (read only
    /// where that environment's done is 2).
    pub truncation_values: &'a [f32],
    /// T·envs: 0 running, 1 terminated, 2 truncated after step t.
    pub dones: &'a [u8],
    /// (T+1)·rows: the agent's [`sim::Presence`] at o_t.
    pub active: &'a [u8],
    pub slots: usize,
}

/// Writes T·rows advantages and value targets of `chunk`.
pub fn advantages(
    chunk: &ChunkReturns<'_>,
    gamma: f32,
    lambda: f32,
    out_advantages: &mut [f32],
    out_targets: &mut [f32],
) {
    let ChunkReturns {
        rewards,
        values,
        truncation_values,
        dones,
        active,
        slots,
    } = *chunk;
    let rows = values.len() - rewards.len();
    let steps = rewards.len() / rows.max(1);
    let envs = rows / slots.max(1);
    debug_assert_eq!(dones.len(), steps * envs);
    debug_assert_eq!(active.len(), (steps + 1) * rows);
    debug_assert_eq!(truncation_values.len(), steps * rows);
    let mut next = vec![0.0f32; rows];
    for t in (0..steps).rev() {
        for row in 0..rows {
            let i = t * rows + row;
            let (next_value, continues) = match dones[t * envs + row / slots] {
                1 => (0.0, 0.0),
                2 => (truncation_values[i], 0.0),
                _ if !Presence::is_present(active[i + rows]) => (0.0, 0.0),
                _ => (values[i + rows], 1.0),
            };
            let delta = rewards[i] + gamma * next_value - values[i];
            next[row] = delta + gamma * lambda * continues * next[row];
            out_advantages[i] = next[row];
            out_targets[i] = next[row] + values[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// What follows step k of `row`, straight from the table in the module doc: the value to
    /// bootstrap from and whether the episode of this agent goes on.
    fn after(c: &ChunkReturns<'_>, rows: usize, k: usize, row: usize) -> (f64, bool) {
        let i = k * rows + row;
        let done = c.dones[k * (rows / c.slots) + row / c.slots];
        if done == 1 {
            (0.0, false)
        } else if done == 2 {
            (c.truncation_values[i] as f64, false)
        } else if !Presence::is_present(c.active[i + rows]) {
            (0.0, false)
        } else {
            (c.values[i + rows] as f64, true)
        }
    }

    /// The sum of discounted TD errors, forward from each step to the end of its episode.
    fn brute_force(c: &ChunkReturns<'_>, g: f64, l: f64) -> Vec<f32> {
        let rows = c.values.len() - c.rewards.len();
        let steps = c.rewards.len() / rows;
        let mut out = vec![0.0; c.rewards.len()];
        for row in 0..rows {
            for t in 0..steps {
                let (mut sum, mut weight) = (0.0f64, 1.0f64);
                for k in t..steps {
                    let i = k * rows + row;
                    let (next, goes_on) = after(c, rows, k, row);
                    sum += weight * (c.rewards[i] as f64 + g * next - c.values[i] as f64);
                    if !goes_on {
                        break;
                    }
                    weight *= g * l;
                }
                out[t * rows + row] = sum as f32;
            }
        }
        out
    }

    proptest! {
        #[test]
        fn matches_the_definition(
            steps in 1usize..12,
            envs in 1usize..3,
            slots in 1usize..4,
            seed in any::<u64>(),
        ) {
            use rand::{RngExt, SeedableRng};
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
            let rows = envs * slots;
            let r: Vec<f32> = (0..steps * rows).map(|_| rng.random_range(-1.0..1.0)).collect();
            let v: Vec<f32> = (0..(steps + 1) * rows).map(|_| rng.random_range(-5.0..5.0)).collect();
            let tv: Vec<f32> = (0..steps * rows).map(|_| rng.random_range(-5.0..5.0)).collect();
            let d: Vec<u8> = (0..steps * envs).map(|_| [0, 0, 0, 1, 2][rng.random_range(0..5)]).collect();
            let active: Vec<u8> = (0..(steps + 1) * rows).map(|_| [0, 1, 1, 1, 1, 2][rng.random_range(0..6)]).collect();
            let chunk = ChunkReturns {
                rewards: &r,
                values: &v,
                truncation_values: &tv,
                dones: &d,
                active: &active,
                slots,
            };
            let (mut a, mut targets) = (vec![0.0; r.len()], vec![0.0; r.len()]);
            advantages(&chunk, 0.99, 0.95, &mut a, &mut targets);
            let expected = brute_force(&chunk, 0.99, 0.95);
            for i in 0..r.len() {
                prop_assert!((a[i] - expected[i]).abs() < 1e-4, "{i}: {} vs {}", a[i], expected[i]);
                prop_assert!((targets[i] - a[i] - v[i]).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn lambda_one_without_ends_gives_the_discounted_return_minus_the_value() {
        // One row, rewards 1, values 0 except the bootstrap 10: A_0 = 1 + γ + γ² + γ³·10.
        let (mut a, mut t) = (vec![0.0; 3], vec![0.0; 3]);
        let chunk = ChunkReturns {
            rewards: &[1.0; 3],
            values: &[0.0, 0.0, 0.0, 10.0],
            truncation_values: &[0.0; 3],
            dones: &[0; 3],
            active: &[1; 4],
            slots: 1,
        };
        advantages(&chunk, 0.5, 1.0, &mut a, &mut t);
        assert!((a[0] - (1.0 + 0.5 + 0.25 + 1.25)).abs() < 1e-6);
    }

    /// One environment of two agents over six steps, λ = 1, γ = 0.5, every reward 1 and every
    /// value 0 except where said: episode A is truncated after step 1 (the final observation
    /// worth 8), episode B arrives after step 3, episode C runs from step 4 to the chunk's end
    /// (bootstrap V(o_6) = 4); agent 1 disconnects after step 4. By hand:
    /// - agent 0: A_0 = 1 + ½(1 + ½·8) = 3.5, A_1 = 1 + ½·8 = 5 (truncation: V(s_T), not 0);
    ///   A_2 = 1 + ½ = 1.5, A_3 = 1 (arrival: nothing after); A_4 = 1 + ½(1 + ½·4) = 2.5,
    ///   A_5 = 1 + ½·4 = 3.
    /// - agent 1: as agent 0 up to step 3; A_4 = 1 (it leaves: no bootstrap); at step 5 it is
    ///   absent, nothing follows either (A_5 = 1), and the sample is masked out of every loss.
    #[test]
    fn a_truncation_bootstraps_an_arrival_ends_and_a_departure_ends_the_agents_return() {
        let (steps, rows) = (6, 2);
        let mut values = vec![0.0f32; (steps + 1) * rows];
        values[steps * rows] = 4.0;
        values[steps * rows + 1] = 4.0;
        let mut truncation_values = vec![0.0f32; steps * rows];
        truncation_values[rows] = 8.0;
        truncation_values[rows + 1] = 8.0;
        let mut active = vec![1u8; (steps + 1) * rows];
        active[5 * rows + 1] = 0;
        active[6 * rows + 1] = 0;
        let chunk = ChunkReturns {
            rewards: &[1.0; 12],
            values: &values,
            truncation_values: &truncation_values,
            dones: &[0, 2, 0, 1, 0, 0],
            active: &active,
            slots: 2,
        };
        let (mut a, mut t) = (vec![0.0; steps * rows], vec![0.0; steps * rows]);
        advantages(&chunk, 0.5, 1.0, &mut a, &mut t);
        let agent = |slot: usize| -> Vec<f32> { (0..steps).map(|k| a[k * rows + slot]).collect() };
        assert_eq!(agent(0), [3.5, 5.0, 1.5, 1.0, 2.5, 3.0]);
        assert_eq!(agent(1), [3.5, 5.0, 1.5, 1.0, 1.0, 1.0]);
        assert_eq!(brute_force(&chunk, 0.5, 1.0), a);
    }

    /// One car over four steps, λ = 1, γ = 0.5, every value 0 but the bootstrap V(o_4) = −2: it
    /// crashes on step 1 (paid −10) and is frozen from o_2 on, paid −1 a step for the wreck's
    /// share of the formation. Its return runs on to the bootstrap: A_3 = A_2 = −1 + ½·(−2) = −2,
    /// A_1 = −10 + ½·(−2) = −11, A_0 = 1 + ½·(−11) = −4.5 — where a return ended at the crash
    /// would give A_1 = −10 and A_0 = −4, the crash cheaper than the wreck it leaves.
    #[test]
    fn a_frozen_cars_return_runs_on_through_its_frozen_steps() {
        let (f, acts) = (Presence::Frozen as u8, Presence::Acts as u8);
        let chunk = ChunkReturns {
            rewards: &[1.0, -10.0, -1.0, -1.0],
            values: &[0.0, 0.0, 0.0, 0.0, -2.0],
            truncation_values: &[0.0; 4],
            dones: &[0; 4],
            active: &[acts, acts, f, f, f],
            slots: 1,
        };
        let (mut a, mut t) = (vec![0.0; 4], vec![0.0; 4]);
        advantages(&chunk, 0.5, 1.0, &mut a, &mut t);
        assert_eq!(a, [-4.5, -11.0, -2.0, -2.0]);
        assert_eq!(brute_force(&chunk, 0.5, 1.0), a);
    }
}
