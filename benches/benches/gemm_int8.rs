//! f32 GEMM against the int8 GEMM (activation quantization included) on the
//! PTv3 linear-layer shapes: M = 1024 rows, (K, N) in {(64, 64), (64, 256),
//! (256, 64), (256, 256), (256, 1024), (1024, 256)}, one thread, bias on.
//! Throughput is 2 M N K "elements" per iteration, so criterion's Gelem/s
//! reads as GFLOP/s-equivalent.
//!
//! `cargo bench -p semradiff-benches --bench gemm_int8` (filter e.g.
//! `gemm_int8/256x1024`). The int8 rows run every available int8 path (the
//! best one plus AVX2 on an AVX-512 VNNI machine, plain NEON next to dotprod);
//! on AVX-512 machines the f32 GEMM also runs on its AVX2 tiles, the
//! baseline of the int8 AVX2 path.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use semradiff_benches::uniform as data;
use semradiff_runtime::kernels::{
    gemm, gemm_i8_on, gemm_i8_scratch_len, gemm_on, gemm_scratch_len, isa, isa_i8, pack_nk, packed_i8_len, packed_len,
    quantize_rows, quantize_weights, Epilogue, EpilogueI8, Isa, IsaI8, KernelSet, Kernels, PackedI8, PackedMatrix,
    RowsF32,
};

const M: usize = 1024;
const SHAPES: [(usize, usize); 6] = [(64, 64), (64, 256), (256, 64), (256, 256), (256, 1024), (1024, 256)];

fn bench_gemm_int8(c: &mut Criterion) {
    let mut group = c.benchmark_group("gemm_int8");
    group.sample_size(20);
    println!("f32 isa {:?}, int8 isa {:?}", isa(), isa_i8());
    // One table per int8 path this machine runs, best first; the portable
    // one only where it is the best.
    let mut int8_paths: Vec<(IsaI8, &'static Kernels)> = Vec::new();
    for set in KernelSet::ALL.into_iter().rev().filter(|s| s.runs_here()) {
        let path = set.isa_i8();
        if !int8_paths.iter().any(|&(p, _)| p == path) && (path != IsaI8::Generic || isa_i8() == IsaI8::Generic) {
            int8_paths.push((path, set.table()));
        }
    }
    for (k, n) in SHAPES {
        let a = data(M * k, 1 + k as u64);
        let w = data(n * k, 2 + n as u64);
        let bias = data(n, 3);
        let mut c_f32 = vec![0.0f32; M * n];
        let mut c_i8 = vec![0.0f32; M * n];
        group.throughput(Throughput::Elements((2 * M * n * k) as u64));

        let mut packed = vec![0.0f32; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed);
        let pm = PackedMatrix { data: &packed, n, k };
        let mut scratch = vec![0.0f32; gemm_scratch_len(k)];
        let epi = Epilogue { bias: Some(&bias), ..Epilogue::default() };
        group.bench_function(format!("{k}x{n}/f32"), |b| {
            b.iter(|| gemm(RowsF32 { m: M, a: &a, lda: k }, &pm, &mut c_f32, n, epi, &mut scratch).expect("f32 gemm"))
        });
        if isa() == Isa::Avx512 {
            // The f32 baseline of the int8 AVX2 path (machines without AVX-512).
            let mut c2 = vec![0.0f32; M * n];
            group.bench_function(format!("{k}x{n}/f32_Avx2"), |b| {
                b.iter(|| {
                    gemm_on(
                        KernelSet::Avx2.table(),
                        RowsF32 { m: M, a: &a, lda: k },
                        &pm,
                        &mut c2,
                        n,
                        epi,
                        &mut scratch,
                    )
                    .expect("f32 gemm")
                })
            });
        }

        let mut packed_i8 = vec![0i8; packed_i8_len(n, k)];
        let mut scales = vec![0.0f32; n];
        quantize_weights(&w, n, k, k, &mut packed_i8, &mut scales).expect("quantize weights");
        let wq = PackedI8 { data: &packed_i8, scales: &scales, n, k };
        let mut scratch_i8 = vec![0i8; gemm_i8_scratch_len(k)];
        let epi8 = EpilogueI8 { bias: Some(&bias), accumulate: false };
        for &(path, table) in &int8_paths {
            group.bench_function(format!("{k}x{n}/int8_{path:?}"), |b| {
                b.iter(|| {
                    gemm_i8_on(table, RowsF32 { m: M, a: &a, lda: k }, &wq, &mut c_i8, n, epi8, &mut scratch_i8)
                        .expect("int8 gemm")
                })
            });
        }
        // Sanity: the int8 result tracks the f32 one (relative to the row scale).
        let err = c_f32.iter().zip(&c_i8).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        let mag = c_f32.iter().map(|x| x.abs()).fold(0.0f32, f32::max);
        println!("{k}x{n}: max |C_int8 - C_f32| = {err:.3e} (max |C| = {mag:.3e})");
    }
    group.finish();

    // The activation quantization alone (part of every int8 row above).
    let mut group = c.benchmark_group("quantize_rows");
    group.sample_size(20);
    for k in [64usize, 256, 1024] {
        let a = data(M * k, 5 + k as u64);
        let mut q = vec![0i8; M * k];
        let mut s = vec![0.0f32; M];
        group.throughput(Throughput::Elements((M * k) as u64));
        group.bench_function(format!("{M}x{k}"), |b| {
            b.iter(|| quantize_rows(M, &a, k, k, &mut q, k, &mut s).expect("quantize"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_gemm_int8);
criterion_main!(benches);
