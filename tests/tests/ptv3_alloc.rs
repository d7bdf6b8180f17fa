//! Zero heap allocations during a PTv3 forward pass, in f32, in
//! `Precision::Int8` (int8 weights and scratch) and in `Precision::F16`
//! (packed half weights), on one thread and on a
//! two-worker pool (a counting global allocator; one test per binary so no
//! other test allocates meanwhile).

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision, Ptv3Config};
use semradiff_runtime::Arena;
use semradiff_tests::counting_alloc::{allocations_during, Counting};
use semradiff_tests::golden_path;
use semradiff_tests::safetensors_source::SafetensorsSource;

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn forward_never_allocates() {
    let io = SafetensorsSource::open(&golden_path("ptv3_tiny_io.safetensors")).unwrap();
    let weights = SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap();
    let coords = io.i32_rows3("grid_coord").unwrap();
    let (feat, _) = io.f32s("feat").unwrap();
    let cfg = Ptv3Config::tiny();
    let pool = ThreadPool::new(2).unwrap();
    let execs: [&dyn Executor; 2] = [&Serial, &pool];
    for precision in [Precision::F32, Precision::Int8, Precision::F16] {
        let limits = Limits { max_points: coords.len(), grid: None, threads: 2, precision };
        let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let opts = LoadOptions { prefix: "backbone.", conv_layout: None };
        let mut bb = Backbone::new(&cfg, &limits, &weights, opts, &mut arena).unwrap();
        if precision != Precision::F32 {
            let dbg = format!("{bb:?}");
            assert!(dbg.contains("int8 / f16 weight bytes") && !dbg.contains(" 0 int8"), "{dbg}");
        }
        let mut out = vec![0.0; coords.len() * 16];
        for exec in execs {
            bb.forward(&coords, &feat, &mut out, exec).unwrap(); // warm-up
            let (r, allocs) = allocations_during(|| bb.forward(&coords, &feat, &mut out, exec));
            r.unwrap();
            assert_eq!(allocs, 0, "{precision:?}, {} worker(s)", exec.workers());
        }
    }
}
