use candle_core::{Device, Tensor};
use faer::{Accum, MatMut, MatRef, Par};
use std::time::Instant;
fn main() {
    for (m, k, n) in [
        (1280usize, 65usize, 192usize),
        (1280, 192, 64),
        (192, 12800, 65),
        (12800, 64, 192),
    ] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0f32; m * n];
        let reps = 200;
        let t = Instant::now();
        for _ in 0..reps {
            let am = MatRef::from_row_major_slice(&a, m, k);
            let bm = MatRef::from_row_major_slice(&b, k, n);
            let cm = MatMut::from_row_major_slice_mut(&mut c, m, n);
            faer::linalg::matmul::matmul(cm, Accum::Replace, am, bm, 1.0f32, Par::Seq);
        }
        let faer_s = t.elapsed().as_secs_f64() / reps as f64;
        let at = Tensor::from_slice(&a, (m, k), &Device::Cpu).unwrap();
        let bt = Tensor::from_slice(&b, (k, n), &Device::Cpu).unwrap();
        let t = Instant::now();
        for _ in 0..reps {
            let _ = at.matmul(&bt).unwrap();
        }
        let candle_s = t.elapsed().as_secs_f64() / reps as f64;
        let gflop = 2.0 * (m * k * n) as f64 / 1e9;
        println!(
            "{m}x{k}x{n}: faer {:.1} GFLOP/s, candle {:.1} GFLOP/s",
            gflop / faer_s,
            gflop / candle_s
        );
    }
}
