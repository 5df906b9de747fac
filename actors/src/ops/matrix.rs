//! Matrix products of the network op (`network`, `gru`, `dense`), on faer, over row-major f32
//! buffers.

use faer::{Accum, MatMut, MatRef, Par};

/// dst (= or +=) lhs · rhs, on one thread: the learner and the actors each give the network one
/// core, and at the networks' sizes waking a thread pool costs more than the product (candle's
/// gemm took ~17 µs for a tiny matmul when it woke the rayon pool, ~0.5 µs on one thread).
pub fn product(dst: MatMut<'_, f32>, accum: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    faer::linalg::matmul::matmul(dst, accum, lhs, rhs, 1.0, Par::Seq);
}

/// `sums` (cols) = mᵀ 1: the sums of each column of `m` (rows × cols) over its rows, as a product
/// with `ones` (rows) — a bias's gradient.
pub fn column_sums(m: MatRef<'_, f32>, ones: &[f32], sums: &mut [f32]) {
    let cols = m.ncols();
    product(
        MatMut::from_column_major_slice_mut(sums, cols, 1),
        Accum::Replace,
        m.transpose(),
        MatRef::from_column_major_slice(ones, m.nrows(), 1),
    );
}
