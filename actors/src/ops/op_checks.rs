//! The checks the network op's tests make: outputs and every gradient against the same
//! computation composed of candle's ops, and gradients against central finite differences.

use candle_core::{Device, Tensor, Var};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// Seeded Gaussian tensors for the test cases, so every run checks the same inputs.
pub struct Gaussian(Pcg64Mcg);

impl Gaussian {
    pub fn new(seed: u64) -> Self {
        Gaussian(Pcg64Mcg::seed_from_u64(seed))
    }

    pub fn tensor(&mut self, shape: &[usize], mean: f32, std: f32) -> Tensor {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| mean + std * self.0.sample::<f32, _>(rand_distr::StandardNormal))
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    pub fn var(&mut self, shape: &[usize], mean: f32, std: f32) -> Var {
        Var::from_tensor(&self.tensor(shape, mean, std)).unwrap()
    }
}

pub fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// |a − b| ≤ tolerance · (1 + |b|) element by element; `what` names the tensor on failure.
pub fn assert_close(a: &Tensor, b: &Tensor, tolerance: f32, what: &str) {
    let (a, b) = (values(a), values(b));
    assert_eq!(a.len(), b.len(), "{what}");
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            (x - y).abs() <= tolerance * (1.0 + y.abs()),
            "{what}[{k}]: {x} vs {y}"
        );
    }
}

/// The scalar losses of the fused and the composed computation have the same gradient with
/// respect to every variable (named in `vars`); `context` names the case.
pub fn assert_same_gradients(
    fused_loss: &Tensor,
    composed_loss: &Tensor,
    vars: &[(&Var, &str)],
    tolerance: f32,
    context: &str,
) {
    let (fused, composed) = (
        fused_loss.backward().unwrap(),
        composed_loss.backward().unwrap(),
    );
    for (var, what) in vars {
        assert_close(
            fused.get(var.as_tensor()).unwrap(),
            composed.get(var.as_tensor()).unwrap(),
            tolerance,
            &format!("{what} ({context})"),
        );
    }
}

/// For `samples` elements spread over each variable, (L(θ + ε) − L(θ − ε)) / 2ε agrees with the
/// backward's gradient of `loss` to `tolerance` · (1 + |gradient|).
pub fn assert_finite_differences(
    loss: impl Fn() -> Tensor,
    vars: &[(&Var, &str)],
    samples: usize,
    tolerance: f32,
) {
    let grads = loss().backward().unwrap();
    let eps = 1e-2f32;
    for (var, what) in vars {
        let analytic = values(grads.get(var.as_tensor()).unwrap());
        let original = values(var.as_tensor());
        let set = |v: Vec<f32>| {
            var.set(&Tensor::from_vec(v, var.shape(), var.device()).unwrap())
                .unwrap()
        };
        for k in (0..original.len()).step_by(original.len().div_ceil(samples)) {
            let loss_at = |delta: f32| {
                let mut v = original.clone();
                v[k] += delta;
                set(v);
                loss().to_scalar::<f32>().unwrap() as f64
            };
            let numeric = ((loss_at(eps) - loss_at(-eps)) / (2.0 * eps as f64)) as f32;
            set(original.clone());
            assert!(
                (numeric - analytic[k]).abs() <= tolerance * (1.0 + analytic[k].abs()),
                "{what}[{k}]: finite difference {numeric}, backward {}",
                analytic[k]
            );
        }
    }
}
