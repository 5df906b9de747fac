//! The networks' fused CPU op: the whole recurrent network, forward and backward, as one candle
//! `CustomOp3` ([`Network`], `network.rs`), built from the layers' kernels over row-major
//! buffers:
//!
//! - the GRU over a whole chunk of steps, with backpropagation through time in one pass
//!   (`gru.rs`);
//! - the hidden layers, Linear → ReLU → LayerNorm, and the heads' Linear (`dense.rs`);
//! - LayerNorm over the last dimension (`layer_norm.rs`);
//!
//! and what they share: the element-wise kernels compiled for the CPU's vector extensions
//! (`vector_math.rs`), faer's matrix products over row-major buffers (`matrix.rs`), the reading
//! of candle's CPU storage (`cpu_storage.rs`), and, for the tests, the checks against the same
//! computation composed of candle's ops and against finite differences (`op_checks.rs`).

mod cpu_storage;
mod dense;
mod gru;
mod layer_norm;
mod matrix;
mod network;
#[cfg(test)]
mod op_checks;
mod vector_math;

pub(crate) use network::{HIDDEN_LAYERS, Network, NetworkShape};
