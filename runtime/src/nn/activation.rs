//! Activations. GELU is the exact erf form (PyTorch `nn.GELU()` default):
//! `gelu(x) = x * 0.5 * (1 + erf(x / sqrt(2)))`, in PyTorch's operation order.

use crate::math;

/// Exact-erf GELU of one value.
#[inline]
pub fn gelu(x: f32) -> f32 {
    x * 0.5 * (1.0 + math::erf(x * core::f32::consts::FRAC_1_SQRT_2))
}

/// GELU applied in place to every element (vectorised where the CPU allows,
/// see [`crate::kernels::activation`]).
pub fn gelu_inplace(x: &mut [f32]) {
    crate::kernels::activation::gelu_inplace(x)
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
}
