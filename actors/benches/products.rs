//! Criterion bench of faer's matrix products alone at the shapes of one training pass of each
//! network (forward and backward over the `relform bench train` batch: 12 800 agent samples,
//! chunks of 10 steps), on one thread as the network op runs them, with the pass's FLOPs as
//! the throughput: the ceiling against which docs/BENCHMARKS.md sets the learner's sustained
//! GFLOP/s.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use faer::{Accum, MatMut, MatRef, Par};

/// Agent samples of a pass, and the chunk length that splits them into sequences.
const ROWS: usize = 12_800;
const STEPS: usize = 10;
const HIDDEN: usize = 64;

/// One product of a pass: its (m, k, n), and which of a Linear's three products it is.
#[derive(Clone, Copy)]
enum Product {
    /// y (m × n) = x (m × k) · Wᵀ, W row-major (n × k).
    Forward(usize, usize, usize),
    /// ∂W (n × k) = ∂yᵀ · x, for the forward (m, k, n).
    WeightGradient(usize, usize, usize),
    /// ∂x (m × k) = ∂y · W, for the forward (m, k, n).
    InputGradient(usize, usize, usize),
}

/// Every product of one forward and backward of a network with `inputs` and `outputs` (the
/// layers of `actors/src/policy.rs`; the GRU's recurrence one product per step each way).
fn pass(inputs: usize, outputs: usize) -> Vec<Product> {
    let batch = ROWS / STEPS;
    let mut linears = vec![
        (ROWS, inputs, HIDDEN),
        (ROWS, HIDDEN, HIDDEN),
        (ROWS, HIDDEN, HIDDEN),
    ];
    linears.push((ROWS, HIDDEN, 3 * HIDDEN)); // the GRU's input projection
    linears.push((ROWS, HIDDEN, outputs)); // the head
    let mut products = Vec::new();
    for &(m, k, n) in &linears {
        products.push(Product::Forward(m, k, n));
        products.push(Product::WeightGradient(m, k, n));
        products.push(Product::InputGradient(m, k, n));
    }
    for _ in 0..STEPS {
        products.push(Product::Forward(batch, HIDDEN, 3 * HIDDEN));
        products.push(Product::InputGradient(batch, HIDDEN, 3 * HIDDEN));
    }
    // The recurrent weight's gradient over all steps at once.
    products.push(Product::WeightGradient(ROWS, HIDDEN, 3 * HIDDEN));
    products
}

fn flops(products: &[Product]) -> u64 {
    products
        .iter()
        .map(|p| match *p {
            Product::Forward(m, k, n)
            | Product::WeightGradient(m, k, n)
            | Product::InputGradient(m, k, n) => 2 * (m * k * n) as u64,
        })
        .sum()
}

fn run(p: Product, a: &[f32], b: &[f32], c: &mut [f32]) {
    let (dst, lhs, rhs) = match p {
        Product::Forward(m, k, n) => (
            MatMut::from_row_major_slice_mut(&mut c[..m * n], m, n),
            MatRef::from_row_major_slice(&a[..m * k], m, k),
            MatRef::from_row_major_slice(&b[..n * k], n, k).transpose(),
        ),
        Product::WeightGradient(m, k, n) => (
            MatMut::from_row_major_slice_mut(&mut c[..n * k], n, k),
            MatRef::from_row_major_slice(&a[..m * n], m, n).transpose(),
            MatRef::from_row_major_slice(&b[..m * k], m, k),
        ),
        Product::InputGradient(m, k, n) => (
            MatMut::from_row_major_slice_mut(&mut c[..m * k], m, k),
            MatRef::from_row_major_slice(&a[..m * n], m, n),
            MatRef::from_row_major_slice(&b[..n * k], n, k),
        ),
    };
    faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0, Par::Seq);
}

fn products(c: &mut Criterion) {
    let mut group = c.benchmark_group("products_of_one_pass");
    // Large enough for any operand of the passes (rows × 3H).
    let len = ROWS * 3 * HIDDEN;
    let a: Vec<f32> = (0..len).map(|k| (k % 17) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..len).map(|k| (k % 13) as f32 * 0.01).collect();
    let mut out = vec![0f32; len];
    // The default scenario's networks: the actor from one agent's observation to its actions,
    // the critic from the shared observation to one value.
    let scenario = sim::SimConfig::default();
    let layout = sim::ObsLayout::of(&scenario);
    let actions = scenario.vehicle.actions.len();
    for (name, inputs, outputs) in [
        ("actor", layout.width(), actions),
        ("critic", layout.shared_width(), 1),
    ] {
        let products = pass(inputs, outputs);
        group.throughput(Throughput::Elements(flops(&products)));
        group.bench_function(name, |bench| {
            bench.iter(|| {
                for &p in &products {
                    run(p, &a, &b, &mut out);
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, products);
criterion_main!(benches);
