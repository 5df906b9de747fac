//! Element-wise kernels of the network op's layers (`gru`, `layer_norm`, `dense`), written so
//! the compiler can vectorize them, and [`vectorized`], which runs a kernel compiled for the
//! CPU's vector extensions.
//!
//! relform is built for the x86-64 baseline (SSE2), where a loop over f32 gets 4 lanes at best,
//! `f32::exp` is a scalar library call and a running sum is a serial chain. So: the kernels are
//! `#[inline(always)]` functions without calls, sums keep 8 independent partial sums, and
//! [`exp`] is a polynomial rather than libm's. pulp (faer's SIMD layer) compiles the closure
//! given to [`vectorized`] with AVX2 and FMA when the CPU has them, detected at run time, so one
//! binary runs everywhere and uses 8 lanes where it can. A crate of vectorized transcendental
//! functions would need nightly Rust or explicit SIMD types throughout; the few lines below are
//! what these ops need.

/// Runs `kernel` compiled for the best instruction set the CPU offers (AVX2 + FMA on x86-64
/// when present, the baseline otherwise). Give it a closure marked `#[inline(always)]`, so its
/// body is compiled inside pulp's feature-enabled function rather than called from it.
pub fn vectorized<R>(kernel: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(kernel)
}

/// log₂ e, and ln 2 split into a part with few mantissa bits (so k · it is exact) and the rest
/// (Cody–Waite range reduction, with Cephes' constants).
const LOG2_E: f32 = std::f32::consts::LOG2_E;
const LN_2_HIGH: f32 = 355.0 / 512.0;
const LN_2_LOW: f32 = -2.121_944_4e-4;
const ROUNDING: f32 = 12_582_912.0;

/// eˣ with a relative error under 3·10⁻⁷ for x in [−87, 88], clamped outside (where f32 would
/// under- or overflow): x = k ln 2 + r with |r| ≤ ln 2 / 2, eʳ by its degree-6 Taylor polynomial,
/// 2ᵏ put into the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to the nearest integer by adding and removing 1.5 · 2²³, where f32 has no
    // fraction bits left: plain arithmetic, so it vectorizes where `round` would be a call.
    let k = (x * LOG2_E + ROUNDING) - ROUNDING;
    let r = x - k * LN_2_HIGH - k * LN_2_LOW;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// The logistic function 1 / (1 + e⁻ˣ).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 1 − 2 / (e²ˣ + 1).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// Lanes of the partial sums in [`sum`] and [`dot`].
const LANES: usize = 8;

/// Σ f(xᵢ, yᵢ) over two equal-length slices, in `LANES` independent partial sums.
#[inline(always)]
fn lane_sum(xs: &[f32], ys: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut partial = [0f32; LANES];
    let (xc, yc) = (xs.chunks_exact(LANES), ys.chunks_exact(LANES));
    let tail: f32 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(&x, &y)| f(x, y))
        .sum();
    for (x, y) in xc.zip(yc) {
        for k in 0..LANES {
            partial[k] += f(x[k], y[k]);
        }
    }
    partial.iter().sum::<f32>() + tail
}

/// Σ xᵢ.
#[inline(always)]
pub fn sum(xs: &[f32]) -> f32 {
    lane_sum(xs, xs, |x, _| x)
}

/// Σ xᵢ yᵢ.
#[inline(always)]
pub fn dot(xs: &[f32], ys: &[f32]) -> f32 {
    lane_sum(xs, ys, |x, y| x * y)
}

/// Σ (xᵢ − c)².
#[inline(always)]
pub fn squared_deviation(xs: &[f32], c: f32) -> f32 {
    lane_sum(xs, xs, |x, _| (x - c) * (x - c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn exp_matches_the_library_over_the_whole_range() {
        let mut worst = 0f64;
        for i in 0..=175_000 {
            let x = (-87.0 + i as f32 * 0.001).min(88.0);
            let (fast, exact) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((fast - exact) / exact).abs());
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert_eq!(exp(f32::INFINITY), exp(88.0));
    }

    #[test]
    fn sigmoid_and_tanh_match_their_definitions() {
        for i in -4000..=4000 {
            let x = i as f32 * 0.01;
            let s = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!((sigmoid(x) as f64 - s).abs() < 1e-6, "σ({x})");
            assert!(
                (tanh(x) as f64 - (x as f64).tanh()).abs() < 1e-6,
                "tanh({x})"
            );
        }
        assert_eq!(tanh(100.0), 1.0);
        assert_eq!(tanh(-100.0), -1.0);
    }

    proptest! {
        #[test]
        fn lane_sums_match_plain_sums(xs in proptest::collection::vec(-10f32..10.0, 0..40)) {
            let ys: Vec<f32> = xs.iter().map(|x| x * 0.5 - 1.0).collect();
            let plain = |f: &dyn Fn(usize) -> f64| (0..xs.len()).map(f).sum::<f64>();
            let c = 0.25;
            prop_assert!((sum(&xs) as f64 - plain(&|i| xs[i] as f64)).abs() < 1e-3);
            prop_assert!(
                (dot(&xs, &ys) as f64 - plain(&|i| (xs[i] * ys[i]) as f64)).abs() < 1e-3
            );
            prop_assert!(
                (squared_deviation(&xs, c) as f64
                    - plain(&|i| ((xs[i] - c) * (xs[i] - c)) as f64))
                    .abs()
                    < 1e-2
            );
        }
    }
}
