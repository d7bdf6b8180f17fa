//! Activations. GELU is the exact erf form (PyTorch `nn.GELU()` default):
//! `gelu(x) = x * 0.5 * (1 + erf(x / sqrt(2)))`, in PyTorch's operation order.

use crate::math;

/// Exact-erf GELU of one value, and of every element in place (through the
/// kernel table): defined in [`crate::kernels::activation`], the layer below.
pub use crate::kernels::activation::{gelu, gelu_inplace};

/// SiLU (swish) of one value, `x / (1 + exp(-x))` (PyTorch's CPU formula).
#[inline]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + math::exp(-x))
}

/// SiLU applied in place to every element.
pub fn silu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = silu(*v);
    }
}

/// Logistic sigmoid of one value, `1 / (1 + exp(-x))`.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + math::exp(-x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gelu_error_below_1e6_against_f64() {
        let mut worst = 0.0f64;
        for i in -100_000..=100_000 {
            let x = i as f32 / 10_000.0; // [-10, 10]
            let xd = x as f64;
            let want = 0.5 * xd * (1.0 + libm::erf(xd / core::f64::consts::SQRT_2));
            worst = worst.max((gelu(x) as f64 - want).abs());
        }
        assert!(worst < 1e-6, "max abs error {worst}");
        assert_eq!(gelu(0.0), 0.0);
        assert!(gelu(-20.0).abs() < 1e-30);
        assert_eq!(gelu(20.0), 20.0);
    }

    #[test]
    fn silu_and_sigmoid_match_f64() {
        for i in -2000..=2000 {
            let x = i as f32 / 100.0;
            let s = 1.0 / (1.0 + libm::exp(-(x as f64)));
            assert!((sigmoid(x) as f64 - s).abs() < 1e-6, "sigmoid({x})");
            assert!((silu(x) as f64 - x as f64 * s).abs() < 1e-5 * (1.0 + x.abs() as f64), "silu({x})");
        }
        assert_eq!(silu(0.0), 0.0);
        assert_eq!(sigmoid(-200.0), 0.0);
        assert_eq!(sigmoid(200.0), 1.0);
    }
}
