//! Zero heap allocations (and no thread spawned) after `Pipeline::new`:
//! pushing the frames of a simulated `tiny` sequence through the
//! pre-processing ring (top-q filter and CA-CFAR on the executor) and
//! inferring both stages on it, on a two-worker pool and serially, from the
//! very first frame (a
//! counting global allocator; one test per binary so no other test allocates
//! meanwhile).

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::Arena;
use semradiff_tests::counting_alloc::{allocations_during, Counting};
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tools::sim::{SimConfig, Simulator};

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn frames_and_inference_never_allocate_after_new() {
    let sim = Simulator::new(SimConfig::preset("tiny", 11, 4).unwrap()).unwrap();
    let cubes: Vec<Vec<f32>> = (0..4).map(|i| sim.frame(i, 2).unwrap().cube).collect();
    let cfg = ModelConfig::preset("tiny").unwrap();
    let weights = GeneratedWeights::for_model(&cfg, 7).unwrap();
    let pool = ThreadPool::new(2).unwrap();
    let execs: [&dyn Executor; 2] = [&pool, &Serial];
    for exec in execs {
        let limits = ModelLimits { max_edm_steps: 2, ..ModelLimits::for_config(&cfg, 2) };
        let mut buf = vec![0u8; Pipeline::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pipe = Pipeline::new(&cfg, &limits, &weights, &mut arena).unwrap();
        let opts = InferOptions { seed: 1, sampler: None, clock: None, edm_on_student: false };
        let (stats, allocs) = allocations_during(|| {
            let mut result = Ok(());
            for (cube, pose) in cubes.iter().zip(&sim.poses) {
                result = result.and_then(|_| pipe.push_frame_on(cube, pose, exec).map(|_| ()));
            }
            result.and_then(|_| pipe.infer(&opts, exec))
        });
        let stats = stats.unwrap();
        assert!(stats.model.m > 100, "M = {}", stats.model.m);
        assert_eq!(allocs, 0, "{} worker(s)", exec.workers());
    }
}
