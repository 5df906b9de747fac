//! Matrix products of the fused ops (`gru`, `dense`), on faer, over row-major f32 buffers.

use faer::{Accum, MatMut, MatRef, Par};

/// dst (= or +=) lhs · rhs, on one thread: the learner and the actors each give the network one
/// core, and at the networks' sizes waking a thread pool costs more than the product (candle's
/// gemm took ~17 µs for a tiny matmul when it woke the rayon pool, ~0.5 µs on one thread).
pub fn product(dst: MatMut<'_, f32>, accum: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    faer::linalg::matmul::matmul(dst, accum, lhs, rhs, 1.0, Par::Seq);
}

/// A `rows` × `cols` view of a row-major buffer whose rows start `stride` elements apart.
pub fn strided(slice: &[f32], rows: usize, cols: usize, stride: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(slice, rows, cols, stride)
}

/// The same, writable. Built as the transpose of a column-major view: faer 0.24.4's
/// `MatMut::from_row_major_slice_with_stride_mut` swaps the strides (it lays the rows out as
/// columns), where its read-only twin does not; a test below holds both to the layout.
pub fn strided_mut(slice: &mut [f32], rows: usize, cols: usize, stride: usize) -> MatMut<'_, f32> {
    MatMut::from_column_major_slice_with_stride_mut(slice, cols, rows, stride).transpose_mut()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_views_address_row_major_elements() {
        let (rows, cols, stride) = (3, 2, 5);
        let data: Vec<f32> = (0..rows * stride).map(|k| k as f32).collect();
        let view = strided(&data, rows, cols, stride);
        let mut written = vec![0f32; rows * stride];
        let mut target = strided_mut(&mut written, rows, cols, stride);
        for i in 0..rows {
            for j in 0..cols {
                assert_eq!(view[(i, j)], (i * stride + j) as f32);
                target[(i, j)] = 1.0 + (i * stride + j) as f32;
            }
        }
        for (k, &w) in written.iter().enumerate() {
            let expected = if k % stride < cols {
                1.0 + k as f32
            } else {
                0.0
            };
            assert_eq!(w, expected, "element {k}");
        }
    }
}
