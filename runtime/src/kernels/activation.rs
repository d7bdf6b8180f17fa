//! Element-wise exact-erf GELU, vectorised.
//!
//! The generic path is [`gelu`] (libm `erff`; `nn::activation` re-exports it). The
//! SIMD paths compute `x Phi(x)` from a Chebyshev fit of erfc (fractional
//! error < 1.2e-7) and the vector exp of the softmax; the GELU error against
//! f64 stays below 1e-6 on [-10, 10] (tested below, as for the generic path).

use super::{kernels, Kernels};
use crate::math;

/// The activation entries of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct ActivationKernels {
    /// Exact-erf GELU of every element, in place.
    pub(crate) gelu: fn(x: &mut [f32]),
}

/// The portable entries (libm's `erff`).
pub(crate) const PORTABLE: ActivationKernels = ActivationKernels { gelu: gelu_generic };

/// Installs the AVX2 + FMA GELU.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut ActivationKernels) {
    fn gelu(x: &mut [f32]) {
        // SAFETY: installed only in tables of sets that require AVX2 + FMA,
        // handed out only where the CPU runs the set.
        unsafe { super::x86_64::gelu_avx2(x) }
    }
    k.gelu = gelu;
}

/// Installs the AVX-512F GELU.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut ActivationKernels) {
    fn gelu(x: &mut [f32]) {
        // SAFETY: installed only in tables of sets that require AVX-512F,
        // handed out only where the CPU runs the set.
        unsafe { super::x86_64::gelu_avx512(x) }
    }
    k.gelu = gelu;
}

/// Exact-erf GELU of one value, `x * 0.5 * (1 + erf(x / sqrt 2))` in
/// PyTorch's operation order (`nn.GELU()` default).
#[inline]
pub fn gelu(x: f32) -> f32 {
    x * 0.5 * (1.0 + math::erf(x * core::f32::consts::FRAC_1_SQRT_2))
}

fn gelu_generic(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = gelu(*v);
    }
}

/// `x <- x * 0.5 * (1 + erf(x / sqrt 2))` for every element.
pub fn gelu_inplace(x: &mut [f32]) {
    gelu_inplace_on(kernels(), x)
}

/// [`gelu_inplace`] with the kernel of table `kern`.
pub fn gelu_inplace_on(kern: &Kernels, x: &mut [f32]) {
    (kern.activation.gelu)(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_path_is_within_1e6_of_f64() {
        let xs: std::vec::Vec<f32> = (-200_000..=200_000).map(|i| i as f32 / 20_000.0).collect();
        for kern in crate::kernels::runnable_tables("gelu") {
            let want = kern.set;
            let mut y = xs.clone();
            gelu_inplace_on(kern, &mut y);
            let mut worst = 0.0f64;
            for (&x, &g) in xs.iter().zip(&y) {
                let xd = x as f64;
                let r = 0.5 * xd * (1.0 + libm::erf(xd / core::f64::consts::SQRT_2));
                worst = worst.max((g as f64 - r).abs());
            }
            assert!(worst < 1e-6, "{want:?}: max abs error {worst}");
        }
        let mut odd = [1.0f32, -2.0, 3.0];
        gelu_inplace(&mut odd);
        assert!((odd[0] - 0.841_344_7).abs() < 1e-6 && (odd[2] - 2.995_950_2).abs() < 1e-6);
    }
}
