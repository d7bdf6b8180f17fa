//! The whole Sem-RaDiff pipeline per frame (push: top-q filter + CFAR of the
//! new cube; accumulate; Stage I; Stage II) for `ours-m` on the `paper`
//! preset, on a simulated paper sequence (5 frames, seed 2) with generated
//! weights, 1 and 2 threads, one-step consistency sampling (`cd`, one
//! network evaluation). Before the criterion groups it prints the arena
//! breakdown (`semradiff mem` figures) and one timed frame per stage; with
//! `SEMRADIFF_BENCH_EDM40=1` it also times one EDM-40 frame (79 network
//! evaluations, minutes) once, outside criterion.
//!
//! `cargo bench -p semradiff-benches --bench pipeline`

use criterion::{criterion_group, criterion_main, Criterion};
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use semradiff_tools::model_io::generated::GeneratedWeights;
use semradiff_tools::sim::{SimConfig, Simulator};
use std::sync::OnceLock;
use std::time::Instant;

fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

fn ms(t: u64) -> f64 {
    t as f64 / 1e6
}

fn bench_pipeline(c: &mut Criterion) {
    if !semradiff_benches::wanted("pipeline") {
        return; // another group's filter: skip the costly set-up
    }
    let cfg = ModelConfig::preset("ours-m").expect("preset");
    let sim = Simulator::new(SimConfig::preset("paper", 2, 5).expect("sim")).expect("sim");
    let frames: Vec<(Vec<f32>, Pose)> = (0..5).map(|i| (sim.frame(i, 2).expect("frame").cube, sim.poses[i])).collect();
    let weights = GeneratedWeights::for_model(&cfg, 7).expect("weights");
    let pool = ThreadPool::new(2).expect("pool");
    let mut group = c.benchmark_group("pipeline");
    group.sample_size(10);
    for (threads, exec) in [(1usize, &Serial as &dyn Executor), (2, &pool as &dyn Executor)] {
        let limits =
            ModelLimits { max_voxels: cfg.max_voxels(), threads, max_edm_steps: 40, precision: Precision::F32 };
        let parts = Pipeline::plan_breakdown(&cfg, &limits).expect("plan");
        let mut buf = vec![0u8; Pipeline::plan(&cfg, &limits).expect("plan").bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pipe = Pipeline::new(&cfg, &limits, &weights, &mut arena).expect("pipeline");
        let mib = |b: usize| b as f64 / (1 << 20) as f64;
        println!(
            "\nours-m / paper, {threads} thread(s): arena {:.1} MiB (pre-processing {:.1}, Stage I {:.1}, Stage II {:.1}, buffers {:.1}, sampler {:.1}, output {:.1}; weights {:.1})",
            mib(parts.total()),
            mib(parts.preprocess),
            mib(parts.model.stage1.total()),
            mib(parts.model.stage2.total()),
            mib(parts.model.stage_buffers),
            mib(parts.model.sampler),
            mib(parts.model.output),
            mib(parts.model.weights())
        );
        for (cube, pose) in &frames {
            pipe.push_frame_on(cube, pose, exec).expect("push");
        }
        let opts = InferOptions { seed: 1, sampler: None, clock: Some(now_ns), edm_on_student: false };
        let t0 = now_ns();
        pipe.push_frame_on(&frames[0].0, &frames[0].1, exec).expect("push");
        let push = now_ns() - t0;
        let s = pipe.infer(&opts, exec).expect("infer");
        println!(
            "  one frame: push {:.1} ms, accumulate {:.1} ms, Stage I {:.1} ms, Stage II {:.1} ms (1 eval), output {:.2} ms; M {} L {} N {}",
            ms(push),
            ms(s.preprocess_ticks),
            ms(s.model.stage1_ticks),
            ms(s.model.stage2_ticks),
            ms(s.model.output_ticks),
            s.model.m,
            s.model.l,
            s.model.n
        );
        if std::env::var("SEMRADIFF_BENCH_EDM40").is_ok_and(|v| v == "1") {
            let edm = SamplerKind::EdmHeun { steps: 40 };
            let t = Instant::now();
            let s = pipe.infer(&InferOptions { sampler: Some(&edm), edm_on_student: true, ..opts }, exec).expect("edm");
            println!(
                "  EDM-40 frame: {:.1} s total (Stage I {:.1} ms, Stage II {:.1} s, {} evaluations)",
                t.elapsed().as_secs_f64(),
                ms(s.model.stage1_ticks),
                ms(s.model.stage2_ticks) / 1e3,
                s.model.evaluations
            );
        }
        let mut k = 0usize;
        group.bench_function(format!("ours-m_paper_cd_{threads}thread"), |b| {
            b.iter(|| {
                let (cube, pose) = &frames[k % frames.len()];
                k += 1;
                pipe.push_frame_on(cube, pose, exec).expect("push");
                pipe.infer(&InferOptions { seed: 1, sampler: None, clock: None, edm_on_student: false }, exec)
                    .expect("infer")
                    .model
                    .n
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_pipeline);
criterion_main!(benches);
