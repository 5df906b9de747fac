//! Generalized advantage estimation (Schulman et al. 2016), per agent row of a rollout chunk.
//!
//! δ_t = r_t + γ V(o_{t+1}) m_t − V(o_t) and A_t = Σ_{l ≥ 0} (γλ)^l δ_{t+l} Π_{k<l} m_{t+k},
//! where m_t = 0 when the episode ended after step t (computed backwards:
//! A_t = δ_t + γλ m_t A_{t+1}); the chunk's last value V(o_T) bootstraps the tail. Value targets
//! are A_t + V(o_t). An episode cut by the time limit is treated as ended, as the MAPPO reference
//! does: the observation after the last step is the next episode's first, whose value is not
//! the cut episode's continuation.

/// Advantages and value targets of one chunk.
///
/// `rewards` is T·rows, `values` (T+1)·rows (un-normalized), `dones` T·envs (nonzero: the
/// episode of that environment ended after step t); rows are `env · slots + slot`.
/// Writes T·rows advantages and targets.
#[allow(clippy::too_many_arguments)]
pub fn advantages(
    rewards: &[f32],
    values: &[f32],
    dones: &[u8],
    slots: usize,
    gamma: f32,
    lambda: f32,
    out_advantages: &mut [f32],
    out_targets: &mut [f32],
) {
    let rows = values.len() - rewards.len();
    let steps = rewards.len() / rows.max(1);
    let envs = rows / slots.max(1);
    debug_assert_eq!(dones.len(), steps * envs);
    let mut next = vec![0.0f32; rows];
    for t in (0..steps).rev() {
        for row in 0..rows {
            let i = t * rows + row;
            let continues = if dones[t * envs + row / slots] == 0 {
                1.0
            } else {
                0.0
            };
            let delta = rewards[i] + gamma * values[i + rows] * continues - values[i];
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

    /// The sum of discounted TD errors, straight from the definition.
    fn brute_force(r: &[f32], v: &[f32], d: &[u8], slots: usize, g: f32, l: f32) -> Vec<f32> {
        let rows = v.len() - r.len();
        let steps = r.len() / rows;
        let mut out = vec![0.0; r.len()];
        for row in 0..rows {
            for t in 0..steps {
                let (mut sum, mut weight) = (0.0f64, 1.0f64);
                for k in t..steps {
                    let i = k * rows + row;
                    let ends = d[k * (rows / slots) + row / slots] != 0;
                    let next = if ends { 0.0 } else { v[i + rows] as f64 };
                    sum += weight * (r[i] as f64 + g as f64 * next - v[i] as f64);
                    if ends {
                        break;
                    }
                    weight *= (g * l) as f64;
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
            let d: Vec<u8> = (0..steps * envs).map(|_| [0, 0, 0, 1, 2][rng.random_range(0..5)]).collect();
            let (mut a, mut targets) = (vec![0.0; r.len()], vec![0.0; r.len()]);
            advantages(&r, &v, &d, slots, 0.99, 0.95, &mut a, &mut targets);
            let expected = brute_force(&r, &v, &d, slots, 0.99, 0.95);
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
        advantages(
            &[1.0; 3],
            &[0.0, 0.0, 0.0, 10.0],
            &[0; 3],
            1,
            0.5,
            1.0,
            &mut a,
            &mut t,
        );
        assert!((a[0] - (1.0 + 0.5 + 0.25 + 1.25)).abs() < 1e-6);
    }
}
