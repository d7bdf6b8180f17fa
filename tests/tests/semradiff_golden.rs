//! Both Sem-RaDiff stages and the full pipeline against the PyTorch
//! reference (`tests/golden/semradiff_tiny_io.safetensors`, written by
//! tools/reference/make_goldens.py): the tiny preset with generated weights
//! (seed 7) on the pre-processed last frame of the simulated tiny sequence
//! (seed 1, 5 frames). Floats within `1e-4 max(1, |ref|)`, labels and
//! indices exact (the golden records no near-ties).

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision};
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::semradiff::model::{InferOptions, Model, ModelConfig, ModelLimits, STAGE1_PREFIX};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tests::golden::model_golden;
use semradiff_tests::golden_path;
use semradiff_tests::safetensors_source::SafetensorsSource;
use semradiff_tools::sim::{SimConfig, Simulator};

struct Golden {
    io: SafetensorsSource,
    cfg: ModelConfig,
    weights: GeneratedWeights,
    coords: Vec<[u32; 3]>,
    intensity: Vec<f32>,
    rpc: Vec<f32>,
}

fn golden() -> Golden {
    let g = model_golden();
    assert_eq!(g.cfg, ModelConfig::preset("tiny").unwrap(), "the golden is the tiny preset");
    let weights = GeneratedWeights::for_model(&g.cfg, g.weight_seed).unwrap();
    Golden { io: g.io, cfg: g.cfg, weights, coords: g.coords, intensity: g.intensity, rpc: g.rpc }
}

/// Max of `|a - b| / max(1, |b|)`; panics (naming the tensor) above 1e-4.
fn close(what: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = 0.0f32;
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        let e = (a - b).abs() / b.abs().max(1.0);
        assert!(e <= 1e-4, "{what}[{i}]: got {a}, reference {b}");
        worst = worst.max(e);
    }
    worst
}

fn ints(io: &SafetensorsSource, name: &str) -> Vec<i64> {
    let e = io.entry(name).unwrap();
    assert_eq!(e.dtype, safetensors::Dtype::I32, "{name}");
    let bytes = std::fs::read(golden_path("semradiff_tiny_io.safetensors")).unwrap();
    bytes[e.bytes.clone()].chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64).collect()
}

fn f32s(io: &SafetensorsSource, name: &str) -> Vec<f32> {
    io.f32s(name).unwrap().0
}

fn new_model<'a>(g: &Golden, threads: usize, arena: &mut Arena<'a>) -> Model<'a> {
    let limits = ModelLimits { max_voxels: g.coords.len(), threads, max_edm_steps: 3, precision: Precision::F32 };
    Model::new(&g.cfg, &limits, &g.weights, arena).unwrap()
}

#[test]
fn stage1_input_is_recomputed_from_the_simulated_sequence() {
    let g = golden();
    let sim = Simulator::new(SimConfig::preset("tiny", 1, 5).unwrap()).unwrap();
    let mut buf = vec![0u8; Pfa::plan(&g.cfg.preprocess).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&g.cfg.preprocess, &mut arena).unwrap();
    for i in 0..5 {
        pfa.push_frame(&sim.frame(i, 2).unwrap().cube, &sim.poses[i]).unwrap();
    }
    let input = pfa.accumulate().unwrap();
    assert_eq!(input.voxel_index, &g.coords[..]);
    assert_eq!(input.rpc, &g.rpc[..]);
    if cfg!(target_arch = "x86_64") {
        // Where the golden was written: bit for bit.
        assert_eq!(input.intensity, &g.intensity[..]);
    } else {
        // The simulator (tools, std) synthesises cubes with the platform's f64
        // libm, so other targets' cubes differ in the last bits; the
        // runtime's own pre-processing is libm-only and deterministic.
        close("input.intensity", input.intensity, &g.intensity);
    }
}

#[test]
fn stage1_backbone_matches_the_reference() {
    let g = golden();
    let limits = Limits { max_points: g.coords.len(), grid: Some([64, 64, 32]), threads: 1, precision: Precision::F32 };
    let mut buf = vec![0u8; Backbone::plan(&g.cfg.stage1, &limits).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let opts = LoadOptions { prefix: STAGE1_PREFIX, conv_layout: None };
    let mut bb = Backbone::new(&g.cfg.stage1, &limits, &g.weights, opts, &mut arena).unwrap();
    let feat: Vec<f32> = g.intensity.iter().zip(&g.rpc).flat_map(|(&i, &p)| [i, p]).collect();
    let mut out = vec![0.0; g.coords.len() * 16];
    bb.forward(&g.coords, &feat, &mut out, &Serial).unwrap();
    let e = close("stage1.backbone_out", &out, &f32s(&g.io, "stage1.backbone_out"));
    eprintln!("stage1.backbone_out max rel {e:.2e}");
}

fn check_stage1(g: &Golden, model: &Model<'_>) {
    let s1 = model.stage1();
    close("stage1.struct_mask", s1.struct_mask, &f32s(&g.io, "stage1.struct_mask"));
    close("stage1.sem_logits", s1.sem_logits, &f32s(&g.io, "stage1.sem_logits"));
    let labels: Vec<i64> = s1.labels.iter().map(|&l| l as i64).collect();
    assert_eq!(labels, ints(&g.io, "stage1.labels"));
    let keep: Vec<i64> = s1.keep.iter().map(|&k| k as i64).collect();
    assert_eq!(keep, ints(&g.io, "stage1.keep"));
    close("stage1.condition", s1.condition, &f32s(&g.io, "stage1.condition"));
}

fn check_points(g: &Golden, model: &Model<'_>, name: &str) {
    let want = f32s(&g.io, name);
    let got: Vec<f32> =
        model.points().iter().flat_map(|p| [p.position[0], p.position[1], p.position[2], p.label as f32]).collect();
    assert_eq!(got.len(), want.len(), "{name}: point count");
    close(name, &got, &want);
}

fn labels_of(x: &[f32], s: usize) -> Vec<i64> {
    x.chunks_exact(s).map(|r| semradiff_runtime::semradiff::model::argmax(r) as i64).collect()
}

#[test]
fn both_stages_match_the_reference_for_a_fixed_noise_tensor() {
    let g = golden();
    let pool = ThreadPool::new(2).unwrap();
    for (threads, exec) in [(1, &Serial as &dyn Executor), (2, &pool)] {
        let limits = ModelLimits { max_voxels: g.coords.len(), threads, max_edm_steps: 3, precision: Precision::F32 };
        let mut buf = vec![0u8; Model::plan(&g.cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut model = new_model(&g, threads, &mut arena);
        let seed: u64 = g.io.meta("pipeline.seed").unwrap().parse().unwrap();
        let stats =
            model.infer(&g.coords, &g.intensity, &g.rpc, &InferOptions { seed, ..Default::default() }, exec).unwrap();
        assert_eq!((stats.m, stats.l), (368, 335));
        check_stage1(&g, &model);
        // Pipeline noise (the runtime's own generator, ported to the reference).
        let s = g.cfg.classes;
        close("pipeline.cd1.x0", model.stage2_output(), &f32s(&g.io, "pipeline.cd1.x0"));
        assert_eq!(labels_of(model.stage2_output(), s), ints(&g.io, "pipeline.cd1.labels"));
        check_points(&g, &model, "pipeline.cd1.points");

        // The network once at sigma_max for x = 80 z.
        let z = f32s(&g.io, "stage2.z");
        let c = g.cfg.sigma.consistency(g.cfg.sigma.sigma_max);
        let x_in: Vec<f32> = z.iter().map(|v| c.c_in * (g.cfg.sigma.sigma_max * v)).collect();
        let mut f = vec![0.0; x_in.len()];
        model.stage2_network(&x_in, c.c_noise, &mut f, exec).unwrap();
        close("stage2.F", &f, &f32s(&g.io, "stage2.F"));

        // One-step consistency from z.
        let evals = model.resample_with_noise(&SamplerKind::one_step(&g.cfg.sigma), false, &z, exec).unwrap();
        assert_eq!(evals, 1);
        close("stage2.cd1.x0", model.stage2_output(), &f32s(&g.io, "stage2.cd1.x0"));
        assert_eq!(labels_of(model.stage2_output(), s), ints(&g.io, "stage2.cd1.labels"));
        check_points(&g, &model, "output.cd1.points");

        // EDM Heun, 3 schedule steps (5 evaluations), from z.
        let evals = model.resample_with_noise(&SamplerKind::EdmHeun { steps: 3 }, true, &z, exec).unwrap();
        assert_eq!(evals, 5);
        close("stage2.edm3.x0", model.stage2_output(), &f32s(&g.io, "stage2.edm3.x0"));
        assert_eq!(labels_of(model.stage2_output(), s), ints(&g.io, "stage2.edm3.labels"));
    }
}

#[test]
fn the_pipeline_on_the_simulated_sequence_matches_the_reference() {
    let g = golden();
    let limits = ModelLimits { max_edm_steps: 1, ..ModelLimits::for_config(&g.cfg, 1) };
    let plan = Pipeline::plan(&g.cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(&g.cfg, &limits, &g.weights, &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes());
    let sim = Simulator::new(SimConfig::preset("tiny", 1, 5).unwrap()).unwrap();
    for i in 0..5 {
        pipe.push_frame(&sim.frame(i, 2).unwrap().cube, &sim.poses[i]).unwrap();
    }
    let seed: u64 = g.io.meta("pipeline.seed").unwrap().parse().unwrap();
    let stats = pipe.infer(&InferOptions { seed, ..Default::default() }, &Serial).unwrap();
    assert_eq!((stats.model.m, stats.model.l, stats.model.n), (368, 335, 313));
    check_stage1(&g, pipe.model());
    check_points(&g, pipe.model(), "pipeline.cd1.points");
}
