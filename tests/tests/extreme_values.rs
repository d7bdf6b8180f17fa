//! Extreme values through every SIMD path, against the portable kernels
//! (issue 16, item 6): |x| up to 1e30 and beyond, infinities, NaN, -inf
//! masks and subnormals in the softmax exponentials (row and column form),
//! GELU and LayerNorm. A SIMD path must give NaN exactly where the portable
//! path does, the same infinities, and finite values within the documented
//! error of the portable ones (2e-7 relative for exp, 1e-6 absolute for
//! GELU, bit for bit for LayerNorm, whose vector code is the same Rust).
//!
//! The conformance pattern: every test runs its body on the table of each
//! kernel set this CPU runs ([`kernels::runnable_tables`], the others
//! reported as not run) against the portable table, through the same
//! entries the runtime calls.

use semradiff_runtime::kernels::{self, activation, norm, softmax, KernelSet, Kernels};

/// Values a score, a pre-activation or a feature can take at the edges of f32.
fn extremes() -> Vec<f32> {
    let mut v = vec![
        0.0,
        -0.0,
        1.0,
        -1.0,
        1e-45,
        -1e-45,
        1.2e-38,
        -3e-39,
        87.0,
        -87.0,
        88.7,
        -103.9,
        -104.5,
        1e10,
        -1e10,
        1e30,
        -1e30,
        3e38,
        -3e38,
        f32::MAX,
        f32::MIN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
    ];
    // A ramp across the polynomial's range, so ordinary values are covered too.
    v.extend((-60..=60).map(|i| i as f32 * 1.7));
    v
}

/// `got` and `want` agree: NaN where the other is NaN, equal infinities and
/// zeros-or-tiny alike, finite values within `rel` relative (or `abs`).
fn agree(what: &str, kern: &Kernels, input: &[f32], got: &[f32], want: &[f32], rel: f32, abs: f32) {
    assert_eq!(got.len(), want.len());
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = if w.is_nan() || g.is_nan() {
            w.is_nan() && g.is_nan()
        } else if w.is_infinite() || g.is_infinite() {
            g == w
        } else {
            (g - w).abs() <= abs.max(rel * w.abs())
        };
        assert!(ok, "{what} on {:?}: element {i} (input {}): got {g}, portable {w}", kern.set, input[i]);
    }
}

fn run_exp_rows(kern: &Kernels) {
    let base = extremes();
    // Rows of several shapes: the extremes as the row maximum, as
    // ordinary members, alone, and a finite row whose spread (2e31) is far
    // beyond f32's exp range (qk_scale = 1e30 in attention).
    let mut rows: Vec<Vec<f32>> = Vec::new();
    for &x in &base {
        rows.push(vec![x]);
        rows.push(vec![x, 0.5, -2.0, 3.0, x, -7.0, 1.0, 0.0, 2.5, -1.0, 4.0, x, 0.25, -0.5, 9.0, 1.5, x]);
        rows.push((0..37).map(|i| if i % 5 == 0 { x } else { i as f32 * 0.1 - 1.0 }).collect());
    }
    rows.push((0..33).map(|i| if i % 2 == 0 { 1e31 } else { -1e31 }).collect());
    rows.push((0..16).map(|i| if i == 3 { 0.0 } else { f32::NEG_INFINITY }).collect());
    rows.push(vec![f32::NEG_INFINITY; 19]);
    rows.push(base.clone());
    for row in &rows {
        let mut got = row.clone();
        let mut want = row.clone();
        let s_got = softmax::exp_shift_sum_on(kern, &mut got);
        let s_want = softmax::exp_shift_sum_on(KernelSet::Generic.table(), &mut want);
        agree("exp_shift_sum", kern, row, &got, &want, 2e-7, 1.3e-38);
        agree("exp_shift_sum (sum)", kern, row, &[s_got], &[s_want], 1e-6, 1.3e-38);
    }
}

fn run_exp_cols(kern: &Kernels) {
    let base = extremes();
    let cols = 32;
    for rows in [1usize, 3, 17] {
        for shift in 0..3 {
            let st: Vec<f32> = (0..rows * cols)
                .map(|i| {
                    let k = i * 7 + shift;
                    if k % 3 == 0 {
                        base[k / 3 % base.len()]
                    } else {
                        (k % 11) as f32 - 5.0
                    }
                })
                .collect();
            let (mut got, mut want) = (st.clone(), st.clone());
            let (mut s_got, mut s_want) = (vec![0.0; cols], vec![0.0; cols]);
            assert!(softmax::exp_shift_sum_cols_on(kern, &mut got, rows, cols, &mut s_got));
            assert!(softmax::exp_shift_sum_cols_on(KernelSet::Generic.table(), &mut want, rows, cols, &mut s_want));
            agree("exp_shift_sum_cols", kern, &st, &got, &want, 2e-7, 1.3e-38);
            agree("exp_shift_sum_cols (sums)", kern, &s_want, &s_got, &s_want, 1e-6, 1.3e-38);
        }
    }
    // Finite scores 2e31 apart in one column (qk_scale = 1e30).
    let mut st = vec![0.0f32; 2 * cols];
    for j in 0..cols {
        st[j] = 1e31;
        st[cols + j] = -1e31;
    }
    let (mut got, mut want) = (st.clone(), st.clone());
    let (mut s_got, mut s_want) = (vec![0.0; cols], vec![0.0; cols]);
    assert!(softmax::exp_shift_sum_cols_on(kern, &mut got, 2, cols, &mut s_got));
    assert!(softmax::exp_shift_sum_cols_on(KernelSet::Generic.table(), &mut want, 2, cols, &mut s_want));
    agree("exp_shift_sum_cols, spread 2e31", kern, &st, &got, &want, 2e-7, 1.3e-38);
    // One-hot: 1 at the maximum, 0 below (or AVX2 / NEON's documented
    // 1.2e-38 floor for inputs under -87.3).
    assert!(
        got[..cols].iter().all(|&e| e == 1.0) && got[cols..].iter().all(|&e| e < 1.3e-38),
        "{:?}: {got:?}",
        kern.set
    );
}

fn run_gelu(kern: &Kernels) {
    let xs = extremes();
    let mut got = xs.clone();
    activation::gelu_inplace_on(kern, &mut got);
    let want: Vec<f32> = xs.iter().map(|&x| activation::gelu(x)).collect();
    // GELU(x) is x itself from x = 6 on; the 1e-6 absolute bound of the
    // kernels is relative there.
    agree("gelu", kern, &xs, &got, &want, 1e-6, 1e-6);
}

/// LayerNorm with the kernels of `kern`, bit for bit against the portable table.
fn run_layer_norm(kern: &Kernels) {
    let c = 24;
    let (w, b) = weights(c);
    for input in layer_norm_cases() {
        let (mut got, mut want) = (input.clone(), input);
        norm::layer_norm_inplace_on(kern, &mut got, c, &w, &b);
        norm::layer_norm_inplace_on(KernelSet::Generic.table(), &mut want, c, &w, &b);
        let same = got.iter().zip(&want).all(|(g, w)| g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()));
        assert!(same, "layer_norm on {:?}: {got:?} vs portable {want:?}", kern.set);
    }
}

fn weights(c: usize) -> (Vec<f32>, Vec<f32>) {
    ((0..c).map(|i| 0.5 + i as f32 / 16.0).collect(), (0..c).map(|i| i as f32 / 32.0 - 0.3).collect())
}

fn layer_norm_cases() -> Vec<Vec<f32>> {
    let c = 24;
    let base = extremes();
    let mut cases = Vec::new();
    for &x in &base {
        // One extreme among ordinary channels; a row of the extreme alone;
        // 21 rows so the 4-row and the 1-row statistics paths both run.
        let mut rows: Vec<f32> = (0..21 * c).map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0).collect();
        rows[5] = x;
        rows[4 * c + 11] = x;
        rows[20 * c..].fill(x);
        cases.push(rows);
    }
    cases
}

#[test]
fn softmax_rows_agree_with_the_portable_kernels_on_extreme_values() {
    for kern in kernels::runnable_tables("extreme values: softmax rows") {
        run_exp_rows(kern);
    }
}

#[test]
fn softmax_columns_agree_with_the_portable_kernels_on_extreme_values() {
    for kern in kernels::runnable_tables("extreme values: softmax columns") {
        run_exp_cols(kern);
    }
}

#[test]
fn gelu_agrees_with_the_portable_kernels_on_extreme_values() {
    for kern in kernels::runnable_tables("extreme values: gelu") {
        run_gelu(kern);
    }
}

#[test]
fn layer_norm_gives_the_portable_bits_on_extreme_values() {
    for kern in kernels::runnable_tables("extreme values: layer norm") {
        run_layer_norm(kern);
    }
}
