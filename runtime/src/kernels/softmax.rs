//! The softmax exponential: `row <- exp(row - max(row))`, returning the sum.
//!
//! The generic path uses [`crate::math::exp`] (libm). The SIMD paths use a
//! Cephes-style polynomial (pure IEEE arithmetic with FMA, relative error
//! below 2e-7 against libm, tested below); inputs below -87.34 give 1.2e-38
//! instead of a subnormal, which cannot change a softmax whose sum is >= 1.

use super::{kernels, Kernels};

/// The softmax entries of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct SoftmaxKernels {
    /// `row <- exp(row - max(row))`, returns the sum; `row` non-empty.
    pub(crate) exp_shift_sum: fn(row: &mut [f32]) -> f32,
    /// Column numerators of a `[st.len() / cols x cols]` block into `sums`
    /// (`cols` floats); `cols` a multiple of 16 (a wrong shape does nothing).
    pub(crate) exp_cols: fn(st: &mut [f32], cols: usize, sums: &mut [f32]),
}

/// The portable entries (libm's exp).
pub(crate) const PORTABLE: SoftmaxKernels = SoftmaxKernels { exp_shift_sum: generic, exp_cols: generic_cols };

/// Whether the column kernels' shape contract holds.
fn cols_ok(st: &[f32], cols: usize, sums: &[f32]) -> bool {
    cols.is_multiple_of(16) && sums.len() == cols && (cols == 0 || st.len().is_multiple_of(cols))
}

/// Installs the AVX2 + FMA polynomial exponential.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut SoftmaxKernels) {
    fn row(row: &mut [f32]) -> f32 {
        if row.is_empty() {
            return 0.0;
        }
        // SAFETY: installed only in tables of sets that require AVX2 + FMA,
        // handed out only where the CPU runs the set.
        unsafe { super::x86_64::exp_shift_sum_avx2(row) }
    }
    fn cols(st: &mut [f32], cols: usize, sums: &mut [f32]) {
        if cols_ok(st, cols, sums) && cols > 0 {
            // SAFETY: as `row`; the shape contract was checked.
            unsafe { super::x86_64::exp_cols_avx2(st, cols, sums) }
        }
    }
    k.exp_shift_sum = row;
    k.exp_cols = cols;
}

/// Installs the AVX-512F polynomial exponential.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut SoftmaxKernels) {
    fn row(row: &mut [f32]) -> f32 {
        if row.is_empty() {
            return 0.0;
        }
        // SAFETY: installed only in tables of sets that require AVX-512F,
        // handed out only where the CPU runs the set.
        unsafe { super::x86_64::exp_shift_sum_avx512(row) }
    }
    fn cols(st: &mut [f32], cols: usize, sums: &mut [f32]) {
        if cols_ok(st, cols, sums) && cols > 0 {
            // SAFETY: as `row`; the shape contract was checked.
            unsafe { super::x86_64::exp_cols_avx512(st, cols, sums) }
        }
    }
    k.exp_shift_sum = row;
    k.exp_cols = cols;
}

/// Installs the NEON polynomial exponential.
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon(k: &mut SoftmaxKernels) {
    fn row(row: &mut [f32]) -> f32 {
        if row.is_empty() {
            return 0.0;
        }
        // SAFETY: installed only in tables of sets that require NEON,
        // handed out only where the CPU runs the set.
        unsafe { super::aarch64::exp_shift_sum_neon(row) }
    }
    fn cols(st: &mut [f32], cols: usize, sums: &mut [f32]) {
        if cols_ok(st, cols, sums) && cols > 0 {
            // SAFETY: as `row`; the shape contract was checked.
            unsafe { super::aarch64::exp_cols_neon(st, cols, sums) }
        }
    }
    k.exp_shift_sum = row;
    k.exp_cols = cols;
}

/// `row <- exp(row - max(row))`; returns the sum of the new values
/// (lane-parallel, in a fixed order). An empty row returns 0.
pub fn exp_shift_sum(row: &mut [f32]) -> f32 {
    exp_shift_sum_on(kernels(), row)
}

/// [`exp_shift_sum`] with the kernel of table `kern`.
pub fn exp_shift_sum_on(kern: &Kernels, row: &mut [f32]) -> f32 {
    if row.is_empty() {
        return 0.0;
    }
    (kern.softmax.exp_shift_sum)(row)
}

/// Column softmax numerators of a row-major `[rows x cols]` block `st`
/// (attention scores transposed: one column per query): every column is
/// replaced by `exp(x - max(column))` and `sums[j]` receives column `j`'s sum
/// (summed over rows in order). `cols` must be a multiple of 16 and
/// `sums.len() == cols`; otherwise nothing happens and `false` is returned.
pub fn exp_shift_sum_cols(st: &mut [f32], rows: usize, cols: usize, sums: &mut [f32]) -> bool {
    exp_shift_sum_cols_on(kernels(), st, rows, cols, sums)
}

/// [`exp_shift_sum_cols`] with the kernel of table `kern`.
pub fn exp_shift_sum_cols_on(kern: &Kernels, st: &mut [f32], rows: usize, cols: usize, sums: &mut [f32]) -> bool {
    if !cols.is_multiple_of(16) || sums.len() != cols || st.len() < rows * cols {
        return false;
    }
    (kern.softmax.exp_cols)(&mut st[..rows * cols], cols, sums);
    true
}

fn generic_cols(st: &mut [f32], cols: usize, sums: &mut [f32]) {
    if !cols_ok(st, cols, sums) || cols == 0 {
        return;
    }
    let mut maxes = [f32::NEG_INFINITY; 16];
    for j0 in (0..cols).step_by(16) {
        maxes.fill(f32::NEG_INFINITY);
        for row in st.chunks_exact(cols) {
            for (m, &v) in maxes.iter_mut().zip(&row[j0..j0 + 16]) {
                if v > *m {
                    *m = v;
                }
            }
        }
        let s = &mut sums[j0..j0 + 16];
        s.fill(0.0);
        for row in st.chunks_exact_mut(cols) {
            for ((v, m), acc) in row[j0..j0 + 16].iter_mut().zip(&maxes).zip(s.iter_mut()) {
                *v = crate::math::exp(*v - *m);
                *acc += *v;
            }
        }
    }
}

fn generic(row: &mut [f32]) -> f32 {
    let m = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = crate::math::exp(*v - m);
        sum += *v;
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::KernelSet;

    #[test]
    fn every_path_matches_libm() {
        // -90 .. 0 in fine steps, shifted by a max of 0.
        let base: std::vec::Vec<f32> = (0..=90_000).map(|i| -(i as f32) / 1000.0).collect();
        for kern in crate::kernels::runnable_tables("softmax") {
            let want = kern.set;
            for len in [1usize, 7, 16, 33, base.len()] {
                let mut row = base[..len].to_vec();
                let sum = exp_shift_sum_on(kern, &mut row);
                let mut ref_sum = 0.0f64;
                for (x, y) in base[..len].iter().zip(&row) {
                    let r = libm::exp(*x as f64);
                    ref_sum += r;
                    let err = (*y as f64 - r).abs() / r.max(1e-30);
                    assert!(err < 2e-7 || (r < 1.3e-38 && (*y as f64) < 1.3e-38), "{want:?} exp({x}) = {y}, want {r}");
                }
                assert!(((sum as f64) - ref_sum).abs() <= 2e-7 * len as f64 * ref_sum, "{want:?} sum");
            }
        }
    }

    #[test]
    fn column_softmax_matches_rows() {
        let (rows, cols) = (37, 48);
        let st: std::vec::Vec<f32> = (0..rows * cols).map(|i| ((i * 7919 % 1000) as f32 - 500.0) / 60.0).collect();
        let generic = KernelSet::Generic.table();
        let mut simd: std::vec::Vec<(KernelSet, std::vec::Vec<f32>, std::vec::Vec<f32>)> = std::vec::Vec::new();
        for kern in crate::kernels::runnable_tables("softmax") {
            let want = kern.set;
            let mut got = st.clone();
            let mut sums = vec![0.0; cols];
            assert!(exp_shift_sum_cols_on(kern, &mut got, rows, cols, &mut sums));
            for j in 0..cols {
                let mut col: std::vec::Vec<f32> = (0..rows).map(|p| st[p * cols + j]).collect();
                let s = exp_shift_sum_on(generic, &mut col);
                assert!((s - sums[j]).abs() <= 1e-5 * s, "{want:?} col {j}");
                for p in 0..rows {
                    assert!((col[p] - got[p * cols + j]).abs() <= 2e-7 * col[p].max(1e-30), "{want:?}");
                }
            }
            if want != KernelSet::Generic {
                simd.push((want, got, sums));
            }
        }
        // Every SIMD path computes the same polynomial with the same
        // operations, so x86 and aarch64 give the same bits (inputs above
        // -87.3); checked against a scalar transcription of it.
        let mut want_e = st.clone();
        let mut want_s = vec![0.0f32; cols];
        for j in 0..cols {
            let mx = (0..rows).map(|p| st[p * cols + j]).fold(f32::NEG_INFINITY, f32::max);
            for p in 0..rows {
                let e = poly_exp(st[p * cols + j] - mx);
                want_e[p * cols + j] = e;
                want_s[j] += e;
            }
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<std::vec::Vec<_>>();
        for (isa, got, sums) in &simd {
            assert_eq!(bits(got), bits(&want_e), "{isa:?} values");
            assert_eq!(bits(sums), bits(&want_s), "{isa:?} sums");
        }
        std::eprintln!(
            "column softmax SIMD paths checked: {:?}",
            simd.iter().map(|s| s.0).collect::<std::vec::Vec<_>>()
        );
        assert!(!exp_shift_sum_cols(&mut [0.0; 10], 1, 10, &mut [0.0; 10]));
    }

    /// The SIMD exponential in scalar form (x86_64.rs / aarch64.rs): round
    /// `x log2 e` to even, two-step reduction, degree-7 polynomial by fused
    /// multiply-adds, times `2^n` (exact).
    fn poly_exp(x: f32) -> f32 {
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];
        let fx = (x * core::f32::consts::LOG2_E).round_ties_even();
        let r = (-fx).mul_add(LN2_HI, x);
        let r = (-fx).mul_add(LN2_LO, r);
        let mut y = P[0];
        for &c in &P[1..] {
            y = y.mul_add(r, c);
        }
        let y = y.mul_add(r * r, r) + 1.0;
        y * f32::from_bits(((fx as i32 + 127) as u32) << 23)
    }

    #[test]
    fn shift_uses_the_row_max() {
        let mut row = [1.0f32, 3.0, 2.0];
        let s = exp_shift_sum(&mut row);
        assert_eq!(row[1], 1.0);
        assert!((s - (1.0 + (-1.0f64).exp() + (-2.0f64).exp()) as f32).abs() < 1e-6);
    }
}
