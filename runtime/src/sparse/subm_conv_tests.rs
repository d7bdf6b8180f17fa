//! Submanifold convolution's tests: the dense reference (both paths), int8
//! weights, the prequantized input's bits, the spec's one-hot example and
//! the refused inputs.
// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]

use super::super::coord_table::CoordTable;
use super::super::kernel_map::{lex_sort, KernelMap, LexNeighbors, TableNeighbors};
use super::super::serialize::Keyed;
use super::*;
use crate::arena::Arena;
use crate::kernels::Serial;
use std::vec::Vec;

fn rnd(seed: &mut u64) -> f32 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    ((*seed >> 40) % 2001) as f32 / 1000.0 - 1.0
}

/// Dense 3-D convolution over a box, read at the active sites only.
/// Dense weight D[co][ci][a][b][c] = W[co, a, b, c, ci] (spconv 2 layout),
/// cross-correlation with padding k/2: out[p] = sum D[.., a, b, c] in[p + (a, b, c) - k/2].
fn dense_reference(coords: &[[u32; 3]], x: &[f32], conv: TestConv<'_>) -> Vec<f32> {
    let TestConv { w2, bias, k, cin, cout } = conv;
    let dims = [12usize, 11, 10];
    let mut grid = vec![0.0f32; dims[0] * dims[1] * dims[2] * cin];
    let at = |p: [i64; 3]| -> Option<usize> {
        if (0..3).all(|a| p[a] >= 0 && (p[a] as usize) < dims[a]) {
            Some(((p[0] as usize * dims[1] + p[1] as usize) * dims[2] + p[2] as usize) * cin)
        } else {
            None
        }
    };
    for (i, c) in coords.iter().enumerate() {
        let g = at([c[0] as i64, c[1] as i64, c[2] as i64]).unwrap();
        grid[g..g + cin].copy_from_slice(&x[i * cin..(i + 1) * cin]);
    }
    let h = (k / 2) as i64;
    let mut out = vec![0.0f32; coords.len() * cout];
    for (i, c) in coords.iter().enumerate() {
        for co in 0..cout {
            let mut s = 0.0f64;
            for a in 0..k {
                for b in 0..k {
                    for l in 0..k {
                        let p = [c[0] as i64 + a as i64 - h, c[1] as i64 + b as i64 - h, c[2] as i64 + l as i64 - h];
                        if let Some(g) = at(p) {
                            for ci in 0..cin {
                                let wv = w2[(((co * k + a) * k + b) * k + l) * cin + ci];
                                s += wv as f64 * grid[g + ci] as f64;
                            }
                        }
                    }
                }
            }
            out[i * cout + co] = (s + bias.map_or(0.0, |b| b[co] as f64)) as f32;
        }
    }
    out
}

/// A test conv: the unpacked weight `w2` (`[cout, k, k, k, cin]` in the
/// layout the call names), bias and shape.
#[derive(Clone, Copy)]
struct TestConv<'a> {
    w2: &'a [f32],
    bias: Option<&'a [f32]>,
    k: usize,
    cin: usize,
    cout: usize,
}

/// `conv` (weight in `layout`) on `coords` / `x` through neighbour source
/// `mode` (0 hash table, 1 lexicographic merge, 2 kernel map from the
/// table, else kernel map from the merge).
fn run_conv(coords: &[[u32; 3]], x: &[f32], conv: TestConv<'_>, layout: ConvLayout, mode: usize) -> Vec<f32> {
    run_conv_p(coords, x, conv, layout, mode, false)
}

/// [`run_conv`] with the weight quantized to int8 (spconv 2 input only) when `int8`.
fn run_conv_p(
    coords: &[[u32; 3]],
    x: &[f32],
    conv: TestConv<'_>,
    layout: ConvLayout,
    mode: usize,
    int8: bool,
) -> Vec<f32> {
    let TestConv { w2, bias, k, cin, cout } = conv;
    let n = coords.len();
    let mut buf = vec![0u8; (CoordTable::plan(n).bytes() + KernelMap::plan(n, k).bytes()) + 64];
    let mut arena = Arena::new(&mut buf);
    let mut table = CoordTable::new(n, &mut arena).unwrap();
    table.build("c", coords).unwrap();
    let mut packed = vec![0.0; packed_len(k, cin, cout)];
    pack(w2, layout, k, cin, cout, &mut packed);
    let width = k * k * k * cin;
    let (mut q, mut scales) = (vec![0i8; width * cout], vec![0.0f32; cout]);
    let mut packed_q = vec![0i8; packed_i8_len(k, cin, cout)];
    if int8 {
        assert_eq!(layout, ConvLayout::Spconv2);
        kernels::quantize_rows(cout, w2, width, width, &mut q, width, &mut scales).unwrap();
        pack_i8(&q, k, cin, cout, &mut packed_q).unwrap();
    }
    let data = if int8 { ConvData::I8 { q: &packed_q, scales: &scales } } else { ConvData::F32(&packed) };
    let w = ConvWeights { packed: data, bias, k, cin, cout };
    let mut f = vec![0.0; scratch_f32(k, cin, cout).max(scratch_f32_int8(k, cin, cout))];
    let mut i = vec![0i8; if int8 { scratch_i8(k, cin) } else { 0 }];
    let mut u = vec![0u32; scratch_u32(k)];
    let (fs, is, us) = (PerWorker::new(&mut f, 1), PerWorker::new(&mut i, 1), PerWorker::new(&mut u, 1));
    let mut out = vec![f32::NAN; n * cout];
    let (mut keys, mut lex) = (vec![0u64; n], vec![0u32; n]);
    let (mut a, mut b) = (vec![Keyed::default(); n], vec![Keyed::default(); n]);
    lex_sort(coords, &mut keys, &mut lex, &mut a, &mut b).unwrap();
    let merge = LexNeighbors::new(coords, &lex, &keys, k).unwrap();
    let hash = TableNeighbors { table: &table, coords, k };
    match mode {
        0 => subm_conv(x, &hash, &w, &mut out, &Serial, Scratch { f32s: &fs, i8s: &is, u32s: &us }).unwrap(),
        1 => subm_conv(x, &merge, &w, &mut out, &Serial, Scratch { f32s: &fs, i8s: &is, u32s: &us }).unwrap(),
        _ => {
            let mut map = KernelMap::new(n, k, &mut arena).unwrap();
            if mode == 2 {
                map.build(coords, &table, &Serial).unwrap();
            } else {
                map.build_from(&merge, &Serial).unwrap();
            }
            subm_conv(x, &map, &w, &mut out, &Serial, Scratch { f32s: &fs, i8s: &is, u32s: &us }).unwrap();
        }
    }
    out
}

fn to_spconv1(w2: &[f32], k: usize, cin: usize, cout: usize) -> Vec<f32> {
    let k3 = k * k * k;
    let mut w1 = vec![0.0; w2.len()];
    for co in 0..cout {
        for o in 0..k3 {
            for ci in 0..cin {
                w1[(o * cin + ci) * cout + co] = w2[(co * k3 + o) * cin + ci];
            }
        }
    }
    w1
}

/// The sites of a `dims` box whose `rnd` draw falls below `below`, in
/// x, y, z order.
fn random_box(seed: &mut u64, dims: [u32; 3], below: f32) -> Vec<[u32; 3]> {
    let mut coords = Vec::new();
    for x in 0..dims[0] {
        for y in 0..dims[1] {
            for z in 0..dims[2] {
                if rnd(seed) < below {
                    coords.push([x, y, z]);
                }
            }
        }
    }
    coords
}

#[test]
fn neighbours_of_other_points_and_bad_kernels_are_errors() {
    // A table of 40 points handed over with the first 10 of them: its
    // neighbours index past `x`; both conv paths (im2col for small cin,
    // per offset for large) refuse instead of reading out of bounds.
    let mut seed = 7u64;
    let coords = random_box(&mut seed, [6, 6, 6], 0.0);
    let n = coords.len();
    assert!(n > 40);
    let mut buf = vec![0u8; CoordTable::plan(n).bytes() + 64];
    let mut arena = Arena::new(&mut buf);
    let mut table = CoordTable::new(n, &mut arena).unwrap();
    table.build("c", &coords).unwrap();
    for (k, cin, cout) in [(3usize, 2usize, 4usize), (3, 64, 8), (2, 2, 4)] {
        let packed = vec![0.0f32; packed_len(k, cin, cout)];
        let w = ConvWeights { packed: ConvData::F32(&packed), bias: None, k, cin, cout };
        let mut f = vec![0.0; scratch_f32(k, cin, cout)];
        let mut u = vec![0u32; scratch_u32(k)];
        let (fs, is, us) = (PerWorker::new(&mut f, 1), PerWorker::new(&mut [], 1), PerWorker::new(&mut u, 1));
        let few = &coords[..10];
        let hash = TableNeighbors { table: &table, coords: few, k };
        let (x, mut out) = (vec![1.0f32; 10 * cin], vec![0.0f32; 10 * cout]);
        let r = subm_conv(&x, &hash, &w, &mut out, &Serial, Scratch { f32s: &fs, i8s: &is, u32s: &us });
        if k == 2 {
            assert!(matches!(r, Err(Error::BadConfig { field: "kernel size", .. })), "{r:?}");
        } else {
            assert!(matches!(r, Err(Error::OutOfRange { what: "subm_conv neighbour", limit: 10, .. })), "{r:?}");
        }
    }
}

#[test]
fn matches_dense_conv_on_active_sites() {
    let mut seed = 0x1234_5678u64;
    // ~35 % of a 12 x 11 x 10 box active.
    let mut coords = random_box(&mut seed, [12, 11, 10], -0.3);
    // Shuffle so input order is not spatial.
    for i in (1..coords.len()).rev() {
        let j = ((rnd(&mut seed) + 1.0) * 0.5 * i as f32) as usize % (i + 1);
        coords.swap(i, j);
    }
    for &(k, cin, cout, with_bias) in &[
        (3usize, 3usize, 5usize, true),
        (3, 24, 17, true),
        (3, 20, 70, true),
        (5, 2, 16, false),
        (5, 7, 9, true),
        (1, 20, 33, true),
    ] {
        let x: Vec<f32> = (0..coords.len() * cin).map(|_| rnd(&mut seed)).collect();
        let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
        let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
        let bias = with_bias.then_some(&b[..]);
        let want = dense_reference(&coords, &x, TestConv { w2: &w2, bias, k, cin, cout });
        let w1 = to_spconv1(&w2, k, cin, cout);
        let mut bits: Option<Vec<u32>> = None;
        for mode in 0..4 {
            for (w, layout) in [(&w2, ConvLayout::Spconv2), (&w1, ConvLayout::Spconv1)] {
                let got = run_conv(&coords, &x, TestConv { w2: w, bias, k, cin, cout }, layout, mode);
                let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs() / w.abs().max(1.0)).fold(0.0, f32::max);
                assert!(err < 2e-5, "k {k} cin {cin} cout {cout} mode {mode} {layout:?}: err {err}");
                // Visiting order and neighbour source never change the bits.
                let b: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
                assert_eq!(bits.get_or_insert_with(|| b.clone()), &b);
            }
        }
    }
}

#[test]
fn int8_weights_approximate_the_dense_conv() {
    let mut seed = 0x0bad_5eedu64;
    let coords = random_box(&mut seed, [12, 11, 10], -0.4);
    // Shapes the f32 path runs as im2col (27 x 3 <= 512, 125 x 7) and per offset.
    for &(k, cin, cout) in &[(3usize, 3usize, 5usize), (3, 24, 17), (3, 20, 70), (5, 7, 9)] {
        let x: Vec<f32> = (0..coords.len() * cin).map(|_| rnd(&mut seed)).collect();
        let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
        let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
        let want = dense_reference(&coords, &x, TestConv { w2: &w2, bias: Some(&b), k, cin, cout });
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let mut bits: Option<Vec<u32>> = None;
        for mode in 0..4 {
            let got = run_conv_p(
                &coords,
                &x,
                TestConv { w2: &w2, bias: Some(&b), k, cin, cout },
                ConvLayout::Spconv2,
                mode,
                true,
            );
            let (mut err, mut e2, mut s2) = (0.0f32, 0.0f64, 0.0f64);
            for (g, w) in got.iter().zip(&want) {
                err = err.max((g - w).abs());
                e2 += ((g - w) as f64).powi(2);
                s2 += (*w as f64).powi(2);
            }
            let sqnr = 10.0 * (s2 / e2.max(1e-30)).log10();
            assert!(err < 0.03 * scale && sqnr > 30.0, "k {k} cin {cin} cout {cout} mode {mode}: {err} {sqnr} dB");
            let b: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert_eq!(bits.get_or_insert_with(|| b.clone()), &b, "int8 bits depend on the neighbour source");
        }
    }
}

#[test]
fn prequantized_input_gives_the_same_bits() {
    let mut seed = 0x5eed_0fc0_u64;
    let coords = random_box(&mut seed, [14, 12, 10], -0.3);
    let n = coords.len();
    // Several row blocks, a partial last one, two workers.
    assert!(n > 2 * ROWS && !n.is_multiple_of(ROWS), "{n} points");
    for &(k, cin, cout) in &[(3usize, 24usize, 17usize), (3, 32, 32), (5, 7, 9), (3, 1, 4), (3, 0, 5)] {
        let mut x: Vec<f32> = (0..n * cin).map(|_| rnd(&mut seed)).collect();
        // An all-zero row and a NaN row quantize like every other path.
        if cin > 0 {
            x[..cin].fill(0.0);
            x[cin] = f32::NAN;
        }
        let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
        let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let want =
            run_conv_p(&coords, &x, TestConv { w2: &w2, bias: Some(&b), k, cin, cout }, ConvLayout::Spconv2, 2, true);
        let got = run_conv_pre(&coords, &x, TestConv { w2: &w2, bias: Some(&b), k, cin, cout }, n).unwrap();
        assert_eq!(bits(&got), bits(&want), "k {k} cin {cin} cout {cout}");
    }
    // Short quantization buffers are typed errors.
    let (k, cin, cout) = (3, 8, 8);
    let x = vec![0.5f32; n * cin];
    let w2 = vec![0.25f32; cout * 27 * cin];
    let r = run_conv_pre(&coords, &x, TestConv { w2: &w2, bias: None, k, cin, cout }, n - 1);
    assert!(matches!(r, Err(Error::ShapeMismatch { what: "subm_conv.x_scales", .. })), "{r:?}");
}

/// The int8 conv through [`subm_conv_prequantized`] with `scales_len`
/// input scales (kernel map from the hash table).
fn run_conv_pre(coords: &[[u32; 3]], x: &[f32], conv: TestConv<'_>, scales_len: usize) -> Result<Vec<f32>> {
    let TestConv { w2, bias, k, cin, cout } = conv;
    let n = coords.len();
    let mut buf = vec![0u8; (CoordTable::plan(n).bytes() + KernelMap::plan(n, k).bytes()) + 64];
    let mut arena = Arena::new(&mut buf);
    let mut table = CoordTable::new(n, &mut arena).unwrap();
    table.build("c", coords).unwrap();
    let width = k * k * k * cin;
    let (mut q, mut scales) = (vec![0i8; width * cout], vec![0.0f32; cout]);
    let mut packed_q = vec![0i8; packed_i8_len(k, cin, cout)];
    kernels::quantize_rows(cout, w2, width, width, &mut q, width, &mut scales).unwrap();
    pack_i8(&q, k, cin, cout, &mut packed_q).unwrap();
    let w = ConvWeights { packed: ConvData::I8 { q: &packed_q, scales: &scales }, bias, k, cin, cout };
    const WORKERS: usize = 2;
    let mut f = vec![0.0; scratch_f32_int8(k, cin, cout) * WORKERS];
    let mut i = vec![0i8; scratch_i8(k, cin) * WORKERS];
    let mut u = vec![0u32; scratch_u32(k) * WORKERS];
    let fs = PerWorker::new(&mut f, WORKERS);
    let (is, us) = (PerWorker::new(&mut i, WORKERS), PerWorker::new(&mut u, WORKERS));
    let mut map = KernelMap::new(n, k, &mut arena).unwrap();
    map.build(coords, &table, &Serial).unwrap();
    let (mut xq, mut xs) = (vec![0i8; n * cin], vec![0.0f32; scales_len]);
    let mut out = vec![f32::NAN; n * cout];
    let pool = crate::kernels::ThreadPool::new(WORKERS).unwrap();
    let pre = Prequantized { q: &mut xq, scales: &mut xs };
    let scratch = Scratch { f32s: &fs, i8s: &is, u32s: &us };
    subm_conv_prequantized(x, pre, &map, &w, &mut out, &pool, scratch)?;
    Ok(out)
}

#[test]
fn one_hot_example_of_the_spec() {
    // One-hot input at (11, 20, 30), single weight at [0, 2, 1, 1, 0] (k = 3):
    // output only at (10, 20, 30).
    let coords = [[11u32, 20, 30], [10, 20, 30], [12, 20, 30], [11, 21, 30]];
    let x = [1.0f32, 0.0, 0.0, 0.0];
    let mut w2 = vec![0.0f32; 27];
    w2[(2 * 3 + 1) * 3 + 1] = 1.0;
    let got = run_conv(&coords, &x, TestConv { w2: &w2, bias: None, k: 3, cin: 1, cout: 1 }, ConvLayout::Spconv2, 3);
    assert_eq!(got, vec![0.0, 1.0, 0.0, 0.0]);
}
