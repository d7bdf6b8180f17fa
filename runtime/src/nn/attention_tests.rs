//! Serialized attention's tests: the f64 per-patch reference, bit equality
//! across threads and head groups, the int8 qkv and int8 core accuracy, and
//! the refused inputs.
// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]

use super::*;
use crate::kernels::{PerWorker, Serial, ThreadPool};
use std::vec::Vec;

/// Naive reference: for each sorted position, its owning patch per the
/// rule, then per head a full softmax over that patch (f64).
fn naive(dims: Dims, x: &[f32], order: &[u32], w: &[f32], b: &[f32], scale: f32) -> Vec<f32> {
    let Dims { n, c, heads, p } = dims;
    let d = c / heads;
    let qkv: Vec<f64> = (0..n)
        .flat_map(|i| {
            (0..3 * c)
                .map(move |o| (0..c).map(|k| x[i * c + k] as f64 * w[o * c + k] as f64).sum::<f64>() + b[o] as f64)
        })
        .collect();
    let mut out = vec![0.0f32; n * c];
    for pos in 0..n {
        let (start, len) = if n <= p {
            (0, n)
        } else if pos < n / p * p {
            (pos / p * p, p)
        } else {
            (n - p, p)
        };
        let qi = order[pos] as usize;
        for h in 0..heads {
            let q: Vec<f64> = (0..d).map(|j| ((qkv[qi * 3 * c + h * d + j] as f32) * scale) as f64).collect();
            let scores: Vec<f64> = (start..start + len)
                .map(|kp| {
                    let ki = order[kp] as usize;
                    (0..d).map(|j| q[j] * qkv[ki * 3 * c + c + h * d + j]).sum::<f64>()
                })
                .collect();
            let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for j in 0..d {
                let v: f64 = (start..start + len)
                    .zip(&e)
                    .map(|(kp, ev)| ev * qkv[order[kp] as usize * 3 * c + 2 * c + h * d + j])
                    .sum();
                out[qi * c + h * d + j] = (v / z) as f32;
            }
        }
    }
    out
}

fn case(n: usize, c: usize, heads: usize, p: usize, threads: usize) -> (Vec<f32>, Vec<f32>) {
    case_p(n, c, heads, p, threads, false)
}

fn case_p(n: usize, c: usize, heads: usize, p: usize, threads: usize, int8: bool) -> (Vec<f32>, Vec<f32>) {
    case_g(Dims { n, c, heads, p }, threads, Run { int8, group: None, norm: false, core: Core::F32 })
}

/// A test layer: `n` points, `c` channels, `heads` heads, patch `p`.
#[derive(Clone, Copy)]
struct Dims {
    n: usize,
    c: usize,
    heads: usize,
    p: usize,
}

/// How a test run computes: int8 qkv weights when `int8`, `group` heads
/// per task, a LayerNorm on the rows when `norm`, the attention core `core`.
#[derive(Clone, Copy)]
struct Run {
    int8: bool,
    group: Option<usize>,
    norm: bool,
    core: Core,
}

/// One attention run of `dims` on `threads` threads as `run` says, and the
/// f64 reference of the un-normed run.
fn case_g(dims: Dims, threads: usize, run: Run) -> (Vec<f32>, Vec<f32>) {
    let (Dims { n, c, heads, p }, Run { int8, group, norm, core }) = (dims, run);
    let mut seed = (n * 131 + c * 7 + p) as u64 | 1;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        ((seed >> 40) % 2001) as f32 / 1000.0 - 1.0
    };
    let x: Vec<f32> = (0..n * c).map(|_| rnd()).collect();
    let w: Vec<f32> = (0..3 * c * c).map(|_| rnd() * 0.5).collect();
    let b: Vec<f32> = (0..3 * c).map(|_| rnd() * 0.1).collect();
    // A permutation: i -> (i * a + 3) mod n with gcd(a, n) = 1.
    let a = (1..n.max(2)).rev().find(|a| gcd(*a, n) == 1).unwrap_or(1);
    let order: Vec<u32> = (0..n).map(|i| ((i * a + 3) % n) as u32).collect();
    let scale = (1.0 / ((c / heads) as f64).sqrt()) as f32;
    let mut pw = vec![0.0; qkv_packed_len(c, heads)];
    let mut pb = vec![0.0; 3 * c];
    pack_qkv(&w, Some(&b), c, heads, &mut pw, Some(&mut pb));
    let (mut q, mut qs) = (vec![0i8; 3 * c * c], vec![0.0f32; 3 * c]);
    kernels::quantize_rows(3 * c, &w, c, c, &mut q, c, &mut qs).unwrap();
    let (mut pq, mut pqs) = (vec![0i8; qkv_packed_i8_len(c, heads)], vec![0.0f32; 3 * c]);
    let mut tmp = vec![0i8; 3 * c * c / heads];
    pack_qkv_i8(&q, &qs, c, heads, &mut pq, &mut pqs, &mut tmp).unwrap();
    let data = if int8 { QkvData::I8 { q: &pq, scales: &pqs } } else { QkvData::F32(&pw) };
    let aw = AttentionWeights { qkv: data, qkv_bias: Some(&pb), channels: c, heads, scale, core };
    let int8_core = core == Core::Int8;
    let len = scratch_len(c, heads, p.min(n), int8_core);
    let mut sbuf = vec![0.0; len * threads];
    let scratch = PerWorker::new(&mut sbuf, threads);
    let mut ibuf = vec![0i8; scratch_i8_len(c, heads, p.min(n), int8_core) * threads];
    let iscratch = PerWorker::new(&mut ibuf, threads);
    let mut out = vec![f32::NAN; n * c];
    let (gamma, beta): (Vec<f32>, Vec<f32>) = (0..c).map(|i| (1.0 + 0.01 * i as f32, 0.02 * i as f32)).unzip();
    let rn = if norm { Some((&gamma[..], &beta[..])) } else { None };
    let input = AttentionInput { x: &x, n, norm: rn, order: &order, patch: p };
    let s = Scratch { f32s: &scratch, i8s: &iscratch };
    if threads == 1 {
        attention_with_group(&Serial, input, &aw, &mut out, s, group).unwrap();
    } else {
        let pool = ThreadPool::new(threads).unwrap();
        attention_with_group(&pool, input, &aw, &mut out, s, group).unwrap();
    }
    (out, naive(dims, &x, &order, &w, &b, scale))
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[test]
fn patch_rule() {
    assert_eq!(patch_count(5, 8), 1);
    assert_eq!(patch_span(5, 8, 0), (0, 5, 0, 5));
    assert_eq!(patch_count(16, 8), 2);
    assert_eq!(patch_span(16, 8, 1), (8, 8, 0, 8));
    assert_eq!(patch_count(19, 8), 3);
    assert_eq!(patch_span(19, 8, 2), (11, 8, 5, 8));
}

#[test]
fn matches_naive_per_patch() {
    for &(n, c, heads, p) in &[
        (30, 16, 2, 64),
        (64, 32, 2, 64),
        (128, 32, 2, 64),
        (200, 16, 1, 64),
        (203, 48, 3, 64),
        (150, 64, 4, 20),
        (77, 8, 1, 7),
    ] {
        let (got, want) = case(n, c, heads, p, 1);
        let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0.0, f32::max);
        assert!(err < 2e-5, "n {n} c {c} h {heads} p {p}: err {err}");
    }
}

#[test]
fn thread_count_does_not_change_bits() {
    let (a, _) = case(203, 32, 2, 48, 1);
    let (b, _) = case(203, 32, 2, 48, 3);
    assert_eq!(a, b);
    let (a, _) = case_p(203, 32, 2, 48, 1, true);
    let (b, _) = case_p(203, 32, 2, 48, 3, true);
    assert_eq!(a, b);
}

/// SQNR (dB) of `got` against `want`.
fn sqnr(got: &[f32], want: &[f32]) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (g, w) in got.iter().zip(want) {
        num += (*g as f64 - *w as f64).powi(2);
        den += (*w as f64).powi(2);
    }
    10.0 * (den / num).log10()
}

#[test]
fn int8_core_is_close_to_the_f64_reference() {
    // Every patch rule (one patch, full patches, an overlapping last
    // one), head widths 8 and 16, int8 and f32 qkv weights.
    for &(n, c, heads, p) in &[(30, 16, 1, 64), (128, 32, 2, 64), (203, 48, 3, 64), (150, 64, 4, 20), (77, 8, 1, 7)] {
        for int8 in [false, true] {
            let (got, want) =
                case_g(Dims { n, c, heads, p }, 1, Run { int8, group: None, norm: false, core: Core::Int8 });
            let db = sqnr(&got, &want);
            assert!(db > 30.0, "n {n} c {c} h {heads} p {p} int8 {int8}: SQNR {db:.1} dB");
            let (f32_core, _) =
                case_g(Dims { n, c, heads, p }, 1, Run { int8, group: None, norm: false, core: Core::F32 });
            assert!(got != f32_core, "the int8 core ran");
        }
    }
}

#[test]
fn int8_core_bits_do_not_depend_on_threads_or_grouping() {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (base, _) = case_g(
        Dims { n: 203, c: 64, heads: 4, p: 48 },
        1,
        Run { int8: true, group: Some(1), norm: true, core: Core::Int8 },
    );
    for (threads, g) in [(1, 4), (2, 1), (3, 2), (2, 4)] {
        let (got, _) = case_g(
            Dims { n: 203, c: 64, heads: 4, p: 48 },
            threads,
            Run { int8: true, group: Some(g), norm: true, core: Core::Int8 },
        );
        assert_eq!(bits(&got), bits(&base), "threads {threads} group {g}");
    }
}

#[test]
fn head_groups_follow_the_task_count() {
    // ours-m levels: 45 patches x 2 heads; 4 x 16; 1 x 16.
    assert_eq!(head_group(45, 2, 16), 2);
    assert_eq!(head_group(4, 16, 16), 8);
    assert_eq!(head_group(1, 16, 16), 2);
    assert_eq!(head_group(3, 2, 16), 1);
    // 3 D not a whole number of panels: one head per task.
    assert_eq!(head_group(100, 4, 8), 1);
}

#[test]
fn head_grouping_never_changes_a_bit() {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for int8 in [false, true] {
        for norm in [false, true] {
            let (base, _) =
                case_g(Dims { n: 203, c: 64, heads: 4, p: 48 }, 1, Run { int8, group: Some(1), norm, core: Core::F32 });
            for g in [2, 4] {
                let (got, _) = case_g(
                    Dims { n: 203, c: 64, heads: 4, p: 48 },
                    2,
                    Run { int8, group: Some(g), norm, core: Core::F32 },
                );
                assert_eq!(bits(&got), bits(&base), "int8 {int8} norm {norm} group {g}");
            }
        }
    }
    let (c, heads) = (64, 4);
    let aw =
        AttentionWeights { qkv: QkvData::F32(&[]), qkv_bias: None, channels: c, heads, scale: 1.0, core: Core::F32 };
    let mut sbuf = vec![0.0; scratch_len(c, heads, 8, false)];
    let scratch = PerWorker::new(&mut sbuf, 1);
    let iscratch = PerWorker::new(&mut [], 1);
    let mut out = vec![0.0; 8 * c];
    let order: Vec<u32> = (0..8).collect();
    let r = attention_with_group(
        &Serial,
        AttentionInput { x: &[0.0; 8 * 64], n: 8, norm: None, order: &order, patch: 8 },
        &aw,
        &mut out,
        Scratch { f32s: &scratch, i8s: &iscratch },
        Some(3),
    );
    assert!(
        matches!(r, Err(Error::BadConfig { field: "attention.group", .. })),
        "a group that does not divide the heads is refused: {r:?}"
    );
}

#[test]
fn an_order_that_repeats_a_point_or_a_short_bias_is_refused() {
    // With a repeated point two patch tasks would write one output row
    // at once (a data race on the pool); both are refused before any task.
    let (n, c, heads, p) = (4usize, 16usize, 1usize, 2usize);
    let w = vec![0.01f32; 3 * c * c];
    let mut pw = vec![0.0; qkv_packed_len(c, heads)];
    pack_qkv(&w, None, c, heads, &mut pw, None);
    let bias = vec![0.0f32; 3 * c];
    let mut sbuf = vec![0.0; scratch_len(c, heads, p, false) * 2];
    let scratch = PerWorker::new(&mut sbuf, 2);
    let iscratch = PerWorker::new(&mut [], 2);
    let pool = ThreadPool::new(2).unwrap();
    let x = vec![0.5f32; n * c];
    let run = |order: &[u32], b: &[f32]| {
        let aw = AttentionWeights {
            qkv: QkvData::F32(&pw),
            qkv_bias: Some(b),
            channels: c,
            heads,
            scale: 0.25,
            core: Core::F32,
        };
        let mut out = vec![0.0f32; n * c];
        let input = AttentionInput { x: &x, n, norm: None, order, patch: p };
        attention(&pool, input, &aw, &mut out, Scratch { f32s: &scratch, i8s: &iscratch })
    };
    for order in [[0u32, 1, 0, 1], [0, 1, 2, 2], [0, 1, 2, 4]] {
        let r = run(&order, &bias);
        assert!(matches!(r, Err(Error::BadConfig { field: "attention.order", .. })), "{order:?}: {r:?}");
    }
    let r = run(&[3, 1, 2, 0], &bias[..3 * c - 1]);
    assert!(matches!(r, Err(Error::ShapeMismatch { what: "attention.qkv_bias", .. })), "{r:?}");
    assert!(run(&[3, 1, 2, 0], &bias).is_ok());
}

#[test]
fn int8_qkv_approximates_the_reference() {
    for &(n, c, heads, p) in &[(64, 32, 2, 64), (203, 48, 3, 64), (150, 64, 4, 20), (77, 8, 1, 7)] {
        let (got, want) = case_p(n, c, heads, p, 1, true);
        let (mut e2, mut s2) = (0.0f64, 0.0f64);
        for (g, w) in got.iter().zip(&want) {
            e2 += ((g - w) as f64).powi(2);
            s2 += (*w as f64).powi(2);
        }
        let sqnr = 10.0 * (s2 / e2.max(1e-30)).log10();
        assert!(sqnr > 25.0, "n {n} c {c} h {heads} p {p}: SQNR {sqnr:.1} dB");
    }
}
