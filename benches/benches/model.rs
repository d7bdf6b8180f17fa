//! The whole `ours-m` model (Stage I + one-step Stage II, `Model::infer`) on
//! a radar-like Stage I input of M = 45 000 voxels in the 150 x 150 x 100
//! grid, 2 threads, from the same generated weights in four forms:
//! - `f32`: the f32 weights (`semradiff init-model`),
//! - `f16`: the blob `semradiff export --dtype f16` writes, run in
//!   `Precision::F16` (matrices kept as packed IEEE half in the arena,
//!   widened inside the f32 GEMM tiles),
//! - `int8`: the blob `semradiff export --dtype int8` writes, run in
//!   `Precision::Int8`,
//! - `int8-attn`: the same int8 blob in `Precision::Int8Attention` (the
//!   opt-in int8 attention core, `semradiff run --int8-attention`).
//!
//! Before the criterion cases it prints each model's arena and weight bytes,
//! blob size, the kept voxels L and output points N, and the best of three
//! interleaved inferences per model split by stage.
//!
//! `cargo bench -p semradiff-benches --bench model` (filter e.g. `model/int8`).

use criterion::{criterion_group, criterion_main, Criterion};
use semradiff_benches::radar_scene;
use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::{InferOptions, InferStats, Model, ModelConfig, ModelLimits};
use semradiff_runtime::Arena;
use semradiff_tools::model_io::export::{export, ExportDtype, ExportOptions};
use semradiff_tools::model_io::file::safetensors_bytes;
use semradiff_tools::model_io::generated::GeneratedWeights;
use semradiff_tools::model_io::ModelFile;
use semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource;
use std::sync::OnceLock;
use std::time::Instant;

const M: usize = 45_000;
const THREADS: usize = 2;

fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

fn mib(b: usize) -> f64 {
    b as f64 / (1 << 20) as f64
}

fn bench_model(c: &mut Criterion) {
    if !semradiff_benches::wanted("model") {
        return; // another group's filter: skip the costly set-up
    }
    let cfg = ModelConfig::preset("ours-m").expect("preset");
    let gen = GeneratedWeights::for_model(&cfg, 7).expect("weights");
    let tensors: Vec<(String, Vec<usize>, Vec<f32>)> =
        gen.shapes().map(|(n, s)| (n.to_string(), s.to_vec(), gen.values(n).expect("tensor"))).collect();
    let st = SafetensorsSource::from_bytes(safetensors_bytes(&cfg, "ours-m", &[], &tensors).expect("safetensors"))
        .expect("safetensors");
    drop(tensors);
    let blob = |dtype| {
        let opts = ExportOptions {
            dtype,
            fold_batch_norm: true,
            stage1_prefix: "stage1.".into(),
            stage2_prefix: "stage2.".into(),
            teacher_prefix: "teacher.".into(),
            preset: "ours-m".into(),
        };
        let bytes = export(&st, &cfg, &opts).expect("export").blob;
        let len = bytes.len();
        (ModelFile::from_bytes(bytes).expect("blob"), len)
    };
    let (f16, f16_len) = blob(ExportDtype::F16);
    let (int8, int8_len) = blob(ExportDtype::Int8);
    let (coords, feat) = radar_scene(M, 2002);
    let intensity: Vec<f32> = feat.iter().step_by(2).copied().collect();
    let rpc: Vec<f32> = feat.iter().skip(1).step_by(2).copied().collect();
    let pool = ThreadPool::new(THREADS).expect("pool");
    let cases: [(&str, &dyn WeightSource, Precision, usize); 4] = [
        ("f32", &gen, Precision::F32, 0),
        ("f16", &f16, f16.precision(), f16_len),
        ("int8", &int8, Precision::Int8, int8_len),
        ("int8-attn", &int8, Precision::Int8Attention, int8_len),
    ];
    // All four models side by side (the load of a shared machine hits them alike).
    let mut bufs: Vec<Vec<u8>> = Vec::new();
    let mut plans = Vec::new();
    for (_, _, precision, _) in cases {
        let limits = ModelLimits { max_voxels: M, threads: THREADS, max_edm_steps: 1, precision };
        plans.push((limits, Model::plan_breakdown(&cfg, &limits).expect("plan")));
        bufs.push(vec![0u8; Model::plan(&cfg, &limits).expect("plan").bytes_unaligned()]);
    }
    let mut models: Vec<Model<'_>> = Vec::new();
    for (buf, ((_, src, _, _), (limits, _))) in bufs.iter_mut().zip(cases.iter().zip(&plans)) {
        let mut arena = Arena::new(buf);
        models.push(Model::new(&cfg, limits, *src, &mut arena).expect("model"));
    }
    let opts = InferOptions { seed: 1, sampler: None, clock: Some(now_ns), edm_on_student: false };
    // Best of 3 interleaved inferences per model, split by stage.
    let mut best: Vec<Option<InferStats>> = vec![None; cases.len()];
    for _ in 0..3 {
        for (b, model) in best.iter_mut().zip(models.iter_mut()) {
            let s = model.infer(&coords, &intensity, &rpc, &opts, &pool).expect("infer");
            let total = |s: &InferStats| s.stage1_ticks + s.stage2_ticks + s.output_ticks;
            if b.as_ref().is_none_or(|b| total(&s) < total(b)) {
                *b = Some(s);
            }
        }
    }
    let f32_total = best[0].map_or(0, |s| s.stage1_ticks + s.stage2_ticks + s.output_ticks);
    for ((name, _, _, blob_len), ((_, plan), s)) in cases.iter().zip(plans.iter().zip(&best)) {
        let s = s.unwrap_or_default();
        let total = s.stage1_ticks + s.stage2_ticks + s.output_ticks;
        let blob = if *blob_len > 0 { format!(", blob {:.1} MiB", mib(*blob_len)) } else { String::new() };
        println!(
            "ours-m {name:9}, M = {}, {THREADS} threads: arena {:.1} MiB (weights {:.1} MiB{blob}); L = {}, N = {}; best of 3 interleaved: Stage I {:.1} ms + Stage II {:.1} ms + output {:.1} ms = {:.1} ms ({:.2}x f32)",
            s.m,
            mib(plan.total()),
            mib(plan.weights()),
            s.l,
            s.n,
            s.stage1_ticks as f64 / 1e6,
            s.stage2_ticks as f64 / 1e6,
            s.output_ticks as f64 / 1e6,
            total as f64 / 1e6,
            f32_total as f64 / total.max(1) as f64
        );
    }
    let mut group = c.benchmark_group("model");
    group.sample_size(10);
    for ((name, _, _, _), model) in cases.iter().zip(models.iter_mut()) {
        group.bench_function(format!("{name}/{THREADS}thread/{M}"), |b| {
            b.iter(|| model.infer(&coords, &intensity, &rpc, &opts, &pool).expect("infer"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_model);
criterion_main!(benches);
