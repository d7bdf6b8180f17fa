//! Serialized patch attention (`nn::attention`, pre-norm, patch 1024, head
//! width 16) on the `ours-m` level shapes at N = 45 000, f32 and int8 qkv
//! weights, 1 and 2 threads. The f32 and int8 cases run twice in the same
//! process: the runtime's head grouping ([`head_group`]) and the
//! one-head-per-task baseline (`group1`), which gathers, LayerNorms and
//! (int8) quantizes the patch rows once per head. `int8-attn` is int8 qkv
//! with the int8 attention core (`Core::Int8`, `Precision::Int8Attention`);
//! its baseline is the `int8` case (f32 core) of the same run. Throughput counts the qkv GEMM (`6 n C^2`) and
//! the score products (`q k^T` and `P V`: `4 n min(n, P) C`), so criterion's
//! Gelem/s reads as GFLOP/s.
//!
//! Before the criterion cases, `attention/summary` prints the CPU (model
//! and SIMD flags), the machine's f32 GEMM peak (tools' `profile::peak`,
//! the denominator of `semradiff profile`, measured in this process on the
//! same executor) and, per level and thread count of the f32 case, the best
//! of [`SUMMARY_ROUNDS`] calls interleaved with the peak runs: the whole
//! call's GFLOP/s and the attention core's (`q k^T` and `P V`: `2 len D`
//! FLOPs each per query, head and real patch span, over the call's time, so
//! a lower bound of the core alone) as fractions of that peak.
//!
//! `cargo bench -p semradiff-benches --bench attention` (filter e.g.
//! `attention/enc3`).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use semradiff_benches::{machine, uniform as data};
use semradiff_runtime::kernels::{quantize_rows, Executor, PerWorker, Serial, ThreadPool};
use semradiff_runtime::nn::attention::patch_span;
use semradiff_runtime::nn::attention::{
    attention_with_group, head_group, pack_qkv, pack_qkv_i8, patch_count, qkv_packed_i8_len, qkv_packed_len,
    scratch_i8_len, scratch_len, AttentionInput, AttentionWeights, Core, QkvData,
};
use semradiff_runtime::nn::linear::Scratch;
use semradiff_tools::profile::peak::{PeakKind, PeakProblem};
use std::time::Instant;

/// (name, points, channels, heads) of ours-m's attention levels at N = 45 000.
const LEVELS: [(&str, usize, usize, usize); 3] =
    [("enc0", 45_000, 32, 2), ("enc3", 3_800, 256, 16), ("dec0", 45_000, 64, 4)];
const PATCH: usize = 1024;
/// Timed calls (and peak runs between them) per summary line.
const SUMMARY_ROUNDS: usize = 5;

/// FLOPs of the attention core (`q k^T` and `P V`, 2 per multiply-add) of
/// `n` points, `c` channels, patch `p`: per real patch span, every query
/// that writes its output times the span's keys times `2 + 2` per channel.
fn core_flops(n: usize, c: usize, p: usize) -> u64 {
    let spans = (0..patch_count(n, p)).map(|t| patch_span(n, p, t));
    spans.map(|(_, len, lo, hi)| 4 * ((hi - lo) * len * c) as u64).sum()
}

fn bench_attention(c: &mut Criterion) {
    let mut group = c.benchmark_group("attention");
    group.sample_size(10);
    let pool = ThreadPool::new(2).expect("thread pool");
    let peak = PeakProblem::new();
    let execs = [(1usize, &Serial as &dyn Executor), (2, &pool as &dyn Executor)];
    println!("attention/summary: machine {}", machine());
    for (name, n, ch, heads) in LEVELS {
        let x = data(n * ch, 1);
        let w: Vec<f32> = data(3 * ch * ch, 2).iter().map(|v| v * 0.2).collect();
        let b = data(3 * ch, 3);
        let (gamma, beta) = (vec![1.0f32; ch], vec![0.0f32; ch]);
        // A fixed scrambled order (a serialization curve stands in for it).
        let order: Vec<u32> = (0..n).map(|i| ((i * 7919 + 13) % n) as u32).collect();
        let mut pw = vec![0.0; qkv_packed_len(ch, heads)];
        let mut pb = vec![0.0; 3 * ch];
        pack_qkv(&w, Some(&b), ch, heads, &mut pw, Some(&mut pb));
        let (mut q, mut qs) = (vec![0i8; 3 * ch * ch], vec![0.0f32; 3 * ch]);
        quantize_rows(3 * ch, &w, ch, ch, &mut q, ch, &mut qs).expect("quantize");
        let (mut pq, mut pqs) = (vec![0i8; qkv_packed_i8_len(ch, heads)], vec![0.0f32; 3 * ch]);
        let mut tmp = vec![0i8; 3 * ch * ch / heads];
        pack_qkv_i8(&q, &qs, ch, heads, &mut pq, &mut pqs, &mut tmp).expect("pack");
        let scale = 0.25;
        let mut sbuf = vec![0.0; scratch_len(ch, heads, PATCH.min(n), true) * 2];
        let scratch = PerWorker::new(&mut sbuf, 2);
        let mut ibuf = vec![0i8; scratch_i8_len(ch, heads, PATCH.min(n), true) * 2];
        let iscratch = PerWorker::new(&mut ibuf, 2);
        let mut out = vec![0.0f32; n * ch];
        let flops = 6 * (n * ch * ch) as u64 + core_flops(n, ch, PATCH);
        group.throughput(Throughput::Elements(flops));
        let g = head_group(patch_count(n, PATCH), heads, ch / heads);
        println!("attention {name}: n {n}, C {ch}, heads {heads}, heads per task {g}");
        let f32w = AttentionWeights {
            qkv: QkvData::F32(&pw),
            qkv_bias: Some(&pb),
            channels: ch,
            heads,
            scale,
            core: Core::F32,
        };
        let core = core_flops(n, ch, PATCH) as f64;
        for (threads, exec) in execs {
            let (mut best, mut best_peak) = (f64::INFINITY, 0.0f64);
            for _ in 0..SUMMARY_ROUNDS {
                best_peak = best_peak.max(peak.peak_gflops(PeakKind::F32, exec, 1).expect("gemm peak"));
                let t = Instant::now();
                let input =
                    AttentionInput { x: &x, n, norm: Some((&gamma[..], &beta[..])), order: &order, patch: PATCH };
                attention_with_group(exec, input, &f32w, &mut out, Scratch { f32s: &scratch, i8s: &iscratch }, None)
                    .expect("attention");
                best = best.min(t.elapsed().as_secs_f64());
            }
            let (all, core_rate) = (flops as f64 / best / 1e9, core / best / 1e9);
            println!(
                "attention/summary {name} f32 {threads}thread: {:.1} ms; call {all:.1} GFLOP/s ({:.0} % of peak), core {:.2} GFLOP -> {core_rate:.1} GFLOP/s ({:.0} % of peak); f32 GEMM peak {best_peak:.1} GFLOP/s",
                best * 1e3,
                100.0 * all / best_peak,
                core / 1e9,
                100.0 * core_rate / best_peak
            );
        }
        let int8 = QkvData::I8 { q: &pq, scales: &pqs };
        for (prec, data, core) in
            [("f32", QkvData::F32(&pw), Core::F32), ("int8", int8, Core::F32), ("int8-attn", int8, Core::Int8)]
        {
            let aw = AttentionWeights { qkv: data, qkv_bias: Some(&pb), channels: ch, heads, scale, core };
            let groupings: &[(&str, Option<usize>)] =
                if core == Core::F32 { &[("grouped", None), ("group1", Some(1))] } else { &[("grouped", None)] };
            for (threads, exec) in execs {
                for &(label, grouping) in groupings {
                    group.bench_function(format!("{name}/{prec}/{threads}thread/{label}"), |bch| {
                        bch.iter(|| {
                            let norm = Some((&gamma[..], &beta[..]));
                            let input = AttentionInput { x: &x, n, norm, order: &order, patch: PATCH };
                            let s = Scratch { f32s: &scratch, i8s: &iscratch };
                            attention_with_group(exec, input, &aw, &mut out, s, grouping).expect("attention")
                        })
                    });
                }
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench_attention);
criterion_main!(benches);
