//! Recurrent data chunks (the MAPPO reference's `data_chunk_length`): how rollout chunks of T
//! steps become training sequences of L steps, for MAPPO's update and for distillation alike.
//!
//! Every chunk is cut into T / L sequences. A sequence starts from the GRU state the network
//! had there: the chunk carries it at step 0; at step kL it is recomputed by running the network
//! over the chunk (without gradients) from that state — with the very network that collected
//! the chunk (sync mode), the recomputation is exact. Masks reset the state at episode starts.

use candle_core::{Device, Tensor};

use actors::policy::ActorCritic;
use shm_schema::rollout_chunk::ChunkView;

/// How chunks of T steps and `rows` agent rows become sequences of `len` steps.
#[derive(Clone, Copy)]
pub(crate) struct SequenceLayout {
    pub len: usize,
    /// T / len.
    pub per_chunk: usize,
    pub rows: usize,
}

impl SequenceLayout {
    /// Rows of `width` values from step-major chunk sections ((T or more) · rows · width each)
    /// to one (len · sequences, width) array: row t · sequences + s is step t of sequence s,
    /// sequences numbered (k, chunk, row) for the k-th `len` steps of a chunk. Chunks come in
    /// the order of their environments, so the numbering is the environments' whatever the
    /// actors that stepped them: the same minibatches from the same seed with one actor or two.
    pub fn time_major(&self, sources: &[&[f32]], width: usize) -> Vec<f32> {
        let span = self.rows * width;
        let mut out = Vec::with_capacity(self.len * sources.len() * self.per_chunk * span);
        for t in 0..self.len {
            for k in 0..self.per_chunk {
                let at = (k * self.len + t) * span;
                for src in sources {
                    out.extend_from_slice(&src[at..at + span]);
                }
            }
        }
        out
    }
}

/// A chunk's episode masks, step-major (T · rows): 0 where an episode starts at step t (its
/// environment was done at t − 1), else 1.
pub(crate) fn episode_masks(chunk: &ChunkView<'_>) -> Vec<f32> {
    let d = chunk.header.dims;
    let (steps, slots, envs) = (d.steps as usize, d.slots as usize, d.envs as usize);
    let rows = envs * slots;
    (0..steps * rows)
        .map(|i| {
            let (t, row) = (i / rows, i % rows);
            let starts = t > 0 && chunk.dones[(t - 1) * envs + row / slots] != 0;
            if starts { 0.0 } else { 1.0 }
        })
        .collect()
}

/// Which of the two networks a sequence runs through.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Network {
    /// The actor, on the agents' observations.
    Actor,
    /// The critic, on the shared observations.
    Critic,
}

/// The start state of every sequence of `chunks` (each with its episode masks), of `len`
/// steps, in the order [`SequenceLayout::time_major`] numbers them: for k = 0 each chunk's
/// stored state, then for each later k the state after step kL − 1, recomputed.
pub(crate) fn start_states<'c, 'v: 'c>(
    net: &ActorCritic,
    network: Network,
    chunks: impl IntoIterator<Item = (&'c ChunkView<'v>, &'c Vec<f32>)>,
    len: usize,
    device: &Device,
) -> candle_core::Result<Vec<f32>> {
    // by_k[k] holds the start states of every chunk's k-th sequences, chunk after chunk.
    let mut by_k: Vec<Vec<f32>> = Vec::new();
    for (chunk, masks) in chunks {
        let d = chunk.header.dims;
        let (steps, rows, hidden) = (
            d.steps as usize,
            (d.envs * d.slots) as usize,
            d.hidden as usize,
        );
        let (input, width, stored) = match network {
            Network::Actor => (chunk.obs, d.obs_width as usize, chunk.actor_hidden),
            Network::Critic => (
                chunk.shared_obs,
                d.shared_width as usize,
                chunk.critic_hidden,
            ),
        };
        let per_chunk = steps / len;
        by_k.resize_with(per_chunk.max(by_k.len()), Vec::new);
        by_k[0].extend_from_slice(stored);
        if per_chunk > 1 {
            let mask = Tensor::from_slice(masks, (steps * rows, 1), device)?;
            let x = Tensor::from_slice(
                &input[..steps * rows * width],
                (steps * rows, width),
                device,
            )?;
            let h = Tensor::from_slice(stored, (rows, hidden), device)?;
            let (_, states) = match network {
                Network::Actor => net.actor_sequence(&x, &h, &mask, steps)?,
                Network::Critic => net.critic_sequence(&x, &h, &mask, steps)?,
            };
            for (k, starts) in by_k.iter_mut().enumerate().take(per_chunk).skip(1) {
                let after = states.narrow(0, (k * len - 1) * rows, rows)?;
                starts.extend(after.flatten_all()?.to_vec1::<f32>()?);
            }
        }
    }
    Ok(by_k.concat())
}
