//! The sinusoidal part of the sigma embedding (spec "Stage II"): for even
//! width E, `freq_i = (1/10000)^(i / (E/2 - 1))` for `i < E/2` and
//! `emb = [cos(c_noise freq), sin(c_noise freq)]` (E values). The MLP that
//! follows (`sigma_embed.mlp.0`, SiLU, `sigma_embed.mlp.2`) is part of the
//! Stage II backbone (`backbone::sigma_embedding`), so this lives in `ptv3`
//! (`semradiff::sigma_embed` re-exports it: `ptv3` depends on no `semradiff`
//! module).

use crate::error::{Error, Result};
use crate::math;

/// Writes the E-wide sinusoidal embedding of `c_noise` into `out` (E even, >= 4).
pub fn sinusoidal(c_noise: f32, out: &mut [f32]) -> Result<()> {
    let e = out.len();
    if e < 4 || !e.is_multiple_of(2) {
        return Err(Error::BadConfig { field: "sigma_embed.dim", reason: "must be even and at least 4" });
    }
    let half = e / 2;
    for i in 0..half {
        let freq = math::f64::pow(1.0 / 10_000.0, i as f64 / (half - 1) as f64) as f32;
        let arg = c_noise * freq;
        out[i] = math::cos(arg);
        out[half + i] = math::sin(arg);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frequencies_span_one_to_one_ten_thousandth() {
        let mut e = [0.0f32; 8];
        sinusoidal(2.0, &mut e).unwrap();
        // i = 0: freq 1 -> cos 2, sin 2; i = 3: freq 1e-4 -> cos ~ 1, sin ~ 2e-4.
        assert!((e[0] - libm::cosf(2.0)).abs() < 1e-7 && (e[4] - libm::sinf(2.0)).abs() < 1e-7);
        assert!((e[3] - 1.0).abs() < 1e-7 && (e[7] - 2e-4).abs() < 1e-8);
        assert!(sinusoidal(1.0, &mut [0.0; 5]).is_err());
    }
}
