//! The networks' fused CPU ops, one file per op, each a candle `CustomOp3` with its own
//! backward pass:
//!
//! - [`gru_sequence`]: the GRU over a whole chunk of steps, with backpropagation through time
//!   in one pass (`gru.rs`);
//! - [`dense_relu_norm`]: one hidden layer, Linear → ReLU → LayerNorm (`dense.rs`);
//! - [`layer_norm`]: LayerNorm over the last dimension (`layer_norm.rs`);
//!
//! and what they share: the element-wise kernels compiled for the CPU's vector extensions
//! (`vector_math.rs`), faer's matrix products over row-major buffers (`matrix.rs`), the reading
//! of candle's CPU storage (`cpu_storage.rs`), and, for their tests, the checks against the same
//! computation composed of candle's ops and against finite differences (`op_checks.rs`).

mod cpu_storage;
mod dense;
mod gru;
mod layer_norm;
mod matrix;
#[cfg(test)]
mod op_checks;
mod vector_math;

pub(crate) use dense::dense_relu_norm;
pub(crate) use gru::gru_sequence;
pub(crate) use layer_norm::layer_norm;
