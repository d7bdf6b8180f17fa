//! The one place for transcendental math.
//!
//! Default: [`libm`] (pure Rust ports of musl's routines). They compute the
//! same bits on std and no_std, x86_64 and aarch64, because they are plain
//! IEEE-754 arithmetic with no FMA contraction and no platform intrinsics
//! (`sqrt` is correctly rounded everywhere). Never call the inherent `f32`
//! methods (`x.exp()`) in the runtime: with std linked they go to the
//! platform libm, whose last bit differs between systems.
//!
//! Feature `fast-math` swaps `exp`, `sin` and `cos` for micromath's
//! approximations. Measured over dense grids (test `fast_math_error`, and a
//! 10^6-point scan in (0, 1000) / (-8, 8) / (-10, 10)): exp relative error up
//! to 2.4e-3 (at x = -4.85), sin/cos absolute error up to 1.1e-3. micromath's
//! `ln` is *not* used: its absolute error reaches 0.118 (at x = 0.375), far too
//! much for the log intensity normalisation. `fast-math` changes output bits;
//! a model validated with it must also be deployed with it. `sqrt`, `ln`,
//! `erf`, `pow` and everything in [`f64`] stay on libm.

/// micromath's approximations, what feature `fast-math` selects. Compiled
/// in tests too (micromath is also a dev-dependency), so the error bounds
/// of the module doc are checked by the default test run, without a second
/// build of the crate.
#[cfg(any(feature = "fast-math", test))]
mod fast {
    /// e^x (relative error <= 2.5e-3).
    #[inline]
    pub fn exp(x: f32) -> f32 {
        micromath::F32(x).exp().0
    }

    /// Sine, radians (absolute error <= 1.2e-3).
    #[inline]
    pub fn sin(x: f32) -> f32 {
        micromath::F32(x).sin().0
    }

    /// Cosine, radians (absolute error <= 1.2e-3).
    #[inline]
    pub fn cos(x: f32) -> f32 {
        micromath::F32(x).cos().0
    }
}

/// e^x.
#[inline]
pub fn exp(x: f32) -> f32 {
    #[cfg(feature = "fast-math")]
    {
        fast::exp(x)
    }
    #[cfg(not(feature = "fast-math"))]
    {
        libm::expf(x)
    }
}

/// Natural logarithm (x > 0). Always libm (see the module doc).
#[inline]
pub fn ln(x: f32) -> f32 {
    libm::logf(x)
}

/// Sine (radians).
#[inline]
pub fn sin(x: f32) -> f32 {
    #[cfg(feature = "fast-math")]
    {
        fast::sin(x)
    }
    #[cfg(not(feature = "fast-math"))]
    {
        libm::sinf(x)
    }
}

/// Cosine (radians).
#[inline]
pub fn cos(x: f32) -> f32 {
    #[cfg(feature = "fast-math")]
    {
        fast::cos(x)
    }
    #[cfg(not(feature = "fast-math"))]
    {
        libm::cosf(x)
    }
}

/// Correctly rounded square root.
#[inline]
pub fn sqrt(x: f32) -> f32 {
    libm::sqrtf(x)
}

/// Error function (exact-erf GELU uses it).
#[inline]
pub fn erf(x: f32) -> f32 {
    libm::erff(x)
}

/// x^y.
#[inline]
pub fn pow(x: f32, y: f32) -> f32 {
    libm::powf(x, y)
}

/// Largest integer <= x.
#[inline]
pub fn floor(x: f32) -> f32 {
    libm::floorf(x)
}

/// Double precision helpers for set-up work (tables, poses, thresholds);
/// the same libm guarantees apply.
pub mod f64 {
    /// Sine (radians).
    #[inline]
    pub fn sin(x: f64) -> f64 {
        libm::sin(x)
    }
    /// Cosine (radians).
    #[inline]
    pub fn cos(x: f64) -> f64 {
        libm::cos(x)
    }
    /// Tangent (radians).
    #[inline]
    pub fn tan(x: f64) -> f64 {
        libm::tan(x)
    }
    /// Arc sine (radians).
    #[inline]
    pub fn asin(x: f64) -> f64 {
        libm::asin(x)
    }
    /// Square root.
    #[inline]
    pub fn sqrt(x: f64) -> f64 {
        libm::sqrt(x)
    }
    /// x^y.
    #[inline]
    pub fn pow(x: f64, y: f64) -> f64 {
        libm::pow(x, y)
    }
    /// Natural logarithm.
    #[inline]
    pub fn ln(x: f64) -> f64 {
        libm::log(x)
    }
    /// Base-10 logarithm.
    #[inline]
    pub fn log10(x: f64) -> f64 {
        libm::log10(x)
    }
    /// e^x.
    #[inline]
    pub fn exp(x: f64) -> f64 {
        libm::exp(x)
    }
    /// floor(a / b).
    #[inline]
    pub fn floor_div(a: f64, b: f64) -> f64 {
        libm::floor(a / b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Golden bits: the correctly rounded f32 values (checked against Python);
    /// libm gives them on every target.
    #[cfg(not(feature = "fast-math"))]
    #[test]
    fn same_bits_everywhere() {
        assert_eq!(exp(1.0).to_bits(), 0x402d_f854);
        assert_eq!(ln(2.0).to_bits(), 0x3f31_7218);
        assert_eq!(sqrt(2.0).to_bits(), 0x3fb5_04f3);
        assert_eq!(erf(0.5).to_bits(), 0x3f05_3f7b);
        assert_eq!(sin(1.0).to_bits(), 0x3f57_6aa4);
        assert_eq!(cos(1.0).to_bits(), 0x3f0a_5140);
    }

    #[test]
    fn erf_is_accurate() {
        let mut worst = 0.0f64;
        for i in -4000..=4000 {
            let x = i as f64 / 1000.0;
            let reference = libm::erf(x);
            worst = worst.max((erf(x as f32) as f64 - reference).abs());
        }
        assert!(worst < 1e-6, "erf max error {worst}");
    }

    /// The `fast-math` functions (tested in every build, whether or not
    /// the feature selects them).
    #[test]
    fn fast_math_error() {
        let (mut e_exp, mut e_sin, mut e_cos) = (0.0f64, 0.0f64, 0.0f64);
        for i in -80_000..80_000 {
            let x = i as f32 / 10_000.0; // [-8, 8)
            e_exp = e_exp.max(((fast::exp(x) as f64) / libm::exp(x as f64) - 1.0).abs());
            e_sin = e_sin.max((fast::sin(x) as f64 - libm::sin(x as f64)).abs());
            e_cos = e_cos.max((fast::cos(x) as f64 - libm::cos(x as f64)).abs());
        }
        // The bounds documented in the module doc.
        assert!(e_exp <= 2.5e-3 && e_sin <= 1.2e-3 && e_cos <= 1.2e-3, "{e_exp} {e_sin} {e_cos}");
        assert_eq!(ln(2.0).to_bits(), libm::logf(2.0).to_bits());
    }
}
