//! The int8 attention core's conformance tests: every table this CPU runs
//! against the portable one, bit for bit, and against an f64 softmax.
// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]

use super::*;
use crate::kernels::KernelSet;
use std::vec::Vec;

fn rnd(seed: &mut u64) -> f32 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    ((*seed >> 40) % 20001) as f32 / 10000.0 - 1.0
}

/// f64 softmax attention of every query.
fn reference(q: &[f32], k: &[f32], v: &[f32], len: usize, d: usize, scale: f32) -> Vec<f64> {
    let mut out = Vec::new();
    for qi in q.chunks_exact(d) {
        let s: Vec<f64> = k
            .chunks_exact(d)
            .map(|kr| qi.iter().zip(kr).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>() * scale as f64)
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
        let z: f64 = e.iter().sum();
        for j in 0..d {
            out.push((0..len).map(|i| e[i] * v[i * d + j] as f64).sum::<f64>() / z);
        }
    }
    out
}

fn run(kern: &Kernels, q: &[f32], k: &[f32], v: &[f32], len: usize, d: usize, scale: f32) -> Vec<f32> {
    run_as(kern, Case { q, k, v, len, d, scale }, false)
}

/// One attention problem: queries `q` (`mq x d`), keys `k` and values `v`
/// (`len x d` each), score scale `scale`.
#[derive(Clone, Copy)]
struct Case<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    len: usize,
    d: usize,
    scale: f32,
}

/// One query at a time, or (`block`) in blocks of up to [`BLOCK`].
fn run_as(kern: &Kernels, case: Case<'_>, block: bool) -> Vec<f32> {
    let Case { q, k, v, len, d, scale } = case;
    let mut bytes = vec![0i8; scratch_bytes(len, d)];
    let mut words = vec![0.0f32; scratch_words(len, d)];
    let (kr, vr) = (Rows { data: k, ld: d }, Rows { data: v, ld: d });
    let mut kv = pack_kv(kern, kr, vr, len, d, &mut bytes, &mut words).unwrap();
    assert_eq!(kv.amx, kern.set == KernelSet::Amx && d == 16);
    let mut out = vec![0.0f32; q.len()];
    if block {
        for (qb, ob) in q.chunks(BLOCK * d).zip(out.chunks_mut(BLOCK * d)) {
            kv.attend_block(qb, d, qb.len() / d, scale, ob).unwrap();
        }
    } else {
        for (qi, o) in q.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            kv.attend(qi, scale, o).unwrap();
        }
    }
    out
}

fn data(len: usize, d: usize, mq: usize, seed: u64, spread: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut s = seed | 1;
    let q = (0..mq * d).map(|_| rnd(&mut s) * spread).collect();
    let k = (0..len * d).map(|_| rnd(&mut s) * spread).collect();
    let v = (0..len * d).map(|_| rnd(&mut s)).collect();
    (q, k, v)
}

#[test]
fn weight_is_round_127_exp() {
    // Scores on a fine grid below the maximum: the weight is within one
    // code of 127 e^(x) and exactly 127 at the maximum, 0 far below.
    let c = 0.01 * LOG2E;
    assert_eq!(weight(1000, c, 1000), 127);
    for s in -2000..=1000 {
        let want = 127.0 * (((s - 1000) as f64) * 0.01).exp();
        let got = weight(s, c, 1000) as f64;
        assert!((got - want).abs() <= 0.5 + 1e-3, "s {s}: {got} vs {want}");
    }
    assert_eq!(weight(i32::MIN, c, 1000), 0);
    // Extreme maxima and scales: the maximum weighs 127, nothing wraps.
    for (mx, c) in [(i32::MAX, 1e-3), (i32::MIN + 5, 1e-3), (2_000_000_000, 1e10), (7, 0.0)] {
        assert_eq!(weight(mx, c, mx), 127, "mx {mx} c {c}");
        assert!(weight(i32::MIN, c, mx) >= 0);
    }
}

#[test]
fn huge_logits_stay_finite() {
    // Every query and key element equal to x: all scores equal the
    // maximum, far beyond 2^27 after scaling. A first version rounded
    // `max * c` and lost the maximum's weight: z = 0, NaN outputs.
    let (len, d) = (20, 16);
    for x in [3000.0f32, 6922.0, 12_000.0, 17_800.0, 1e6, 1e18] {
        let q = vec![x; d];
        let k = vec![x; len * d];
        let v: Vec<f32> = (0..len * d).map(|i| (i % 7) as f32 - 3.0).collect();
        for kern in crate::kernels::runnable_tables("int8 attention") {
            for block in [false, true] {
                let out = run_as(kern, Case { q: &q, k: &k, v: &v, len, d, scale: 0.25 }, block);
                assert!(out.iter().all(|o| o.is_finite()), "x {x} {:?} block {block}: {out:?}", kern.set);
            }
        }
    }
}

#[test]
fn every_path_is_bit_exact_with_generic() {
    for (len, d) in [(1usize, 16usize), (7, 16), (16, 16), (100, 16), (1024, 16), (37, 5), (64, 32), (33, 20)] {
        let (q, k, v) = data(len, d, 37, (len * 31 + d) as u64, 2.0);
        let scale = 1.0 / (d as f32).sqrt();
        let want = run(KernelSet::Generic.table(), &q, &k, &v, len, d, scale);
        for kern in crate::kernels::runnable_tables("int8 attention") {
            for block in [false, true] {
                let got = run_as(kern, Case { q: &q, k: &k, v: &v, len, d, scale }, block);
                let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{:?} block {block} len {len} d {d}", kern.set);
            }
        }
    }
}

#[test]
fn close_to_f64_softmax() {
    // Error relative to the largest value magnitude (1): int8 q, k, v and
    // 7-bit weights keep the output within a few per cent.
    for (len, d, spread) in [(1024usize, 16usize, 1.0f32), (1024, 16, 3.0), (300, 32, 2.0), (5, 16, 1.0)] {
        let (q, k, v) = data(len, d, 16, (len + d) as u64 * 7, spread);
        let scale = 1.0 / (d as f32).sqrt();
        let got = run(KernelSet::Generic.table(), &q, &k, &v, len, d, scale);
        let want = reference(&q, &k, &v, len, d, scale);
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (g, w) in got.iter().zip(&want) {
            num += (*g as f64 - w) * (*g as f64 - w);
            den += w * w;
        }
        let sqnr = 10.0 * (den / num).log10();
        println!("len {len} d {d} spread {spread}: SQNR {sqnr:.1} dB");
        assert!(sqnr > 20.0, "len {len} d {d} spread {spread}: SQNR {sqnr:.1} dB");
    }
}

#[test]
fn non_finite_inputs_give_nan_not_panics() {
    let (len, d) = (40, 16);
    let (q, mut k, v) = data(len, d, 2, 5, 1.0);
    let scale = 0.25;
    let mut qn = q.clone();
    qn[3] = f32::NAN;
    let out = run(KernelSet::Generic.table(), &qn, &k, &v, len, d, scale);
    assert!(out[..d].iter().all(|x| x.is_nan()) && out[d..].iter().all(|x| x.is_finite()));
    let k0 = k.clone();
    k[17] = f32::INFINITY;
    for kern in crate::kernels::runnable_tables("int8 attention") {
        assert!(run(kern, &q, &k, &v, len, d, scale).iter().all(|x| x.is_nan()));
        assert!(run_as(kern, Case { q: &q, k: &k, v: &v, len, d, scale }, true).iter().all(|x| x.is_nan()));
        let out = run_as(kern, Case { q: &qn, k: &k0, v: &v, len, d, scale }, true);
        assert!(out[..d].iter().all(|x| x.is_nan()) && out[d..].iter().all(|x| x.is_finite()), "{:?}", kern.set);
    }
}

#[test]
fn one_key_returns_its_value_and_zero_rows_work() {
    let d = 16;
    let (q, k, v) = data(1, d, 1, 9, 1.0);
    let out = run(KernelSet::Generic.table(), &q, &k, &v, 1, d, 0.25);
    for (o, x) in out.iter().zip(&v) {
        assert!((o - x).abs() <= 1.0 / 254.0 + 1e-6, "{o} vs {x}");
    }
    // All-zero keys: uniform weights, output = the mean value (quantized).
    let zeros = vec![0.0f32; 8 * d];
    let (q, _, v) = data(8, d, 1, 11, 1.0);
    let out = run(KernelSet::Avx512Vnni.table(), &q, &zeros, &v, 8, d, 0.25);
    for j in 0..d {
        let mean: f32 = (0..8).map(|i| v[i * d + j]).sum::<f32>() / 8.0;
        assert!((out[j] - mean).abs() < 0.01, "{} vs {mean}", out[j]);
    }
}

#[test]
fn bad_shapes_are_errors() {
    let mut bytes = vec![0i8; scratch_bytes(16, 16)];
    let mut words = vec![0.0f32; scratch_words(16, 16)];
    let x = vec![0.0f32; 16 * 16];
    let r = Rows { data: &x, ld: 16 };
    assert!(pack_kv(KernelSet::Generic.table(), r, r, 0, 16, &mut bytes, &mut words).is_err());
    assert!(pack_kv(KernelSet::Generic.table(), r, r, 17, 16, &mut bytes, &mut words).is_err());
    assert!(pack_kv(KernelSet::Generic.table(), r, r, 16, 16, &mut bytes[..10], &mut words).is_err());
    let wide = Rows { data: &x, ld: 1 << 62 };
    assert!(pack_kv(KernelSet::Generic.table(), wide, r, 3, 16, &mut bytes, &mut words).is_err());
    let mut kv = pack_kv(KernelSet::Generic.table(), r, r, 16, 16, &mut bytes, &mut words).unwrap();
    let mut o = [0.0f32; 4];
    assert!(kv.attend(&x[..16], 1.0, &mut o).is_err());
    let mut ob = [0.0f32; 3 * 16];
    assert!(kv.attend_block(&x, 1 << 62, 3, 1.0, &mut ob).is_err());
    assert!(kv.attend_block(&x, 16, 17, 1.0, &mut ob).is_err());
}

#[test]
fn each_table_holds_its_attention_kernels() {
    // What each set's table encodes (reading an entry runs no kernel, so
    // every built set is checked, runnable here or not): (set, VNNI offset,
    // head-16 query kernel, head-16 packing, AMX block P V). AMX has no
    // attention kernel of its own beyond the block P V (VNNI otherwise);
    // plain NEON has none (portable).
    let mut want = vec![(KernelSet::Generic, false, false, false, false)];
    if cfg!(target_arch = "x86_64") {
        want.extend([
            (KernelSet::Avx2, false, false, false, false),
            (KernelSet::Avx512, false, false, false, false),
            (KernelSet::Avx512Vnni, true, true, true, false),
            (KernelSet::Amx, true, true, true, true),
        ]);
    }
    if cfg!(target_arch = "aarch64") {
        want.extend([(KernelSet::Neon, false, false, false, false), (KernelSet::NeonDot, false, false, false, false)]);
    }
    for (set, offset, query16, pack16, block) in want {
        let a = set.built_table().attn_i8;
        let got = (a.offset, a.query16.is_some(), a.pack16.is_some(), a.block_values.is_some());
        assert_eq!(got, (offset, query16, pack16, block), "{set:?}");
    }
}
