//! Value normalization: PopArt (van Hasselt et al. 2016, "Learning values across many orders of
//! magnitude"; Hessel et al. 2019), a plain running normalizer, or none.
//!
//! Statistics (the MAPPO reference's `ValueNorm`, β = 0.99999 by default): per update with the
//! batch's value targets G, m ← β m + (1 − β) mean(G), s ← β s + (1 − β) mean(G²),
//! d ← β d + (1 − β); then μ = m / d and σ = √max(s / d − μ², σ²_min) (d debiases the zero start).
//!
//! - **PopArt**: the critic's head predicts normalized values ŷ = w·h + b, and its value is
//!   σ ŷ + μ. Whenever (μ, σ) become (μ′, σ′) the head is rescaled, w′ = w σ / σ′ and
//!   b′ = (σ b + μ − μ′) / σ′, so that σ′ (w′·h + b′) + μ′ = σ (w·h + b) + μ for every h: new
//!   statistics never change what the critic predicts ("Preserving Outputs Precisely").
//! - **Running**: the same statistics and the same normalized value loss, without the rescale
//!   (what the MAPPO reference calls PopArt).
//! - **None**: μ = 0, σ = 1 throughout.

use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use actors::policy::ValueScale;

/// Which value normalization.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValueNormalization {
    PopArt,
    Running,
    None,
}

/// Smallest variance σ² the statistics report (the MAPPO reference's clamp).
const MIN_VARIANCE: f64 = 1e-2;
/// Smallest debiasing term (likewise).
const MIN_DEBIAS: f64 = 1e-5;

/// The running statistics, as a checkpoint stores them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NormalizerState {
    pub mean: f64,
    pub mean_sq: f64,
    pub debias: f64,
}

/// A value normalizer of one kind.
#[derive(Debug, Clone)]
pub struct ValueNormalizer {
    kind: ValueNormalization,
    beta: f64,
    state: NormalizerState,
}

impl ValueNormalizer {
    pub fn new(kind: ValueNormalization, beta: f64) -> Self {
        ValueNormalizer {
            kind,
            beta,
            state: NormalizerState {
                mean: 0.0,
                mean_sq: 0.0,
                debias: 0.0,
            },
        }
    }

    pub fn kind(&self) -> ValueNormalization {
        self.kind
    }

    pub fn state(&self) -> NormalizerState {
        self.state
    }

    pub fn restore(&mut self, state: NormalizerState) {
        self.state = state;
    }

    /// (μ, σ) in f64: identity before the first update and for `None`.
    pub fn stats(&self) -> (f64, f64) {
        let s = &self.state;
        if self.kind == ValueNormalization::None || s.debias == 0.0 {
            return (0.0, 1.0);
        }
        let d = s.debias.max(MIN_DEBIAS);
        let mean = s.mean / d;
        let var = (s.mean_sq / d - mean * mean).max(MIN_VARIANCE);
        (mean, var.sqrt())
    }

    /// What the actors need to un-normalize the critic's outputs.
    pub fn scale(&self) -> ValueScale {
        let (mean, std) = self.stats();
        ValueScale {
            mean: mean as f32,
            std: std as f32,
        }
    }

    /// Folds a batch of value targets into the statistics; for PopArt, rescales every critic
    /// head (`weight` (1, 64), `bias` (1)) so that its un-normalized outputs are unchanged.
    pub fn update(&mut self, targets: &[f32], heads: &[(&Var, &Var)]) -> candle_core::Result<()> {
        if self.kind == ValueNormalization::None || targets.is_empty() {
            return Ok(());
        }
        let n = targets.len() as f64;
        let batch_mean = targets.iter().map(|&g| g as f64).sum::<f64>() / n;
        let batch_mean_sq = targets.iter().map(|&g| (g as f64).powi(2)).sum::<f64>() / n;
        let (old_mean, old_std) = self.stats();
        let b = self.beta;
        let s = &mut self.state;
        s.mean = b * s.mean + (1.0 - b) * batch_mean;
        s.mean_sq = b * s.mean_sq + (1.0 - b) * batch_mean_sq;
        s.debias = b * s.debias + (1.0 - b);
        if self.kind == ValueNormalization::PopArt {
            let (new_mean, new_std) = self.stats();
            for (weight, bias) in heads {
                weight.set(&weight.as_tensor().affine(old_std / new_std, 0.0)?)?;
                bias.set(
                    &bias
                        .as_tensor()
                        .affine(old_std / new_std, (old_mean - new_mean) / new_std)?,
                )?;
            }
        }
        Ok(())
    }

    /// Targets in the space the value loss is computed in: (G − μ) / σ.
    pub fn normalize(&self, values: &Tensor) -> candle_core::Result<Tensor> {
        let (mean, std) = self.stats();
        values.affine(1.0 / std, -mean / std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn head(w: &[f32], b: f32) -> (Var, Var) {
        let d = &Device::Cpu;
        (
            Var::from_tensor(&Tensor::new(w, d).unwrap().reshape((1, w.len())).unwrap()).unwrap(),
            Var::new(&[b], d).unwrap(),
        )
    }

    /// σ (h·w + b) + μ for each row of `features`.
    fn values(n: &ValueNormalizer, (w, b): &(Var, Var), features: &Tensor) -> Vec<f32> {
        let y = features
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b.as_tensor())
            .unwrap();
        let (mean, std) = n.stats();
        y.affine(std, mean)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn popart_preserves_the_critics_outputs_across_updates() {
        let features = Tensor::randn(0f32, 1.0, (32, 4), &Device::Cpu).unwrap();
        let h = head(&[0.3, -1.2, 0.7, 2.0], 0.4);
        let mut sut = ValueNormalizer::new(ValueNormalization::PopArt, 0.99);
        // Targets whose scale moves over orders of magnitude, as returns do while learning.
        for (k, scale) in [1.0f32, 50.0, -300.0, 0.1, 1000.0].iter().enumerate() {
            let before = values(&sut, &h, &features);
            let targets: Vec<f32> = (0..64)
                .map(|i| scale * (i as f32 - 20.0 + k as f32))
                .collect();
            sut.update(&targets, &[(&h.0, &h.1)]).unwrap();
            let after = values(&sut, &h, &features);
            // f32 round-off grows with the scale σ of the outputs.
            let tolerance = 1e-5 * sut.stats().1 as f32;
            for (a, b) in before.iter().zip(&after) {
                assert!(
                    (a - b).abs() <= tolerance.max(1e-5),
                    "update {k}: {a} → {b}"
                );
            }
        }
        let (_, std) = sut.stats();
        assert!(std > 10.0, "the statistics did move: σ = {std}");
    }

    #[test]
    fn the_running_normalizer_leaves_the_head_alone_and_none_is_the_identity() {
        let h = head(&[1.0, 2.0], 0.5);
        let mut running = ValueNormalizer::new(ValueNormalization::Running, 0.9);
        running.update(&[10.0, 30.0], &[(&h.0, &h.1)]).unwrap();
        assert_eq!(
            h.0.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            [1.0, 2.0]
        );
        // One update from zero, debiased: μ = 20, σ² = 500 − 400.
        let (mean, std) = running.stats();
        assert!((mean - 20.0).abs() < 1e-9 && (std - 10.0).abs() < 1e-9);

        let mut none = ValueNormalizer::new(ValueNormalization::None, 0.9);
        none.update(&[10.0, 30.0], &[(&h.0, &h.1)]).unwrap();
        assert_eq!(none.stats(), (0.0, 1.0));
    }

    #[test]
    fn statistics_follow_the_reference_recursion() {
        let h = head(&[1.0], 0.0);
        let beta = 0.99999;
        let mut sut = ValueNormalizer::new(ValueNormalization::Running, beta);
        let batches = [[1.0f32, 3.0], [10.0, 14.0], [-2.0, 0.0]];
        let (mut m, mut s, mut d) = (0.0f64, 0.0, 0.0);
        for batch in &batches {
            sut.update(batch, &[(&h.0, &h.1)]).unwrap();
            let mean = batch.iter().map(|&x| x as f64).sum::<f64>() / 2.0;
            let sq = batch.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / 2.0;
            m = beta * m + (1.0 - beta) * mean;
            s = beta * s + (1.0 - beta) * sq;
            d = beta * d + (1.0 - beta);
        }
        let (mean, std) = sut.stats();
        assert!((mean - m / d).abs() < 1e-9);
        assert!((std - (s / d - (m / d).powi(2)).sqrt()).abs() < 1e-9);
    }
}
