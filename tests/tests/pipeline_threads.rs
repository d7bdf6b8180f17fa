//! The thread count a user gives is the number of threads that exist: a
//! pipeline driven by an N-worker pool (frames pushed and inference run on
//! it, with limits asking for N threads) adds exactly the pool's N - 1
//! threads to the process, and none of them is a pre-processing helper.
//! Linux only (`/proc/self/task`); one test per binary, so no other test's
//! threads come or go meanwhile.

use semradiff_runtime::kernels::{Executor, ThreadPool};
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::Arena;
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tools::sim::{SimConfig, Simulator};

/// Names of the threads of this process.
fn threads() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir("/proc/self/task")
        .unwrap()
        .map(|t| std::fs::read_to_string(t.unwrap().path().join("comm")).unwrap().trim().to_string())
        .collect();
    names.sort();
    names
}

#[cfg(target_os = "linux")]
#[test]
fn a_pipeline_on_n_workers_runs_on_exactly_n_threads() {
    let sim = Simulator::new(SimConfig::preset("tiny", 11, 4).unwrap()).unwrap();
    let cubes: Vec<Vec<f32>> = (0..4).map(|i| sim.frame(i, 2).unwrap().cube).collect();
    let cfg = ModelConfig::preset("tiny").unwrap();
    let weights = GeneratedWeights::for_model(&cfg, 7).unwrap();
    for n in [1usize, 3] {
        let before = threads();
        let pool = ThreadPool::new(n).unwrap();
        let limits = ModelLimits { max_edm_steps: 2, ..ModelLimits::for_config(&cfg, n) };
        let mut buf = vec![0u8; Pipeline::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pipe = Pipeline::new(&cfg, &limits, &weights, &mut arena).unwrap();
        for (cube, pose) in cubes.iter().zip(&sim.poses) {
            pipe.push_frame_on(cube, pose, &pool).unwrap();
            pipe.push_frame(cube, pose).unwrap();
        }
        let opts = InferOptions { seed: 1, sampler: None, clock: None, edm_on_student: false };
        let stats = pipe.infer(&opts, &pool).unwrap();
        assert!(stats.model.m > 100, "M = {}", stats.model.m);
        let during = threads();
        assert_eq!(during.len(), before.len() + pool.workers() - 1, "{n} workers: {before:?} -> {during:?}");
        assert!(!during.iter().any(|t| t.contains("pfa")), "{during:?}");
        drop(pipe);
        drop(pool);
        // The pool's threads are joined when it is dropped.
        assert_eq!(threads(), before, "{n} workers");
    }
}
