//! Normalisations over the channel axis of row-major `[rows x c]` data.
//!
//! * LayerNorm (eps [`LN_EPS`], affine): mean and biased variance per row
//!   (two passes, f32 sums over 16 fixed lanes so they vectorise),
//!   `y = (x - mean) / sqrt(var + eps) * w + b`.
//! * BatchNorm1d in eval mode (eps [`BN_EPS`]): folded once at load time to
//!   `y = x * scale + shift` with `scale = w / sqrt(running_var + eps)`,
//!   `shift = b - running_mean * scale` (PyTorch's CPU inference form).

use crate::error::{BadValue, Error, Result};
use crate::math;

/// LayerNorm (in place, through the kernel table) and its epsilon (PyTorch
/// default); folded BatchNorm applied in place.
pub use crate::kernels::norm::{batch_norm_inplace, layer_norm_inplace, LN_EPS};
/// BatchNorm epsilon (Pointcept's `BatchNorm1d(eps=1e-3)`).
pub const BN_EPS: f32 = 1e-3;

/// LayerNorm of `src` rows into `dst` rows.
pub fn layer_norm(src: &[f32], dst: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    let n = src.len().min(dst.len());
    dst[..n].copy_from_slice(&src[..n]);
    layer_norm_inplace(&mut dst[..n], c, w, b);
}

/// Folds eval BatchNorm parameters into `(scale, shift)` (in place over
/// `weight -> scale` and `bias -> shift`). A variance that is negative or not
/// finite is an error naming `batch_norm.running_var` and the channel (it
/// would make every output NaN), and so is a fold that overflows
/// (`batch_norm.scale` / `batch_norm.shift`); nothing is written then.
pub fn fold_batch_norm(weight: &mut [f32], bias: &mut [f32], mean: &[f32], var: &[f32]) -> Result<()> {
    crate::error::check_non_negative("batch_norm.running_var", var)?;
    let fold = |w: f32, b: f32, m: f32, v: f32| {
        let scale = w / math::sqrt(v + BN_EPS);
        (scale, b - m * scale)
    };
    for (c, (((&w, &b), &m), &v)) in weight.iter().zip(bias.iter()).zip(mean).zip(var).enumerate() {
        let (scale, shift) = fold(w, b, m, v);
        for (what, x) in [("batch_norm.scale", scale), ("batch_norm.shift", shift)] {
            if !x.is_finite() {
                let kind = if x.is_nan() { BadValue::NaN } else { BadValue::Infinite };
                return Err(Error::BadValue { what, index: c, kind });
            }
        }
    }
    for (((w, b), &m), &v) in weight.iter_mut().zip(bias.iter_mut()).zip(mean).zip(var) {
        (*w, *b) = fold(*w, *b, m, v);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_matches_f64() {
        let c = 37;
        let x: std::vec::Vec<f32> = (0..c * 5).map(|i| ((i * 7919 % 211) as f32 - 100.0) / 9.0 + 300.0).collect();
        let w: std::vec::Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / 40.0).collect();
        let b: std::vec::Vec<f32> = (0..c).map(|i| i as f32 / 100.0 - 0.2).collect();
        let mut y = vec![0.0; x.len()];
        layer_norm(&x, &mut y, c, &w, &b);
        for (xr, yr) in x.chunks(c).zip(y.chunks(c)) {
            let m = xr.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
            let var = xr.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / c as f64;
            for j in 0..c {
                let want = (xr[j] as f64 - m) / (var + 1e-5).sqrt() * w[j] as f64 + b[j] as f64;
                assert!((yr[j] as f64 - want).abs() < 2e-5, "{} vs {want}", yr[j]);
            }
        }
    }

    #[test]
    fn a_negative_variance_or_an_overflowing_fold_is_refused() {
        let (w0, b0) = (vec![1.5f32, -0.5], vec![0.25f32, 0.0]);
        for (var, mean, what, index) in [
            ([0.7f32, -0.5], [0.0f32, 0.0], "batch_norm.running_var", 1),
            ([f32::NAN, 1.0], [0.0, 0.0], "batch_norm.running_var", 0),
            ([0.7, 0.0], [0.0, f32::MAX], "batch_norm.shift", 1),
        ] {
            let (mut w, mut b) = (w0.clone(), b0.clone());
            let e = fold_batch_norm(&mut w, &mut b, &mean, &var).unwrap_err();
            assert!(matches!(e, Error::BadValue { what: x, index: i, .. } if x == what && i == index), "{e:?}");
            assert_eq!((w, b), (w0.clone(), b0.clone()), "nothing written");
        }
        let (mut w, mut b) = (vec![1e38f32], vec![0.0f32]);
        let e = fold_batch_norm(&mut w, &mut b, &[0.0], &[0.0]).unwrap_err();
        assert!(matches!(e, Error::BadValue { what: "batch_norm.scale", index: 0, kind: BadValue::Infinite }), "{e:?}");
    }

    #[test]
    fn batch_norm_fold_is_the_eval_formula() {
        let (mut w, mut b) = (vec![1.5f32, -0.5], vec![0.25f32, 0.0]);
        let (mean, var) = ([0.2f32, -1.0], [0.7f32, 2.0]);
        let (w0, b0) = (w.clone(), b.clone());
        fold_batch_norm(&mut w, &mut b, &mean, &var).unwrap();
        let mut x = vec![3.0f32, -2.0, 0.5, 10.0];
        let x0 = x.clone();
        batch_norm_inplace(&mut x, 2, &w, &b);
        for i in 0..4 {
            let j = i % 2;
            let want = (x0[i] as f64 - mean[j] as f64) / (var[j] as f64 + 1e-3).sqrt() * w0[j] as f64 + b0[j] as f64;
            assert!((x[i] as f64 - want).abs() < 1e-5);
        }
    }
}
