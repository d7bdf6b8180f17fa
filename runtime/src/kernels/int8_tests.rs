//! The int8 GEMM's conformance tests: every table this CPU runs against
//! an independent oracle, bit for bit.
// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]

use super::super::int8_quant::{max_abs_bits, q1, row_q, RowQ};
use super::super::{gemm, gemm_scratch_len, pack_nk, packed_len, Epilogue, KernelSet, PackedMatrix};
use super::*;
use crate::error::BadValue;
use proptest::prelude::*;
use std::vec::Vec;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    /// Uniform in [-1, 1).
    fn unit(&mut self) -> f32 {
        ((self.next() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn rng(seed: u64) -> Rng {
    Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
}

/// The tables of every kernel set this CPU runs (the others reported).
fn paths() -> Vec<&'static Kernels> {
    crate::kernels::runnable_tables("int8 kernels")
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
}

/// A test problem: A [m x k], W [n x k] with per-row magnitudes varying
/// over decades (random scales), bias, old C.
struct Problem {
    m: usize,
    n: usize,
    k: usize,
    a: Vec<f32>,
    w: Vec<f32>,
    bias: Vec<f32>,
    c0: Vec<f32>,
}

fn problem(m: usize, n: usize, k: usize, seed: u64) -> Problem {
    let mut r = rng(seed);
    let rows = |rows: usize, r: &mut Rng| {
        let mut v = Vec::with_capacity(rows * k);
        for _ in 0..rows {
            let mag = 10f32.powf(r.unit() * 3.0);
            v.extend((0..k).map(|_| r.unit() * mag));
        }
        v
    };
    let a = rows(m, &mut r);
    let w = rows(n, &mut r);
    let bias = (0..n).map(|_| r.unit()).collect();
    let c0 = (0..m * n).map(|_| r.unit()).collect();
    Problem { m, n, k, a, w, bias, c0 }
}

fn pack(p: &Problem) -> (Vec<i8>, Vec<f32>) {
    let mut packed = vec![0i8; packed_i8_len(p.n, p.k)];
    let mut scales = vec![0.0f32; p.n];
    quantize_weights(&p.w, p.n, p.k, p.k, &mut packed, &mut scales).unwrap();
    (packed, scales)
}

fn run(kern: &Kernels, p: &Problem, packed: &[i8], scales: &[f32], bias: bool, acc: bool) -> Vec<f32> {
    let w = PackedI8 { data: packed, scales, n: p.n, k: p.k };
    let mut c = p.c0.clone();
    let mut s = vec![0x55i8; gemm_i8_scratch_len(p.k)];
    let epi = EpilogueI8 { bias: bias.then_some(&p.bias[..]), accumulate: acc };
    gemm_i8_on(kern, RowsF32 { m: p.m, a: &p.a, lda: p.k }, &w, &mut c, p.n, epi, &mut s).unwrap();
    c
}

/// The independent oracle: quantize with the scalar reference, exact dot
/// products in i64, the documented epilogue.
fn oracle(p: &Problem, scales: &[f32], bias: bool, acc: bool) -> Vec<f32> {
    let (m, n, k) = (p.m, p.n, p.k);
    let mut qa = vec![0i8; m * k];
    let mut sa = vec![0.0f32; m];
    for i in 0..m {
        let row = &p.a[i * k..i * k + k];
        sa[i] = match row_q(max_abs_bits(row)) {
            RowQ::Zero => 0.0,
            RowQ::NonFinite => f32::NAN,
            RowQ::Scaled { scale, inv } => {
                for (q, &x) in qa[i * k..i * k + k].iter_mut().zip(row) {
                    *q = q1(x, inv);
                }
                scale
            }
        };
    }
    let mut qw = vec![0i8; n * k];
    for j in 0..n {
        let row = &p.w[j * k..j * k + k];
        if let RowQ::Scaled { inv, .. } = row_q(max_abs_bits(row)) {
            for (q, &x) in qw[j * k..j * k + k].iter_mut().zip(row) {
                *q = q1(x, inv);
            }
        }
    }
    let mut out = p.c0.clone();
    for i in 0..m {
        for j in 0..n {
            let d: i64 = (0..k).map(|t| qa[i * k + t] as i64 * qw[j * k + t] as i64).sum();
            let mut v = (d as i32 as f32 * sa[i]) * scales[j];
            if bias {
                v += p.bias[j];
            }
            let o = &mut out[i * n + j];
            *o = if acc { *o + v } else { v };
        }
    }
    out
}

fn check_all_paths(p: &Problem, tag: &str) {
    let (packed, scales) = pack(p);
    for (bias, acc) in [(false, false), (true, false), (false, true), (true, true)] {
        let want = oracle(p, &scales, bias, acc);
        for kern in paths() {
            let got = run(kern, p, &packed, &scales, bias, acc);
            assert!(same_bits(&got, &want), "{tag}: {:?} {}x{}x{} bias {bias} acc {acc}", kern.set, p.m, p.n, p.k);
        }
    }
}

#[test]
fn detection_finds_the_cpu_paths() {
    // The tests below compare every table this machine runs; make sure the
    // probe does not silently leave out a set the CPU has.
    #[cfg(target_arch = "x86_64")]
    {
        let has = |f: &str| match f {
            "avx2" => std::is_x86_feature_detected!("avx2"),
            "fma" => std::is_x86_feature_detected!("fma"),
            "f16c" => std::is_x86_feature_detected!("f16c"),
            "popcnt" => std::is_x86_feature_detected!("popcnt"),
            "avx512f" => std::is_x86_feature_detected!("avx512f"),
            "avx512bw" => std::is_x86_feature_detected!("avx512bw"),
            _ => std::is_x86_feature_detected!("avx512vnni"),
        };
        let avx2 = ["avx2", "fma", "f16c", "popcnt"].iter().all(|f| has(f));
        assert_eq!(KernelSet::Avx2.runs_here(), avx2);
        assert_eq!(
            KernelSet::Avx512Vnni.runs_here(),
            avx2 && ["avx512f", "avx512bw", "avx512vnni"].iter().all(|f| has(f))
        );
    }
    #[cfg(target_arch = "aarch64")]
    {
        assert!(KernelSet::Neon.runs_here());
        assert_eq!(KernelSet::NeonDot.runs_here(), std::arch::is_aarch64_feature_detected!("dotprod"));
    }
    std::eprintln!("int8 tables: {:?}", paths().iter().map(|k| k.set).collect::<Vec<_>>());
}

#[test]
fn each_table_holds_its_int8_tiles() {
    // The tile family every set's table encodes (choosing a family runs no
    // kernel, so every built set is checked, runnable here or not):
    // (set, k, rows per tile, |q| rows, q + 128 rows, AMX).
    let mut want = vec![(KernelSet::Generic, 64, 4, false, false, false)];
    if cfg!(target_arch = "x86_64") {
        want.extend([
            (KernelSet::Avx2, 64, 4, true, false, false),
            // AVX-512F without VNNI keeps the AVX2 int8 tiles.
            (KernelSet::Avx512, 64, 4, true, false, false),
            (KernelSet::Avx512Vnni, 128, 12, false, true, false),
            // AMX takes whole 64-step reductions of at least 128 steps only.
            (KernelSet::Amx, 128, 32, false, false, true),
            (KernelSet::Amx, 64, 12, false, true, false),
            (KernelSet::Amx, 200, 12, false, true, false),
        ]);
    }
    if cfg!(target_arch = "aarch64") {
        want.extend([(KernelSet::Neon, 64, 2, false, false, false), (KernelSet::NeonDot, 64, 4, false, false, false)]);
    }
    for (set, k, mr, abs, offset, amx) in want {
        let t = (set.built_table().int8.gemm)(k);
        assert_eq!((t.mr, t.abs, t.offset, t.amx), (mr, abs, offset, amx), "{set:?} k {k}");
    }
}

#[test]
fn layout_sums_and_scales() {
    let (n, k) = (19, 9);
    let w_q: Vec<i8> = (0..n * k).map(|i| ((i * 37) % 255) as i8).map(|v| v.max(-127)).collect();
    let mut packed = vec![7i8; packed_i8_len(n, k)];
    pack_weights_i8(&w_q, n, k, k, &mut packed).unwrap();
    let pb = panel_bytes(k);
    assert_eq!(pb, 3 * 64 + 64);
    assert_eq!(packed.len(), 2 * pb);
    for j in 0..32 {
        for p in 0..12 {
            let got = packed[(j / 16) * pb + (p / 4) * 64 + (j % 16) * 4 + p % 4];
            let want = if j < n && p < k { w_q[j * k + p] } else { 0 };
            assert_eq!(got, want, "j {j} p {p}");
        }
        let s0 = (j / 16) * pb + 3 * 64 + (j % 16) * 4;
        let sum = i32::from_ne_bytes([0, 1, 2, 3].map(|b| packed[s0 + b] as u8));
        let want: i32 = if j < n { w_q[j * k..j * k + k].iter().map(|&v| v as i32).sum() } else { 0 };
        assert_eq!(sum, want, "sum of column {j}");
    }
    // quantize_weights = scales + pack of the reference quantization.
    let w: Vec<f32> = (0..n * k).map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.37).collect();
    let mut packed2 = vec![0i8; packed_i8_len(n, k)];
    let mut scales = vec![0.0; n];
    quantize_weights(&w, n, k, k, &mut packed2, &mut scales).unwrap();
    let mut q = vec![0i8; n * k];
    let mut s2 = vec![0.0; n];
    quantize_rows(n, &w, k, k, &mut q, k, &mut s2).unwrap();
    assert_eq!(scales, s2);
    let mut packed3 = vec![0i8; packed_i8_len(n, k)];
    pack_weights_i8(&q, n, k, k, &mut packed3).unwrap();
    assert_eq!(packed2, packed3);
    for j in 0..n {
        let max = w[j * k..j * k + k].iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert_eq!(scales[j], max / 127.0);
        for p in 0..k {
            let back = q[j * k + p] as f32 * scales[j];
            assert!((back - w[j * k + p]).abs() <= scales[j] * 0.5001, "j {j} p {p}");
        }
    }
}

#[test]
fn rounding_is_half_even_in_every_path() {
    // max = 127 -> inv = 1 exactly: q is the rounded input itself.
    let base = [127.0f32, 0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 126.5, -126.5, 3.5, 0.49999997, -0.0, 4.4, -4.6];
    let want = [127i8, 0, 2, 2, 0, -2, -2, 126, -126, 4, 0, 0, 4, -5];
    for len in [14usize, 31, 32, 33, 47, 64, 70] {
        let row: Vec<f32> = (0..len).map(|i| base[i % base.len()]).collect();
        for kern in paths() {
            for offset in [false, true] {
                let mut q = vec![9i8; len];
                let s = (kern.int8.quantize)(&row, &mut q, offset);
                assert_eq!(s, 1.0);
                for (i, &v) in q.iter().enumerate() {
                    let want = want[i % want.len()];
                    let want = if offset { (want as i32 + 128) as u8 as i8 } else { want };
                    assert_eq!(v, want, "{:?} len {len} i {i} offset {offset}", kern.set);
                }
            }
        }
    }
    // Values a hair above 127 after scaling clamp to 127.
    let row = [1.0f32, -1.0, 0.999_999_94];
    let mut q = [0i8; 3];
    for kern in paths() {
        let s = (kern.int8.quantize)(&row, &mut q, false);
        assert_eq!((s, q), (1.0 / 127.0, [127, -127, 127]), "{:?}", kern.set);
    }
}

#[test]
fn zero_tiny_and_non_finite_rows() {
    let (n, k) = (21, 37);
    let mut p = problem(7, n, k, 3);
    p.a[..k].fill(0.0); // row 0 all zero
    p.a[k..2 * k].iter_mut().enumerate().for_each(|(i, v)| *v = (i as f32 - 18.0) * 1e-33); // row 1 tiny
    p.a[2 * k + 5] = f32::NAN; // row 2 NaN
    p.a[3 * k + 36] = f32::INFINITY; // row 3 +inf
    p.a[4 * k] = f32::NEG_INFINITY; // row 4 -inf
    p.a[5 * k..6 * k].fill(-0.0); // row 5 negative zeros
    let mut q = vec![0i8; 7 * k];
    let mut s = vec![1.0f32; 7];
    quantize_rows(7, &p.a, k, k, &mut q, k, &mut s).unwrap();
    assert_eq!((s[0], s[1], s[5]), (0.0, 0.0, 0.0));
    assert!(s[2].is_nan() && s[3].is_nan() && s[4].is_nan());
    assert!(q[..6 * k].iter().all(|&v| v == 0));
    assert!(s[6] > 0.0);
    let (packed, scales) = pack(&p);
    for kern in paths() {
        let got = run(kern, &p, &packed, &scales, true, false);
        for r in [0, 1, 5] {
            assert!(same_bits(&got[r * n..r * n + n], &p.bias), "{:?} row {r}: bias only", kern.set);
        }
        for r in 2..5 {
            assert!(got[r * n..r * n + n].iter().all(|v| v.is_nan()), "{:?} row {r}: NaN", kern.set);
        }
        assert!(got[6 * n..].iter().all(|v| v.is_finite()));
    }
    check_all_paths(&p, "special rows");
    // Non-finite weights are an error; zero weight rows give bias only.
    let mut packed = vec![0i8; packed_i8_len(2, 3)];
    let mut sc = vec![0.0; 2];
    let err = quantize_weights(&[0.0, 1.0, 2.0, 3.0, f32::NAN, 1.0], 2, 3, 3, &mut packed, &mut sc);
    assert_eq!(err, Err(Error::BadValue { what: "int8.w", index: 4, kind: BadValue::NaN }));
    quantize_weights(&[0.0; 6], 2, 3, 3, &mut packed, &mut sc).unwrap();
    assert_eq!(sc, [0.0, 0.0]);
}

#[test]
fn extreme_values_do_not_saturate() {
    // |q| = 127 everywhere: every maddubs pair is +-2 127^2 = +-32258 and
    // every i16 sum of two NEON products is +-32258 (< 32767); the VNNI
    // unsigned operand reaches 255. The sums are exact (checked against
    // the i64 value through the epilogue).
    for &k in &[1usize, 2, 3, 4, 7, 8, 16, 33, 64, 255, 1100, 4099] {
        for pattern in 0..4u32 {
            let (m, n) = (13, 35);
            let sign = |i: usize, j: usize| -> f32 {
                let negative = match pattern {
                    0 => false,
                    1 => true,
                    2 => (i + j) % 2 == 1,
                    _ => (i * 7 + j * 3) % 5 < 2,
                };
                1.0 - 2.0 * negative as u8 as f32
            };
            let a: Vec<f32> = (0..m * k).map(|x| sign(x / k, x % k) * 3.0).collect();
            let w: Vec<f32> = (0..n * k).map(|x| -sign(x % k, x / k + 1) * 0.25).collect();
            let p = Problem { m, n, k, a, w, bias: vec![0.0; n], c0: vec![0.0; m * n] };
            let (packed, scales) = pack(&p);
            let want = oracle(&p, &scales, false, false);
            let sa = 3.0f32 / 127.0;
            for i in 0..m {
                for j in 0..n {
                    let d: i64 = (0..k).map(|t| 127 * 127 * (sign(i, t) * -sign(t, j + 1)) as i64).sum();
                    assert_eq!(want[i * n + j], (d as f32 * sa) * scales[j]);
                }
            }
            for kern in paths() {
                let got = run(kern, &p, &packed, &scales, false, false);
                assert!(same_bits(&got, &want), "{:?} k {k} pattern {pattern}", kern.set);
            }
        }
    }
    // The largest supported k: exact i32 sums of 127 * 127 * 2^17.
    let k = K_MAX_I8;
    let p = Problem { m: 1, n: 1, k, a: vec![1.0; k], w: vec![-1.0; k], bias: vec![0.0], c0: vec![0.0] };
    let (packed, scales) = pack(&p);
    let want = ((-(127 * 127 * k as i64)) as f32 * (1.0f32 / 127.0)) * scales[0];
    for kern in paths() {
        assert_eq!(run(kern, &p, &packed, &scales, false, false), [want], "{:?}", kern.set);
    }
}

#[test]
fn every_path_is_bit_exact_on_many_shapes() {
    let mut seed = 1;
    for &m in &[1usize, 2, 3, 5, 12, 13, 25, 40] {
        for &(n, k) in &[(1usize, 1usize), (16, 4), (17, 5), (33, 3), (48, 63), (64, 64), (7, 129), (100, 255)] {
            check_all_paths(&problem(m, n, k, seed), "grid");
            seed += 1;
        }
    }
    // Whole 64-step reductions (the AMX tiles) with partial row and column blocks.
    for &(m, n, k) in &[(70usize, 48usize, 128usize), (33, 33, 256), (64, 96, 192), (17, 16, 128)] {
        check_all_paths(&problem(m, n, k, seed), "k % 64 == 0");
        seed += 1;
    }
    for &(m, n, k) in &[(3usize, 31usize, 1100usize), (14, 64, 1024), (1, 257, 513), (26, 40, 1031), (9, 1, 1099)] {
        check_all_paths(&problem(m, n, k, seed), "long k");
        seed += 1;
    }
    // k = 0: the product is zero, the output is the bias.
    check_all_paths(&problem(5, 20, 0, 99), "k = 0");
}

#[test]
fn rows_do_not_depend_on_their_block() {
    let p = problem(29, 40, 45, 11);
    let (packed, scales) = pack(&p);
    let w = PackedI8 { data: &packed, scales: &scales, n: p.n, k: p.k };
    let mut s = vec![0i8; gemm_i8_scratch_len(p.k)];
    let mut all = vec![0.0; p.m * p.n];
    gemm_i8(RowsF32 { m: p.m, a: &p.a, lda: p.k }, &w, &mut all, p.n, EpilogueI8::default(), &mut s).unwrap();
    for i in 0..p.m {
        let mut one = vec![0.0; p.n];
        gemm_i8(RowsF32 { m: 1, a: &p.a[i * p.k..], lda: p.k }, &w, &mut one, p.n, EpilogueI8::default(), &mut s)
            .unwrap();
        assert_eq!(&all[i * p.n..(i + 1) * p.n], &one[..]);
    }
    // Strided A and C (lda > k, ldc > n) touch only their own elements.
    let (lda, ldc) = (p.k + 3, p.n + 5);
    let mut a2 = vec![0.0f32; p.m * lda];
    for i in 0..p.m {
        a2[i * lda..i * lda + p.k].copy_from_slice(&p.a[i * p.k..(i + 1) * p.k]);
    }
    for kern in paths() {
        let mut c2 = vec![-7.0f32; p.m * ldc];
        gemm_i8_on(kern, RowsF32 { m: p.m, a: &a2, lda }, &w, &mut c2, ldc, EpilogueI8::default(), &mut s).unwrap();
        for i in 0..p.m {
            assert_eq!(&c2[i * ldc..i * ldc + p.n], &all[i * p.n..(i + 1) * p.n], "{:?}", kern.set);
            assert!(c2[i * ldc + p.n..(i + 1) * ldc].iter().all(|&v| v == -7.0));
        }
    }
}

#[test]
fn approximates_the_f32_gemm() {
    // Per element, |C_q - C| <= sum_p |a_p| sw / 2 + |w_p| sa / 2 + sa sw / 4
    // (quantization error of each factor, at most half a step), plus
    // f32 rounding of both results.
    for &(m, n, k) in &[(17usize, 33usize, 64usize), (8, 64, 256), (5, 20, 1024)] {
        let p = problem(m, n, k, 7 + k as u64);
        let (packed, scales) = pack(&p);
        let got = run(kernels(), &p, &packed, &scales, true, false);
        let mut f32_packed = vec![0.0; packed_len(n, k)];
        pack_nk(&p.w, n, k, k, &mut f32_packed);
        let pm = PackedMatrix { data: &f32_packed, n, k };
        let mut cf = vec![0.0f32; m * n];
        let epi = Epilogue { bias: Some(&p.bias), ..Epilogue::default() };
        gemm(RowsF32 { m, a: &p.a, lda: k }, &pm, &mut cf, n, epi, &mut vec![0.0; gemm_scratch_len(k)]).unwrap();
        let mut worst = 0.0f64;
        for i in 0..m {
            let row = &p.a[i * k..(i + 1) * k];
            let sa = row.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64 / 127.0;
            for j in 0..n {
                let wr = &p.w[j * k..(j + 1) * k];
                let sw = scales[j] as f64;
                let exact: f64 = row.iter().zip(wr).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>() + p.bias[j] as f64;
                let mag: f64 = row.iter().zip(wr).map(|(&x, &y)| (x as f64 * y as f64).abs()).sum::<f64>();
                let bound: f64 = row
                    .iter()
                    .zip(wr)
                    .map(|(&x, &y)| (x as f64).abs() * sw / 2.0 + (y as f64).abs() * sa / 2.0 + sa * sw / 4.0)
                    .sum::<f64>();
                let fl = 1e-6 * (mag + p.bias[j].abs() as f64) * (k as f64).sqrt() + 1e-30;
                let e = (got[i * n + j] as f64 - exact).abs();
                assert!(e <= bound * 1.0001 + fl, "{m}x{n}x{k} ({i}, {j}): {e} > {bound}");
                assert!((cf[i * n + j] as f64 - exact).abs() <= fl * 10.0);
                worst = worst.max(e / bound.max(1e-30));
            }
        }
        // The bound is not vacuous: typical errors are far below it.
        assert!(worst < 0.5, "{m}x{n}x{k}: worst error / bound {worst}");
    }
}

#[test]
fn prequantized_rows_give_the_same_bits() {
    // Every tile family's shapes: partial row tiles, partial panels,
    // whole-64 reductions (AMX) and odd ones; zero and NaN rows.
    for (i, &(m, n, k)) in
        [(1usize, 1usize, 1usize), (5, 17, 7), (13, 33, 64), (37, 48, 128), (33, 20, 203)].iter().enumerate()
    {
        let mut p = problem(m, n, k, 40 + i as u64);
        p.a[..k].fill(0.0);
        if m > 2 {
            p.a[2 * k] = f32::NAN;
        }
        let (packed, scales) = pack(&p);
        let w = PackedI8 { data: &packed, scales: &scales, n, k };
        let (mut q, mut qs) = (vec![0i8; m * k], vec![0.0f32; m]);
        quantize_rows(m, &p.a, k, k, &mut q, k, &mut qs).unwrap();
        for acc in [false, true] {
            let epi = EpilogueI8 { bias: Some(&p.bias[..]), accumulate: acc };
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let mut s = vec![0i8; gemm_i8_scratch_len(k)];
            let mut want = p.c0.clone();
            gemm_i8(RowsF32 { m, a: &p.a, lda: k }, &w, &mut want, n, epi, &mut s).unwrap();
            let mut got = p.c0.clone();
            gemm_i8_quantized(RowsI8 { m, q: &q, ldq: k, scales: &qs }, &w, &mut got, n, epi, &mut s).unwrap();
            assert_eq!(bits(&got), bits(&want), "m {m} n {n} k {k} acc {acc}");
            // Every instruction set's form of the rows (VNNI offset, AVX2 |q|, plain).
            for kern in paths() {
                let mut got = p.c0.clone();
                gemm_i8_quantized_on(kern, RowsI8 { m, q: &q, ldq: k, scales: &qs }, &w, &mut got, n, epi, &mut s)
                    .unwrap();
                assert_eq!(bits(&got), bits(&want), "{:?}: m {m} n {n} k {k} acc {acc}", kern.set);
            }
        }
    }
    // k = 0: scale 0 whatever the caller passes, as gemm_i8 (bias only).
    let empty = PackedI8 { data: &[0i8; 128], scales: &[1.0; 3], n: 3, k: 0 };
    let (mut want, mut got) = (vec![7.0f32; 6], vec![7.0f32; 6]);
    let bias = [0.5f32, -1.0, 2.0];
    let epi = EpilogueI8 { bias: Some(&bias), accumulate: false };
    gemm_i8(RowsF32 { m: 2, a: &[], lda: 0 }, &empty, &mut want, 3, epi, &mut []).unwrap();
    gemm_i8_quantized(RowsI8 { m: 2, q: &[], ldq: 0, scales: &[f32::NAN, 1.0] }, &empty, &mut got, 3, epi, &mut [])
        .unwrap();
    assert_eq!(got, want);
    let r = gemm_i8_quantized(RowsI8 { m: 2, q: &[], ldq: 0, scales: &[] }, &empty, &mut got, 3, epi, &mut []);
    assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_scales", .. })), "{r:?}");
    let p = problem(2, 3, 5, 9);
    let (packed, scales) = pack(&p);
    let w = PackedI8 { data: &packed, scales: &scales, n: 3, k: 5 };
    let (mut c, mut s) = (vec![0.0; 6], vec![0i8; gemm_i8_scratch_len(5)]);
    let epi = EpilogueI8::default();
    let q = [1i8, 2, 3, 4, 5, 6, -128, 8, 9, 10];
    let r = gemm_i8_quantized(RowsI8 { m: 2, q: &q, ldq: 5, scales: &[1.0, 1.0] }, &w, &mut c, 3, epi, &mut s);
    assert!(matches!(r, Err(Error::BadConfig { field: "int8.a_q", .. })), "{r:?}");
    let r = gemm_i8_quantized(RowsI8 { m: 2, q: &q[..9], ldq: 5, scales: &[1.0, 1.0] }, &w, &mut c, 3, epi, &mut s);
    assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_q", .. })), "{r:?}");
    let r = gemm_i8_quantized(RowsI8 { m: 2, q: &[0; 10], ldq: 5, scales: &[1.0] }, &w, &mut c, 3, epi, &mut s);
    assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_scales", .. })), "{r:?}");
}

#[test]
fn short_slices_and_bad_shapes_are_errors() {
    let p = problem(3, 5, 7, 1);
    let (packed, scales) = pack(&p);
    let w = PackedI8 { data: &packed, scales: &scales, n: 5, k: 7 };
    let mut c = vec![0.0; 15];
    let mut s = vec![0i8; gemm_i8_scratch_len(7)];
    let epi = EpilogueI8::default();
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a[..20], lda: 7 }, &w, &mut c, 5, epi, &mut s).is_err());
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 6 }, &w, &mut c, 5, epi, &mut s).is_err());
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &w, &mut c[..14], 5, epi, &mut s).is_err());
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &w, &mut c, 4, epi, &mut s).is_err());
    assert!(
        gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &w, &mut c, 5, epi, &mut s[..gemm_i8_scratch_len(7) - 1]).is_err()
    );
    let short = PackedI8 { data: &packed[..packed.len() - 1], ..w };
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &short, &mut c, 5, epi, &mut s).is_err());
    let short = PackedI8 { scales: &scales[..4], ..w };
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &short, &mut c, 5, epi, &mut s).is_err());
    let epi_b = EpilogueI8 { bias: Some(&p.bias[..4]), accumulate: false };
    assert!(gemm_i8(RowsF32 { m: 3, a: &p.a, lda: 7 }, &w, &mut c, 5, epi_b, &mut s).is_err());
    let huge = PackedI8 { data: &[], scales: &[], n: 1, k: K_MAX_I8 + 1 };
    assert!(matches!(
        gemm_i8(RowsF32 { m: 1, a: &[], lda: 0 }, &huge, &mut c, 1, epi, &mut s),
        Err(Error::BadConfig { .. })
    ));
    // Overflowing extents are errors, not wrapped bounds checks.
    assert!(gemm_i8(RowsF32 { m: usize::MAX, a: &p.a, lda: 7 }, &w, &mut c, usize::MAX, epi, &mut s).is_err());
    assert!(gemm_i8(RowsF32 { m: 0, a: &[], lda: 7 }, &w, &mut [], 5, epi, &mut []).is_ok());
    let mut pk = vec![0i8; packed_i8_len(2, 2)];
    assert!(pack_weights_i8(&[1, 2, -128, 4], 2, 2, 2, &mut pk).is_err());
    assert!(pack_weights_i8(&[1, 2, 3], 2, 2, 2, &mut pk).is_err());
    assert!(pack_weights_i8(&[1, 2, 3, 4], 2, 2, 2, &mut pk[..1]).is_err());
    let mut sc = [0.0f32; 1];
    assert!(quantize_weights(&[1.0; 4], 2, 2, 2, &mut pk, &mut sc).is_err());
    let mut q = [0i8; 3];
    assert!(quantize_rows(2, &[1.0; 4], 2, 2, &mut q, 2, &mut [0.0; 2]).is_err());
    assert!(quantize_rows(2, &[1.0; 4], 2, 2, &mut [0; 4], 2, &mut [0.0; 1]).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn simd_paths_match_the_oracle(m in 1usize..40, n in 1usize..70, k in 0usize..300, seed in 0u64..10_000, bias: bool, acc: bool) {
        let p = problem(m, n, k, seed);
        let (packed, scales) = pack(&p);
        let want = oracle(&p, &scales, bias, acc);
        for kern in paths() {
            let got = run(kern, &p, &packed, &scales, bias, acc);
            prop_assert!(same_bits(&got, &want), "{:?}", kern.set);
        }
    }
}
