//! The whole Sem-RaDiff pipeline (pre-processing, Stage I, Stage II) on a
//! simulated `tiny` sequence with a generated `tiny` model: exact arena
//! plan, determinism over thread counts and voxel order, typed errors.

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::{Backbone, HeadKind, LoadOptions, Precision};
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, Model, ModelConfig, ModelLimits, SemanticPoint};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::{Arena, Error};
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tools::sim::{SimConfig, Simulator};
use std::sync::OnceLock;

/// Five frames of the tiny simulated sequence (seed 11): cubes and poses.
fn sequence() -> &'static (Vec<Vec<f32>>, Vec<Pose>) {
    static SEQ: OnceLock<(Vec<Vec<f32>>, Vec<Pose>)> = OnceLock::new();
    SEQ.get_or_init(|| {
        let sim = Simulator::new(SimConfig::preset("tiny", 11, 5).unwrap()).unwrap();
        let cubes = (0..5).map(|i| sim.frame(i, 2).unwrap().cube).collect();
        (cubes, sim.poses.clone())
    })
}

fn weights(cfg: &ModelConfig) -> GeneratedWeights {
    GeneratedWeights::for_model(cfg, 7).unwrap()
}

struct Run {
    points: Vec<SemanticPoint>,
    x0: Vec<f32>,
    m: usize,
    l: usize,
}

fn run_pipeline(exec: &dyn Executor, sampler: Option<&SamplerKind>, seed: u64) -> Run {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let limits = ModelLimits { max_edm_steps: 4, ..ModelLimits::for_config(&cfg, exec.workers()) };
    let plan = Pipeline::plan(&cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let w = weights(&cfg);
    let mut pipe = Pipeline::new(&cfg, &limits, &w, &mut arena).unwrap();
    // The planner's figure is exactly what the pipeline carves.
    assert_eq!(arena.high_water(), plan.bytes());
    let (cubes, poses) = sequence();
    for (c, p) in cubes.iter().zip(poses) {
        pipe.push_frame_on(c, p, exec).unwrap();
    }
    // The preset has no teacher: `edm:N` runs the student with EDM preconditioning.
    let stats = pipe.infer(&InferOptions { seed, sampler, clock: None, edm_on_student: true }, exec).unwrap();
    assert_eq!(stats.preprocess.frames, 5);
    assert_eq!(stats.model.m, stats.preprocess.voxels);
    assert!(stats.model.l <= stats.model.m && stats.model.n <= stats.model.l);
    assert_eq!(stats.model.n, pipe.points().len());
    let x0 = pipe.model().stage2_output().to_vec();
    Run { points: pipe.points().to_vec(), x0, m: stats.model.m, l: stats.model.l }
}

#[test]
fn one_two_and_twelve_threads_give_the_same_bits() {
    let a = run_pipeline(&Serial, None, 3);
    assert!(a.m > 100 && a.l > 0, "M = {}, L = {}", a.m, a.l);
    // 12 workers: a Jetson Orin's cores (pre-processing and both stages).
    for n in [2, 12] {
        let pool = ThreadPool::new(n).unwrap();
        let b = run_pipeline(&pool, None, 3);
        assert_eq!(a.points, b.points, "{n} workers");
        assert_eq!(
            a.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "{n} workers"
        );
    }
    // The seed matters, and the same seed repeats exactly.
    let c = run_pipeline(&Serial, None, 4);
    assert_ne!(a.x0, c.x0);
    assert_eq!(run_pipeline(&Serial, None, 3).x0, a.x0);
}

#[test]
fn edm_and_multistep_samplers_run_through_the_pipeline() {
    let edm = SamplerKind::EdmHeun { steps: 3 };
    let r = run_pipeline(&Serial, Some(&edm), 3);
    assert!(r.x0.iter().all(|v| v.is_finite()));
    let cfg = ModelConfig::preset("tiny").unwrap();
    let cd2 = SamplerKind::parse("cd:2", &cfg.sigma).unwrap();
    let r2 = run_pipeline(&Serial, Some(&cd2), 3);
    assert!(r2.x0.iter().all(|v| v.is_finite()));
    assert_ne!(r.x0, r2.x0);
}

/// The Stage I input of the sequence's last frame.
fn stage_input() -> (Vec<[u32; 3]>, Vec<f32>, Vec<f32>) {
    use semradiff_runtime::radar::pfa::Pfa;
    let cfg = ModelConfig::preset("tiny").unwrap();
    let mut buf = vec![0u8; Pfa::plan(&cfg.preprocess).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&cfg.preprocess, &mut arena).unwrap();
    let (cubes, poses) = sequence();
    for (c, p) in cubes.iter().zip(poses) {
        pfa.push_frame(c, p).unwrap();
    }
    let i = pfa.accumulate().unwrap();
    (i.voxel_index.to_vec(), i.intensity.to_vec(), i.rpc.to_vec())
}

/// Stage II output rows keyed by voxel: (voxel, bits of x).
type Rows = Vec<([u32; 3], Vec<u32>)>;

fn model_run(coords: &[[u32; 3]], ic: &[f32], ip: &[f32]) -> (Vec<SemanticPoint>, Rows) {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let limits = ModelLimits { max_voxels: coords.len(), threads: 1, max_edm_steps: 2, precision: Precision::F32 };
    let plan = Model::plan(&cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let w = weights(&cfg);
    let mut model = Model::new(&cfg, &limits, &w, &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes());
    model.infer(coords, ic, ip, &InferOptions { seed: 9, ..InferOptions::default() }, &Serial).unwrap();
    let s = cfg.classes;
    let mut rows: Vec<([u32; 3], Vec<u32>)> = model
        .stage1()
        .coords
        .iter()
        .zip(model.stage2_output().chunks_exact(s))
        .map(|(c, x)| (*c, x.iter().map(|v| v.to_bits()).collect()))
        .collect();
    rows.sort();
    let mut pts = model.points().to_vec();
    pts.sort_by_key(|p| p.voxel);
    (pts, rows)
}

#[test]
fn output_does_not_depend_on_voxel_order() {
    let (coords, ic, ip) = stage_input();
    let a = model_run(&coords, &ic, &ip);
    // Reverse and interleave the rows.
    let n = coords.len();
    let perm: Vec<usize> = (0..n).map(|i| if i % 2 == 0 { n - 1 - i / 2 } else { i / 2 }).collect();
    let pc: Vec<_> = perm.iter().map(|&i| coords[i]).collect();
    let pic: Vec<_> = perm.iter().map(|&i| ic[i]).collect();
    let pip: Vec<_> = perm.iter().map(|&i| ip[i]).collect();
    let b = model_run(&pc, &pic, &pip);
    assert!(!a.0.is_empty());
    assert_eq!(a.1.len(), b.1.len());
    // Same voxels, same values to the last bit (the per-row arithmetic does
    // not depend on the row order).
    assert_eq!(a.1, b.1);
    assert_eq!(a.0, b.0);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let limits = ModelLimits::for_config(&cfg, 1);
    let w = weights(&cfg);
    let bytes = Pipeline::arena_bytes(&cfg, &limits).unwrap();
    // Arena too small: the error names the buffer and both sizes.
    let mut small = vec![0u8; bytes / 2];
    match Pipeline::new(&cfg, &limits, &w, &mut Arena::new(&mut small)) {
        Err(Error::ArenaTooSmall { needed, got, .. }) => assert!(needed > got),
        other => panic!("{other:?}"),
    }
    let mut buf = vec![0u8; bytes + 64];
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(&cfg, &limits, &w, &mut arena).unwrap();
    // Inference before any frame.
    assert_eq!(pipe.infer(&InferOptions::default(), &Serial).unwrap_err(), Error::NoFrames);
    let (cubes, poses) = sequence();
    // Cube of the wrong size.
    let short = &cubes[0][..cubes[0].len() - 1];
    assert!(matches!(pipe.push_frame(short, &poses[0]), Err(Error::ShapeMismatch { what: "cube", .. })));
    // Pose with NaN.
    let mut bad = poses[0];
    bad.translation[1] = f64::NAN;
    assert!(matches!(pipe.push_frame(&cubes[0], &bad), Err(Error::BadPose { .. })));
    // NaN power.
    let mut nan = cubes[0].clone();
    nan[17] = f32::NAN;
    assert!(matches!(pipe.push_frame(&nan, &poses[0]), Err(Error::BadValue { what: "cube", .. })));
    assert_eq!(pipe.frames(), 0, "failed pushes leave the ring unchanged");
    // Weights of another preset: every stage-I/II tensor is mis-shaped or missing.
    let other = ModelConfig::preset("ours-m").unwrap();
    let wrong = GeneratedWeights::for_model(&other, 7).unwrap();
    let mut buf2 = vec![0u8; bytes + 64];
    match Pipeline::new(&cfg, &limits, &wrong, &mut Arena::new(&mut buf2)) {
        Err(Error::WeightMismatch { missing, misshaped, extra, .. }) => assert!(missing + misshaped + extra > 0),
        other => panic!("{other:?}"),
    }
    // A model whose configuration does not match the sensor: Stage II without a sigma embedding.
    let mut broken = cfg.clone();
    broken.stage2.emb_channels = 0;
    broken.stage2.sigma_embed_dim = 0;
    assert!(matches!(Pipeline::arena_bytes(&broken, &limits), Err(Error::BadConfig { .. })));
    // Too small limits for the sensor's M.
    let tight = ModelLimits { max_voxels: cfg.max_voxels() - 1, ..limits };
    let mut buf3 = vec![0u8; bytes + 64];
    assert!(matches!(
        Pipeline::new(&cfg, &tight, &w, &mut Arena::new(&mut buf3)),
        Err(Error::BadConfig { field: "max_voxels", .. })
    ));
}

#[test]
fn both_networks_share_one_set_of_working_buffers() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let w = GeneratedWeights::for_model(&cfg, 7).unwrap();
    let bl = ModelLimits::for_config(&cfg, 1).backbone(&cfg.preprocess.grid);
    let [p1, p2] = Backbone::plan_pair(&cfg.stage1, &cfg.stage2, &bl).unwrap();
    let alone = [&cfg.stage1, &cfg.stage2].map(|c| Backbone::plan_breakdown(c, &bl).unwrap());
    assert_eq!(p2.structure + p2.features + p2.scratch, 0, "Stage II holds weights only");
    assert_eq!((p1.weights, p2.weights), (alone[0].weights, alone[1].weights));
    let shared = alone[0].total() + alone[1].total() - p1.total() - p2.total();
    println!("tiny: sharing saves {shared} of {} bytes", alone[0].total() + alone[1].total());
    assert!(shared >= alone[0].features.min(alone[1].features), "the working buffers are shared");
    let mut buf = vec![0u8; p1.total() + p2.total() + 64];
    let mut arena = Arena::new(&mut buf);
    let opts = |prefix| LoadOptions { prefix, conv_layout: None };
    let (mut s1, mut s2) =
        Backbone::new_pair(&cfg.stage1, &cfg.stage2, &bl, &w, opts("stage1."), opts("stage2."), &mut arena).unwrap();
    assert_eq!(arena.high_water(), p1.total() + p2.total(), "plan_pair == high-water mark");
    // Some voxels of the tiny grid and a Stage II input (x, C).
    let coords: Vec<[u32; 3]> = (0..300u32).map(|i| [i % 64, (i * 7) % 64, (i * 13) % 32]).collect();
    let mut uniq = coords.clone();
    uniq.sort();
    uniq.dedup();
    let c_in = cfg.stage2.in_channels;
    let feat: Vec<f32> = (0..uniq.len() * c_in).map(|i| ((i * 37 % 101) as f32 - 50.0) / 40.0).collect();
    let mut out = vec![0.0; uniq.len() * cfg.stage2.out_channels()];
    let lent = s2.forward_noise(&uniq, &feat, Some(0.1), &mut out, &Serial);
    assert!(matches!(lent, Err(Error::BadConfig { field: "backbone", .. })), "{lent:?}");
    s1.swap_work(&mut s2);
    s2.forward_noise(&uniq, &feat, Some(0.1), &mut out, &Serial).unwrap();
    let feat1 = vec![0.5f32; uniq.len() * 2];
    let mut out1 = vec![0.0; uniq.len() * cfg.stage1.out_channels()];
    assert!(s1.forward(&uniq, &feat1, &mut out1, &Serial).is_err(), "Stage I lent its buffers");
    let mut mask = vec![0.0; uniq.len()];
    let head = s1.head(HeadKind::Struct, &out1, &mut mask, &Serial);
    assert!(matches!(head, Err(Error::BadConfig { .. })), "a lender's head refuses: {head:?}");
    // The same bits as a Stage II backbone with buffers of its own.
    let mut buf2 = vec![0u8; Backbone::plan(&cfg.stage2, &bl).unwrap().bytes_unaligned()];
    let mut arena2 = Arena::new(&mut buf2);
    let mut own = Backbone::new(&cfg.stage2, &bl, &w, opts("stage2."), &mut arena2).unwrap();
    let mut out_own = vec![0.0; out.len()];
    own.forward_noise(&uniq, &feat, Some(0.1), &mut out_own, &Serial).unwrap();
    assert_eq!(
        out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        out_own.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    s1.swap_work(&mut s2);
    s1.forward(&uniq, &feat1, &mut out1, &Serial).unwrap();
}

/// Generated weights with every value of one tensor replaced.
struct Overridden<'a> {
    inner: &'a GeneratedWeights,
    name: &'static str,
    value: f32,
}

impl semradiff_runtime::ptv3::WeightSource for Overridden<'_> {
    fn dims(&self, name: &str) -> Option<semradiff_runtime::ptv3::weights::Dims> {
        self.inner.dims(name)
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        self.inner.read(name, out)?;
        if name == self.name {
            out.fill(self.value);
        }
        Ok(())
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.inner.visit_names(f)
    }
}

#[test]
fn overflowing_weights_are_an_error_not_an_empty_cloud() {
    // Finite weights whose products overflow would make every logit NaN,
    // and argmax would call every voxel free (N = 0, no error).
    let cfg = ModelConfig::preset("tiny").unwrap();
    let limits = ModelLimits { max_edm_steps: 2, ..ModelLimits::for_config(&cfg, 1) };
    let w = weights(&cfg);
    let (cubes, poses) = sequence();
    for (name, what) in
        [("stage1.sem_head.weight", "stage1.sem_head output"), ("stage2.out_head.weight", "stage2.out_head output")]
    {
        let src = Overridden { inner: &w, name, value: 3e38 };
        let mut buf = vec![0u8; Pipeline::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let opts = InferOptions { seed: 1, sampler: None, clock: None, edm_on_student: false };
        let mut arena = Arena::new(&mut buf);
        let mut pipe = Pipeline::new(&cfg, &limits, &src, &mut arena).unwrap();
        for (c, p) in cubes.iter().zip(poses) {
            pipe.push_frame(c, p).unwrap();
        }
        let r = pipe.infer(&opts, &Serial);
        assert!(matches!(r, Err(Error::BadValue { what: w, .. }) if w == what), "{name}: {r:?}");
    }
}
