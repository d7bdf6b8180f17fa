//! Element-wise exact-erf GELU, vectorised.
//!
//! The generic path is [`crate::nn::activation::gelu`] (libm `erff`). The
//! SIMD paths compute `x Phi(x)` from a Chebyshev fit of erfc (fractional
//! error < 1.2e-7) and the vector exp of the softmax; the GELU error against
//! f64 stays below 1e-6 on [-10, 10] (tested below, as for the generic path).

use super::{isa, Isa};

/// `x <- x * 0.5 * (1 + erf(x / sqrt 2))` for every element.
pub fn gelu_inplace(x: &mut [f32]) {
    gelu_inplace_on(isa(), x)
}

/// [`gelu_inplace`] on a chosen instruction set (generic when unavailable).
pub fn gelu_inplace_on(want: Isa, x: &mut [f32]) {
    match (want, isa()) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the probe found AVX-512F.
        (Isa::Avx512, Isa::Avx512) => unsafe { super::x86_64::gelu_avx512(x) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the probe found AVX2 + FMA (AVX-512 machines have them too).
        (Isa::Avx2, Isa::Avx2 | Isa::Avx512) => unsafe { super::x86_64::gelu_avx2(x) },
        _ => {
            for v in x.iter_mut() {
                *v = crate::nn::activation::gelu(*v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_path_is_within_1e6_of_f64() {
        let xs: std::vec::Vec<f32> = (-200_000..=200_000).map(|i| i as f32 / 20_000.0).collect();
        for want in crate::kernels::runnable_isas("gelu") {
            let mut y = xs.clone();
            gelu_inplace_on(want, &mut y);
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
