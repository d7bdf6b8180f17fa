//! The normalisation row kernels (LayerNorm statistics and normalisation,
//! folded BatchNorm): the `norm` group of the kernel table. The layer API
//! (epsilons, the BatchNorm fold) is [`crate::nn::norm`].
//!
//! Every entry is the same Rust code; the AVX-512 sets' entries are that
//! code compiled with AVX-512F enabled (wider vectors, no FMA contraction,
//! the lane sums in a fixed order), so every table gives the same bits.

use super::{kernels, Kernels};
use crate::math;

/// LayerNorm epsilon (PyTorch default).
pub const LN_EPS: f32 = 1e-5;

/// Rows per LayerNorm batch (statistics, then `1/sqrt`, then normalisation).
const LN_BATCH: usize = 16;

/// Row statistics of at most [`LN_BATCH`] rows: `(rows, c, mean, var)`.
pub(crate) type RowStatsFn = fn(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]);
/// Row normalisation: `(rows, c, mean, scale, w, b)`.
pub(crate) type NormalizeFn =
    fn(rows: &mut [f32], c: usize, mean: &[f32; LN_BATCH], scale: &[f32; LN_BATCH], w: &[f32], b: &[f32]);
/// Folded BatchNorm: `(x, c, scale, shift)`.
pub(crate) type BatchNormFn = fn(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]);

/// The normalisation entries of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct NormKernels {
    pub(crate) row_stats: RowStatsFn,
    pub(crate) normalize_rows: NormalizeFn,
    pub(crate) batch_norm: BatchNormFn,
}

/// The portable entries.
pub(crate) const PORTABLE: NormKernels = NormKernels { row_stats, normalize_rows, batch_norm: batch_norm_rows };

/// Installs the portable code compiled for AVX-512F.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut NormKernels) {
    #[target_feature(enable = "avx512f")]
    fn stats_wide(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]) {
        row_stats(rows, c, mean, var)
    }
    #[target_feature(enable = "avx512f")]
    fn normalize_wide(
        rows: &mut [f32],
        c: usize,
        mean: &[f32; LN_BATCH],
        scale: &[f32; LN_BATCH],
        w: &[f32],
        b: &[f32],
    ) {
        normalize_rows(rows, c, mean, scale, w, b)
    }
    #[target_feature(enable = "avx512f")]
    fn batch_norm_wide(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
        batch_norm_rows(x, c, scale, shift)
    }
    // SAFETY (the three entries below): installed only in tables of sets
    // that require AVX-512F, handed out only where the CPU runs the set.
    fn stats(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]) {
        // SAFETY: see above.
        unsafe { stats_wide(rows, c, mean, var) }
    }
    fn normalize(rows: &mut [f32], c: usize, mean: &[f32; LN_BATCH], scale: &[f32; LN_BATCH], w: &[f32], b: &[f32]) {
        // SAFETY: see above.
        unsafe { normalize_wide(rows, c, mean, scale, w, b) }
    }
    fn batch_norm(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
        // SAFETY: see above.
        unsafe { batch_norm_wide(x, c, scale, shift) }
    }
    k.row_stats = stats;
    k.normalize_rows = normalize;
    k.batch_norm = batch_norm;
}

/// LayerNorm of every row of `x` (`c` channels each, weight `w` and bias
/// `b` of `c` floats), in place, eps [`LN_EPS`].
///
/// The vector passes (row statistics, normalisation) are table entries;
/// the per-row `1 / sqrt(var + eps)` runs in baseline code between them, as
/// libm's `sqrtf` is a legacy-SSE instruction that would stall inside AVX
/// code.
pub fn layer_norm_inplace(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    layer_norm_inplace_on(kernels(), x, c, w, b)
}

/// [`layer_norm_inplace`] with the kernels of table `kern`.
pub fn layer_norm_inplace_on(kern: &Kernels, x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
    if c == 0 {
        return;
    }
    let mut mean = [0.0f32; LN_BATCH];
    let mut scale = [0.0f32; LN_BATCH];
    for rows in x.chunks_mut(LN_BATCH * c) {
        let n = rows.len() / c;
        (kern.norm.row_stats)(rows, c, &mut mean, &mut scale);
        for v in scale[..n].iter_mut() {
            *v = 1.0 / math::sqrt(*v + LN_EPS);
        }
        (kern.norm.normalize_rows)(rows, c, &mean, &scale, w, b);
    }
}

/// Applies folded BatchNorm (`scale`, `shift`: `c` floats each) to every
/// row of `x` (`c` channels each), in place.
pub fn batch_norm_inplace(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
    batch_norm_inplace_on(kernels(), x, c, scale, shift)
}

/// [`batch_norm_inplace`] with the kernel of table `kern`.
pub fn batch_norm_inplace_on(kern: &Kernels, x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
    (kern.norm.batch_norm)(x, c, scale, shift)
}

/// Mean and biased variance of each row of `rows` (at most [`LN_BATCH`]
/// rows of `c > 0` channels).
#[inline(always)]
fn row_stats(rows: &[f32], c: usize, mean: &mut [f32; LN_BATCH], var: &mut [f32; LN_BATCH]) {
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

/// `row = (row - mean) * scale * w + b` for each row of `rows` (`c` channels).
#[inline(always)]
fn normalize_rows(rows: &mut [f32], c: usize, mean: &[f32; LN_BATCH], scale: &[f32; LN_BATCH], w: &[f32], b: &[f32]) {
    for ((row, &m), &r) in rows.chunks_exact_mut(c).zip(mean).zip(scale) {
        for ((v, &g), &bb) in row.iter_mut().zip(w).zip(b) {
            *v = (*v - m) * r * g + bb;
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

/// `x = x * scale + shift` per channel of every row (`c` channels).
#[inline(always)]
fn batch_norm_rows(x: &mut [f32], c: usize, scale: &[f32], shift: &[f32]) {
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

    /// The plain (single-version) LayerNorm, the reference for the tests.
    fn layer_norm_one_row_at_a_time(x: &mut [f32], c: usize, w: &[f32], b: &[f32]) {
        for row in x.chunks_exact_mut(c) {
            let mean = lane_sum(row, |v| v) / c as f32;
            let var = lane_sum(row, |v| (v - mean) * (v - mean)) / c as f32;
            let rstd = 1.0 / math::sqrt(var + LN_EPS);
            for ((v, &g), &bb) in row.iter_mut().zip(w).zip(b) {
                *v = (*v - mean) * rstd * g + bb;
            }
        }
    }

    #[test]
    fn every_table_gives_the_one_row_bits() {
        // The batched four-row statistics equal the plain one-row code, on
        // every table this CPU runs (AVX-512 sets: the code built wide).
        for kern in crate::kernels::runnable_tables("norm") {
            for c in [5usize, 16, 37, 64, 256] {
                let x: std::vec::Vec<f32> = (0..c * 7).map(|i| ((i * 7919 % 211) as f32 - 100.0) / 9.0).collect();
                let w: std::vec::Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / 40.0).collect();
                let b: std::vec::Vec<f32> = (0..c).map(|i| i as f32 / 100.0 - 0.2).collect();
                let (mut a, mut z) = (x.clone(), x.clone());
                layer_norm_inplace_on(kern, &mut a, c, &w, &b);
                layer_norm_one_row_at_a_time(&mut z, c, &w, &b);
                assert!(a.iter().zip(&z).all(|(p, q)| p.to_bits() == q.to_bits()), "{:?} c {c}", kern.set);
                let (mut a, mut z) = (x.clone(), x);
                batch_norm_inplace_on(kern, &mut a, c, &w, &b);
                for row in z.chunks_exact_mut(c) {
                    for ((v, &s), &t) in row.iter_mut().zip(&w).zip(&b) {
                        *v = *v * s + t;
                    }
                }
                assert!(a.iter().zip(&z).all(|(p, q)| p.to_bits() == q.to_bits()), "{:?} c {c}", kern.set);
            }
        }
    }
}
