//! PTv3 backbone forward (`ours-m`, f32, int8 and f16) on radar-like voxel sets in
//! the 150 x 150 x 100 RCC grid, N = 20 000 and 45 000, 1 and 2 threads; plus
//! the GEMM peak (`gemm/`: the problem `semradiff profile` measures). Before each case it prints the arena bytes (with the
//! weight bytes), the points per level and a per-op breakdown with effective
//! GFLOP/s (dense FLOPs as PyTorch's counter sees them; sparse convs counted
//! from their real pairs; int8 cases count the same operations), the best
//! of 4 passes per precision and thread count, all interleaved, and each
//! precision's 2-thread scaling from those passes.
//!
//! Cases: `backbone/ours-m/{1,2}thread/N` (f32, as before),
//! `backbone/ours-m_N_int8_{1,2}thread` (`Precision::Int8`, the same weights
//! quantized at load) and `backbone/ours-m_N_f16_{1,2}thread`
//! (`Precision::F16`, the weights rounded to packed halves at load) and
//! `backbone/ours-m_N_int8-attn_{1,2}thread` (`Precision::Int8Attention`:
//! int8 plus the int8 attention core, opt-in), in the same run; `gemm/` times the GEMM peak problem (f32, f16 panels, int8).
//!
//! `cargo bench -p semradiff-benches --bench backbone` (filters: `backbone/`, `gemm/`, `int8`, `f16`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use semradiff_benches::{radar_scene, Rng, RCC_GRID as GRID};
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::timing::ALL_OPS;
use semradiff_runtime::ptv3::weights::{visit_expected, Dims, WeightSource};
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Op, OpTimes, Precision, Ptv3Config, Stage};
use semradiff_runtime::{Arena, Error};
use semradiff_tools::profile::flops::backbone_flops;
use semradiff_tools::profile::peak::{PeakKind, PeakProblem, PEAK_K, PEAK_M, PEAK_N};
use std::collections::BTreeMap;
use std::sync::OnceLock;
use std::time::Instant;

/// Random but well-scaled weights for any configuration (speed only).
struct RandomWeights(BTreeMap<String, Vec<usize>>);

impl RandomWeights {
    fn new(cfg: &Ptv3Config) -> Self {
        let mut m = BTreeMap::new();
        let _ = visit_expected(cfg, &mut |n, d| {
            m.insert(n.to_string(), d.as_slice().to_vec());
        });
        RandomWeights(m)
    }
}

impl WeightSource for RandomWeights {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.0.get(name).map(|s| Dims::new(s))
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        let shape = self.0.get(name).ok_or(Error::WeightRead { reason: "absent" })?;
        let fan_in = (out.len() / shape[0].max(1)).max(1) as f32;
        let mut r =
            Rng(name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3)) | 1);
        for v in out.iter_mut() {
            let u = r.f() as f32 * 2.0 - 1.0;
            *v = if name.ends_with("running_var") {
                0.5 + u.abs()
            } else if shape.len() == 1 && name.ends_with("weight") {
                1.0 + 0.1 * u
            } else if shape.len() == 1 {
                0.1 * u
            } else {
                u / fan_in.sqrt()
            };
        }
        Ok(())
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        for n in self.0.keys() {
            f(n);
        }
    }
}

fn now_ns() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

fn op_name(o: Op) -> &'static str {
    match o {
        Op::Structure => "structure (codes, sorts, tables, maps)",
        Op::Embedding => "embedding (k5 conv, BN, GELU)",
        Op::Conv => "cpe conv (k3)",
        Op::CpeLinear => "cpe linear + LN",
        Op::Attention => "attention (LN, qkv, softmax, proj)",
        Op::Mlp => "MLP (LN, fc1, GELU, fc2)",
        Op::Pooling => "pooling",
        Op::Unpooling => "unpooling",
    }
}

fn print_times(label: &str, t: &OpTimes, fl: &[f64; 8]) {
    let total_flops: f64 = fl.iter().sum();
    println!(
        "  {label}: {:.1} ms, {:.1} GFLOP -> {:.1} GFLOP/s effective",
        t.total() as f64 / 1e6,
        total_flops / 1e9,
        total_flops / t.total() as f64
    );
    for op in ALL_OPS {
        let ns = t.get(op) as f64;
        let g = fl[op as usize];
        let rate = if g > 0.0 { format!("{:6.1} GFLOP/s", g / ns) } else { String::new() };
        println!("    {:40} {:8.1} ms  {:5.1} %  {rate}", op_name(op), ns / 1e6, 100.0 * ns / t.total() as f64);
    }
}

fn bench_backbone(c: &mut Criterion) {
    if !semradiff_benches::wanted("backbone") {
        return; // another group's filter: skip the costly set-up
    }
    let cfg = Ptv3Config::ours_m();
    let weights = RandomWeights::new(&cfg);
    let pool = ThreadPool::new(2).expect("thread pool");
    let mut group = c.benchmark_group("backbone");
    group.sample_size(10);
    let mib = |b: usize| b as f64 / (1 << 20) as f64;
    for n in [20_000usize, 45_000] {
        let (coords, feat) = radar_scene(n, 2002);
        // The precisions side by side, the same weights (int8: quantized at
        // load; f16: rounded to halves at load).
        let lim = |precision| Limits { max_points: n, grid: Some(GRID), threads: 2, precision };
        let precisions = [Precision::F32, Precision::Int8, Precision::F16, Precision::Int8Attention];
        let plans = precisions.map(|p| Backbone::plan(&cfg, &lim(p)).expect("plan"));
        let parts = precisions.map(|p| Backbone::plan_breakdown(&cfg, &lim(p)).expect("plan"));
        let mut bufs = plans.map(|p| vec![0u8; p.bytes_unaligned()]);
        let opts = LoadOptions::default();
        let mut bbs: Vec<Backbone<'_>> = Vec::new();
        for (buf, p) in bufs.iter_mut().zip(precisions) {
            let mut arena = Arena::new(buf);
            bbs.push(Backbone::new(&cfg, &lim(p), &weights, opts, &mut arena).expect("backbone"));
        }
        let mut out = vec![0.0f32; n * cfg.out_channels()];
        let mut levels: Vec<Vec<[u32; 3]>> = vec![Vec::new(); cfg.stages()];
        bbs[0]
            .forward_with_taps(&coords, &feat, &mut out, &Serial, &mut |t| {
                if let Stage::Encoder(s) = t.stage {
                    levels[s] = t.grid_coord.to_vec();
                }
            })
            .expect("forward");
        let fl = backbone_flops(&cfg, &levels);
        println!("\nours-m N = {n}: points per level {:?}", levels.iter().map(|l| l.len()).collect::<Vec<_>>());
        for (name, (plan, p)) in precisions.map(|p| p.name()).iter().zip(plans.iter().zip(&parts)) {
            println!(
                "  {name:9}: arena {} bytes ({:.1} MiB: weights {:.1} ({} bytes), structure {:.1}, features {:.1}, scratch {:.1} for 2 workers)",
                plan.bytes(),
                mib(plan.bytes()),
                mib(p.weights),
                p.weights,
                mib(p.structure),
                mib(p.features),
                mib(p.scratch)
            );
        }
        // Interleaved passes: every round runs each precision on 1 and then
        // on 2 threads (this VM's speed drifts by tens of percent within
        // minutes, so precisions or thread counts measured minutes apart do
        // not compare); best of 4 per precision and thread count.
        let execs = [(1usize, &Serial as &dyn Executor), (2, &pool as &dyn Executor)];
        let mut best: [[Option<OpTimes>; 4]; 2] = [[None; 4]; 2];
        for _ in 0..4 {
            for (per_threads, (_, exec)) in best.iter_mut().zip(execs) {
                for (b, bb) in per_threads.iter_mut().zip(bbs.iter_mut()) {
                    let t = bb.forward_timed(&coords, &feat, &mut out, exec, now_ns).expect("forward");
                    if b.is_none_or(|b| t.total() < b.total()) {
                        *b = Some(t);
                    }
                }
            }
        }
        let total = |t: &Option<OpTimes>| t.unwrap_or_default().total() as f64;
        for (i, name) in precisions.map(|p| p.name()).iter().enumerate() {
            println!(
                "  {name} 2-thread scaling: {:.2}x (best of 4 passes interleaved with 1 thread: {:.1} ms -> {:.1} ms)",
                total(&best[0][i]) / total(&best[1][i]).max(1.0),
                total(&best[0][i]) / 1e6,
                total(&best[1][i]) / 1e6
            );
        }
        for ((threads, exec), per_threads) in execs.into_iter().zip(best) {
            let [tf, tq, th, ta] = per_threads.map(|b| b.unwrap_or_default());
            print_times(&format!("f32, {threads} thread(s)"), &tf, &fl);
            print_times(&format!("int8, {threads} thread(s)"), &tq, &fl);
            print_times(&format!("f16, {threads} thread(s)"), &th, &fl);
            print_times(&format!("int8-attn, {threads} thread(s)"), &ta, &fl);
            for (name, t) in [("int8", &tq), ("f16", &th), ("int8-attn", &ta)] {
                println!(
                    "  {name} speed-up, {threads} thread(s): {:.2}x (best of 4 interleaved passes: {:.1} ms -> {:.1} ms)",
                    tf.total() as f64 / t.total().max(1) as f64,
                    tf.total() as f64 / 1e6,
                    t.total() as f64 / 1e6
                );
            }
            for (bb, p) in bbs.iter_mut().zip(precisions) {
                let id = match p {
                    Precision::F32 => BenchmarkId::new(format!("ours-m/{threads}thread"), n),
                    _ => BenchmarkId::from_parameter(format!("ours-m_{n}_{}_{threads}thread", p.name())),
                };
                group.bench_with_input(id, &n, |b, _| {
                    b.iter(|| bb.forward(&coords, &feat, &mut out, exec).expect("forward"))
                });
            }
        }
    }
    group.finish();
}

/// The GEMM peak problem of `semradiff profile` (tools' `profile::peak`:
/// 4096 x 1024 x 256 on the dispatched kernels, 16 row blocks over the
/// workers): f32, f16 weight panels and int8 (activation quantization
/// included), 1 and 2 threads. The denominator of the fractions of peak.
fn bench_gemm(c: &mut Criterion) {
    let problem = PeakProblem::new();
    let pool = ThreadPool::new(2).expect("thread pool");
    let mut group = c.benchmark_group("gemm");
    group.throughput(Throughput::Elements(problem.flops() as u64));
    for (threads, exec) in [(1usize, &Serial as &dyn Executor), (2, &pool as &dyn Executor)] {
        for (name, kind) in [("f32", PeakKind::F32), ("f16w", PeakKind::F16Weights), ("int8", PeakKind::Int8)] {
            group.bench_function(format!("{PEAK_M}x{PEAK_N}x{PEAK_K}/{name}/{threads}thread"), |b| {
                b.iter(|| problem.run(kind, exec).expect("gemm peak problem"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_gemm, bench_backbone);
criterion_main!(benches);
