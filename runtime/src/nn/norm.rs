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

/// LayerNorm epsilon (PyTorch default).
pub const LN_EPS: f32 = 1e-5;
/// BatchNorm epsilon (Pointcept's `BatchNorm1d(eps=1e-3)`).
pub const BN_EPS: f32 = 1e-3;

/// Compiles `$body` (an `#[inline(always)]` fn) a second time with AVX-512
/// enabled and picks it at run time. The Rust code is the same, so the bits
/// are the same (no FMA contraction; the lane sums have a fixed order).
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),*) => $body:ident) => {
        #[allow(clippy::too_many_arguments)]
        $(#[$m])*
        $vis fn $name($($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($a: $t),*) {
                    $body($($a),*)
                }
                if crate::kernels::isa() == crate::kernels::Isa::Avx512 {
                    // SAFETY: the probe found AVX-512F.
                    return unsafe { wide($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}

/// Rows per LayerNorm batch (statistics, then `1/sqrt`, then normalisation).
const LN_BATCH: usize = 16;

/// LayerNorm of every row of `x` (`c` channels each), in place.
///
/// The vector passes (row statistics, normalisation) are multiversioned;
/// the per-row `1 / sqrt(var + eps)` runs in baseline code between them, as
/// libm's `sqrtf` is a legacy-SSE instruction that would stall inside AVX
/// code.
pub fn layer_norm_inplace(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    if c == 0 {
        return;
    }
    let mut mean = [0.0f32; LN_BATCH];
    let mut scale = [0.0f32; LN_BATCH];
    for rows in x.chunks_mut(LN_BATCH * c) {
        let n = rows.len() / c;
        row_stats(rows, c, &mut mean, &mut scale);
        for v in scale[..n].iter_mut() {
            *v = 1.0 / math::sqrt(*v + LN_EPS);
        }
        normalize_rows(rows, c, &mean, &scale, w, b);
    }
}

multiversion! {
    /// Mean and biased variance of each row of `rows` (at most [`LN_BATCH`]).
    fn row_stats(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]) => row_stats_body
}

#[inline(always)]
fn row_stats_body(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]) {
    let n = rows.len() / c;
    let mut r = 0;
    // Four rows at a time: four independent chains, each in the order of
    // `lane_sum`, so the bits equal the one-row code.
    while r + 4 <= n {
        let quad = &rows[r * c..(r + 4) * c];
        let mu = lane_sum4(quad, c, &[0.0; 4], |x, _| x);
        let mu = [mu[0] / c as f32, mu[1] / c as f32, mu[2] / c as f32, mu[3] / c as f32];
        let va = lane_sum4(quad, c, &mu, |x, m| (x - m) * (x - m));
        for q in 0..4 {
            mean[r + q] = mu[q];
            var[r + q] = va[q] / c as f32;
        }
        r += 4;
    }
    for ((row, m), v) in rows[r * c..].chunks_exact(c).zip(mean[r..].iter_mut()).zip(var[r..].iter_mut()) {
        let mu = lane_sum(row, |x| x) / c as f32;
        *m = mu;
        *v = lane_sum(row, |x| (x - mu) * (x - mu)) / c as f32;
    }
}

/// [`lane_sum`] of four consecutive rows of `c` values at once (`f(x, p[q])`).
#[inline(always)]
fn lane_sum4(quad: &[f32], c: usize, p: &[f32; 4], f: impl Fn(f32, f32) -> f32) -> [f32; 4] {
    let mut acc = [[0.0f32; 16]; 4];
    let full = c / 16 * 16;
    for j in (0..full).step_by(16) {
        for (q, a) in acc.iter_mut().enumerate() {
            let row = &quad[q * c + j..q * c + j + 16];
            for (l, &x) in a.iter_mut().zip(row) {
                *l += f(x, p[q]);
            }
        }
    }
    for (q, a) in acc.iter_mut().enumerate() {
        for (l, &x) in a.iter_mut().zip(&quad[q * c + full..q * c + c]) {
            *l += f(x, p[q]);
        }
    }
    let mut out = [0.0f32; 4];
    for (o, a) in out.iter_mut().zip(&acc) {
        for &v in a {
            *o += v;
        }
    }
    out
}

multiversion! {
    /// `row = (row - mean) * scale * w + b` for each row of `rows`.
    fn normalize_rows(rows: &mut [f32], c: usize, mean: &[f32; LN_BATCH], scale: &[f32; LN_BATCH], w: &[f32], b: &[f32]) => normalize_body
}

#[inline(always)]
fn normalize_body(rows: &mut [f32], c: usize, mean: &[f32; LN_BATCH], scale: &[f32; LN_BATCH], w: &[f32], b: &[f32]) {
    for ((row, &m), &r) in rows.chunks_exact_mut(c).zip(mean).zip(scale) {
        for ((v, &g), &bb) in row.iter_mut().zip(w).zip(b) {
            *v = (*v - m) * r * g + bb;
        }
    }
}

/// The plain (single-version) LayerNorm, the reference for the tests.
#[cfg(test)]
fn layer_norm_body(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    for row in x.chunks_exact_mut(c) {
        let mean = lane_sum(row, |v| v) / c as f32;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / c as f32;
        let rstd = 1.0 / math::sqrt(var + LN_EPS);
        for ((v, &g), &bb) in row.iter_mut().zip(w).zip(b) {
            *v = (*v - mean) * rstd * g + bb;
        }
    }
}

/// Sum of `f(v)` over `row` in 16 interleaved partial sums (a fixed order).
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut chunks = row.chunks_exact(16);
    for ch in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += f(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a += f(v);
    }
    let mut s = 0.0f32;
    for a in acc {
        s += a;
    }
    s
}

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

multiversion! {
    /// Applies folded BatchNorm to every row, in place.
    pub fn batch_norm_inplace(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) => batch_norm_body
}

#[inline(always)]
fn batch_norm_body(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
    if c == 0 {
        return;
    }
    for row in x.chunks_exact_mut(c) {
        for ((v, &s), &t) in row.iter_mut().zip(scale).zip(shift) {
            *v = *v * s + t;
        }
    }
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
    fn wide_and_baseline_builds_give_the_same_bits() {
        for c in [5usize, 16, 37, 64, 256] {
            let x: std::vec::Vec<f32> = (0..c * 7).map(|i| ((i * 7919 % 211) as f32 - 100.0) / 9.0).collect();
            let w: std::vec::Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / 40.0).collect();
            let b: std::vec::Vec<f32> = (0..c).map(|i| i as f32 / 100.0 - 0.2).collect();
            let (mut a, mut z) = (x.clone(), x.clone());
            layer_norm_inplace(&mut a, c, &w, &b);
            layer_norm_body(&mut z, c, &w, &b);
            assert!(a.iter().zip(&z).all(|(p, q)| p.to_bits() == q.to_bits()));
            let (mut a, mut z) = (x.clone(), x);
            batch_norm_inplace(&mut a, c, &w, &b);
            batch_norm_body(&mut z, c, &w, &b);
            assert!(a.iter().zip(&z).all(|(p, q)| p.to_bits() == q.to_bits()));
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
