//! Normalisations over the channel axis of row-major `[rows x c]` data.
//!
//! * LayerNorm (eps [`LN_EPS`], affine): mean and biased variance per row
//!   (two passes, f32 sums over 16 fixed lanes so they vectorise),
//!   `y = (x - mean) / sqrt(var + eps) * w + b`.
//! * BatchNorm1d in eval mode (eps [`BN_EPS`]): folded once at load time to
//!   `y = x * scale + shift` with `scale = w / sqrt(running_var + eps)`,
//!   `shift = b - running_mean * scale` (PyTorch's CPU inference form).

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

multiversion! {
    /// LayerNorm of every row of `x` (`c` channels each), in place.
    pub fn layer_norm_inplace(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) => layer_norm_body
}

#[inline(always)]
fn layer_norm_body(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    if c == 0 {
        return;
    }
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
/// `weight -> scale` and `bias -> shift`).
pub fn fold_batch_norm(weight: &mut [f32], bias: &mut [f32], mean: &[f32], var: &[f32]) {
    for (((w, b), &m), &v) in weight.iter_mut().zip(bias.iter_mut()).zip(mean).zip(var) {
        let scale = *w / math::sqrt(v + BN_EPS);
        *w = scale;
        *b -= m * scale;
    }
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
    fn batch_norm_fold_is_the_eval_formula() {
        let (mut w, mut b) = (vec![1.5f32, -0.5], vec![0.25f32, 0.0]);
        let (mean, var) = ([0.2f32, -1.0], [0.7f32, 2.0]);
        let (w0, b0) = (w.clone(), b.clone());
        fold_batch_norm(&mut w, &mut b, &mean, &var);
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
