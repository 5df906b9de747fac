//! Adam (Kingma & Ba 2015, as PyTorch implements it) and global gradient-norm clipping.
//!
//! candle-nn has an AdamW, but its moments are private: a checkpoint could not hold them, and a
//! resumed run would restart the optimizer from zero. This one keeps them as named tensors.
//!
//! With g the clipped gradient and t the step (from 1):
//! m ← β1 m + (1 − β1) g,  v ← β2 v + (1 − β2) g²,
//! θ ← θ − lr · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε).

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// Adam's settings; every key optional in a file, an unnamed one taking the default below.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate. (default 1e-3, ours: tighter formations for 3, 4 and 5 agents and
    /// through the curriculum, docs/experiments/learning-rate.md; the MAPPO reference's: 7e-4.)
    pub lr: f64,
    /// (default 0.9: the paper.)
    pub beta1: f64,
    /// (default 0.98: the paper.)
    pub beta2: f64,
    /// (default 1e-3: the paper.)
    pub eps: f64,
}

impl AdamConfig {
    /// The MAPPO reference's learning rate with the paper's β1, β2 and ε: what the paper
    /// trained with, and what the shipped distillations ran with.
    pub fn reference() -> Self {
        AdamConfig {
            lr: 7e-4,
            beta1: 0.9,
            beta2: 0.98,
            eps: 1e-3,
        }
    }
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            ..AdamConfig::reference()
        }
    }
}

/// Adam over one set of variables.
pub struct Adam {
    config: AdamConfig,
    vars: Vec<Var>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    step: u64,
}

impl Adam {
    /// Zero moments for `vars`.
    pub fn new(vars: Vec<Var>, config: AdamConfig) -> candle_core::Result<Self> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(Adam {
            first: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            second: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            vars,
            config,
            step: 0,
        })
    }

    /// One update with the gradients of `grads`, each multiplied by `scale` first (the clipping
    /// factor). A variable without a gradient is left alone.
    pub fn step(&mut self, grads: &GradStore, scale: f64) -> candle_core::Result<()> {
        self.step += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.config;
        let t = self.step as i32;
        let (debias1, debias2) = (1.0 - beta1.powi(t), 1.0 - beta2.powi(t));
        for ((var, m), v) in self.vars.iter().zip(&mut self.first).zip(&mut self.second) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.affine(scale, 0.0)?;
            *m = ((&*m * beta1)? + (&g * (1.0 - beta1))?)?;
            *v = ((&*v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let update = ((&*m / debias1)? / ((&*v / debias2)?.sqrt()? + eps)?)?;
            var.set(&(var.as_tensor() - (update * lr)?)?)?;
        }
        Ok(())
    }

    /// Sets the learning rate of the steps that follow (a schedule's).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// The learning rate of the next step.
    pub fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The moments, in variable order: (first, second).
    pub fn moments(&self) -> (&[Tensor], &[Tensor]) {
        (&self.first, &self.second)
    }

    /// Restores moments and the step count (from a checkpoint); shapes must match the variables.
    pub fn restore(
        &mut self,
        first: Vec<Tensor>,
        second: Vec<Tensor>,
        step: u64,
    ) -> candle_core::Result<()> {
        for (k, var) in self.vars.iter().enumerate() {
            for (what, moment) in [("first", &first), ("second", &second)] {
                let found = moment.get(k).map(|m| m.dims().to_vec());
                if found.as_deref() != Some(var.dims()) {
                    candle_core::bail!(
                        "Adam {what} moment {k}: shape {found:?}, the variable has {:?}",
                        var.dims()
                    );
                }
            }
        }
        self.first = first;
        self.second = second;
        self.step = step;
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars` (variables without a gradient count as zero).
pub fn gradient_norm(grads: &GradStore, vars: &[Var]) -> candle_core::Result<f64> {
    let mut sum = 0.0f64;
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            sum += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    Ok(sum.sqrt())
}

/// The factor that brings a gradient of norm `norm` down to at most `max_norm` (PyTorch's
/// `clip_grad_norm_`: max_norm / (norm + 1e-6) when the norm exceeds it, else 1).
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    let factor = max_norm / (norm + 1e-6);
    factor.min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Adam from its definition, on scalars, in f64.
    fn reference(grads: &[f64], c: AdamConfig, theta0: f64) -> f64 {
        let (mut m, mut v, mut theta) = (0.0, 0.0, theta0);
        for (k, g) in grads.iter().enumerate() {
            let t = k as i32 + 1;
            m = c.beta1 * m + (1.0 - c.beta1) * g;
            v = c.beta2 * v + (1.0 - c.beta2) * g * g;
            let (mh, vh) = (m / (1.0 - c.beta1.powi(t)), v / (1.0 - c.beta2.powi(t)));
            theta -= c.lr * mh / (vh.sqrt() + c.eps);
        }
        theta
    }

    #[test]
    fn adam_matches_its_definition_on_a_quadratic() {
        // Minimize (θ − 3)² from θ = 0: the gradient is 2(θ − 3).
        let config = AdamConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.98,
            eps: 1e-3,
        };
        let var = Var::new(&[0.0f32], &Device::Cpu).unwrap();
        let mut adam = Adam::new(vec![var.clone()], config).unwrap();
        let mut seen = Vec::new();
        for _ in 0..20 {
            let theta = var.as_tensor();
            seen.push(2.0 * (theta.to_vec1::<f32>().unwrap()[0] as f64 - 3.0));
            let loss = (theta - 3.0).unwrap().sqr().unwrap().sum_all().unwrap();
            adam.step(&loss.backward().unwrap(), 1.0).unwrap();
        }
        let got = var.as_tensor().to_vec1::<f32>().unwrap()[0] as f64;
        assert!((got - reference(&seen, config, 0.0)).abs() < 1e-5, "{got}");
        assert_eq!(adam.steps(), 20);
    }

    #[test]
    fn clipping_scales_to_the_maximum_norm_and_leaves_small_gradients_alone() {
        let var = Var::new(&[3.0f32, 4.0], &Device::Cpu).unwrap();
        let loss = (var.as_tensor() * var.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        // ∇ = (6, 8), norm 10.
        let norm = gradient_norm(&grads, std::slice::from_ref(&var)).unwrap();
        assert!((norm - 10.0).abs() < 1e-6);
        assert!((clip_factor(norm, 5.0) * norm - 5.0).abs() < 1e-5);
        assert_eq!(clip_factor(norm, 20.0), 1.0);
    }
}
