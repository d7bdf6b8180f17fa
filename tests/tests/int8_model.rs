//! The whole Sem-RaDiff model in `Precision::Int8` (issue 6) on the `tiny`
//! golden input (tests/golden/semradiff_tiny_io.safetensors): loaded from
//! the generated f32 weights (quantized at load) and from an int8 blob of
//! `semradiff_tools::model_io::export` (stored weights used as they are),
//! each with >= 97 % final label agreement with the f32 model; the plan is
//! the high-water mark; 1 and 2 threads give the same bits.

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::{argmax, InferOptions, Model, ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::Arena;
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tests::golden::{model_golden, ModelGolden};
use semradiff_tests::safetensors_source::SafetensorsSource;
use semradiff_tools::model_io::export::{export, ExportDtype, ExportOptions};
use semradiff_tools::model_io::ModelFile;
use semradiff_tools::sim::{SimConfig, Simulator};
use std::collections::HashMap;

/// The int8 blob `semradiff export --dtype int8` writes for these weights
/// (BatchNorm folded, the default).
fn int8_blob(cfg: &ModelConfig, w: &GeneratedWeights) -> ModelFile {
    int8_export(cfg, w, true)
}

/// The int8 blob of these weights, with or without folding BatchNorm.
fn int8_export(cfg: &ModelConfig, w: &GeneratedWeights, fold_batch_norm: bool) -> ModelFile {
    use safetensors::tensor::{Dtype, TensorView};
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = w
        .shapes()
        .map(|(n, s)| (n.to_string(), s.to_vec(), w.values(n).unwrap().iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views: Vec<(&str, TensorView<'_>)> =
        data.iter().map(|(n, s, b)| (n.as_str(), TensorView::new(Dtype::F32, s.clone(), b).unwrap())).collect();
    let st = SafetensorsSource::from_bytes(safetensors::serialize(views, None).unwrap()).unwrap();
    let opts = ExportOptions {
        dtype: ExportDtype::Int8,
        fold_batch_norm,
        stage1_prefix: "stage1.".into(),
        stage2_prefix: "stage2.".into(),
        teacher_prefix: "teacher.".into(),
        preset: "tiny".into(),
    };
    let report = export(&st, cfg, &opts).unwrap();
    let file = ModelFile::from_bytes(report.blob).unwrap();
    assert!(file.blob_dtypes().unwrap()[2] > 0, "the blob holds int8 tensors");
    assert_eq!(file.precision(), Precision::Int8, "an int8 blob runs in int8 by default");
    file
}

struct Out {
    labels1: Vec<u8>,
    kept: Vec<[u32; 3]>,
    x0: Vec<f32>,
    points: usize,
}

fn infer(g: &ModelGolden, src: &dyn WeightSource, precision: Precision, exec: &dyn Executor) -> Out {
    let limits = ModelLimits { max_voxels: g.coords.len(), threads: exec.workers(), max_edm_steps: 1, precision };
    let plan = Model::plan(&g.cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut model = Model::new(&g.cfg, &limits, src, &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes(), "{precision:?}: model plan == high-water mark");
    let opts = InferOptions { seed: g.pipeline_seed, ..Default::default() };
    let stats = model.infer(&g.coords, &g.intensity, &g.rpc, &opts, exec).unwrap();
    let s1 = model.stage1();
    Out { labels1: s1.labels.to_vec(), kept: s1.coords.to_vec(), x0: model.stage2_output().to_vec(), points: stats.n }
}

/// Percent of Stage I labels and of final labels (on the voxels both kept) that agree.
fn agreement(a: &Out, b: &Out, s: usize) -> (f64, f64) {
    let same1 = a.labels1.iter().zip(&b.labels1).filter(|(x, y)| x == y).count();
    let rows: HashMap<[u32; 3], usize> = a.kept.iter().enumerate().map(|(r, &c)| (c, r)).collect();
    let (mut shared, mut same) = (0usize, 0usize);
    for (r, c) in b.kept.iter().enumerate() {
        if let Some(&j) = rows.get(c) {
            shared += 1;
            same += usize::from(argmax(&a.x0[j * s..(j + 1) * s]) == argmax(&b.x0[r * s..(r + 1) * s]));
        }
    }
    assert!(shared > 0);
    (100.0 * same1 as f64 / a.labels1.len() as f64, 100.0 * same as f64 / shared as f64)
}

#[test]
fn int8_model_agrees_with_f32_from_f32_weights_and_from_an_int8_blob() {
    let g = model_golden();
    let w = GeneratedWeights::for_model(&g.cfg, 7).unwrap();
    let blob = int8_blob(&g.cfg, &w);
    let s = g.cfg.classes;
    let f = infer(&g, &w, Precision::F32, &Serial);
    let q_load = infer(&g, &w, Precision::Int8, &Serial);
    let q_blob = infer(&g, &blob, Precision::Int8, &Serial);
    for (what, q) in [("quantized at load", &q_load), ("int8 blob", &q_blob)] {
        let (a1, a) = agreement(&f, q, s);
        println!("{what}: Stage I labels {a1:.2} %, final labels {a:.2} %, points {} vs f32 {}", q.points, f.points);
        assert!(a >= 97.0, "{what}: final label agreement {a:.2} %");
        assert!(a1 >= 97.0, "{what}: Stage I label agreement {a1:.2} %");
    }
    // Threads never change the bits, in int8 either.
    let pool = ThreadPool::new(2).unwrap();
    let q2 = infer(&g, &blob, Precision::Int8, &pool);
    assert_eq!(q2.labels1, q_blob.labels1);
    assert_eq!(
        q2.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        q_blob.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    // The int8 arena is smaller, by the weights.
    let lim = |precision| ModelLimits { precision, ..ModelLimits::for_config(&g.cfg, 1) };
    let (pf, pq) = (
        Model::plan_breakdown(&g.cfg, &lim(Precision::F32)).unwrap(),
        Model::plan_breakdown(&g.cfg, &lim(Precision::Int8)).unwrap(),
    );
    println!("tiny model weights: f32 {} bytes, int8 {} bytes", pf.weights(), pq.weights());
    assert!(pq.weights() * 2 < pf.weights());
}

#[test]
fn int8_pipeline_runs_the_simulated_sequence_within_its_plan() {
    let g = model_golden();
    let w = GeneratedWeights::for_model(&g.cfg, 7).unwrap();
    let blob = int8_blob(&g.cfg, &w);
    let sim = Simulator::new(SimConfig::preset("tiny", 1, 5).unwrap()).unwrap();
    let mut labels = Vec::new();
    for (src, precision) in [(&w as &dyn WeightSource, Precision::F32), (&blob, Precision::Int8)] {
        let limits = ModelLimits { max_edm_steps: 1, precision, ..ModelLimits::for_config(&g.cfg, 1) };
        let plan = Pipeline::plan(&g.cfg, &limits).unwrap();
        let mut buf = vec![0u8; plan.bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pipe = Pipeline::new(&g.cfg, &limits, src, &mut arena).unwrap();
        assert_eq!(arena.high_water(), plan.bytes(), "{precision:?}: pipeline plan == high-water mark");
        for i in 0..5 {
            pipe.push_frame(&sim.frame(i, 2).unwrap().cube, &sim.poses[i]).unwrap();
        }
        let stats = pipe.infer(&InferOptions { seed: g.pipeline_seed, ..Default::default() }, &Serial).unwrap();
        assert_eq!(stats.model.m, g.coords.len(), "the pre-processing is precision independent");
        labels.push(pipe.points().iter().map(|p| (p.voxel, p.label)).collect::<HashMap<_, _>>());
    }
    let shared = labels[0].iter().filter(|(v, _)| labels[1].contains_key(*v)).count();
    let same = labels[0].iter().filter(|(v, l)| labels[1].get(*v) == Some(l)).count();
    let agree = 100.0 * same as f64 / shared.max(1) as f64;
    println!("pipeline: {} / {} points, {shared} shared, {agree:.2} % same label", labels[0].len(), labels[1].len());
    assert!(agree >= 97.0 && shared * 10 >= labels[0].len() * 9, "agreement {agree:.2} %, shared {shared}");
}

/// One `keeps_f32` rule for the exporter and the runtime: without BatchNorm
/// folding (an f32 blob then computes what the safetensors file computes),
/// the int8 export holds in int8 exactly the layers the runtime quantizes at
/// load in `Precision::Int8`, with the same codes and scales (one
/// quantizer), so both give the same bits. With the exporter quantizing the
/// sigma-embedding MLP that the runtime keeps f32, they did not.
#[test]
fn int8_blob_and_int8_at_load_give_the_same_bits() {
    let g = model_golden();
    let w = GeneratedWeights::for_model(&g.cfg, 7).unwrap();
    let blob = int8_export(&g.cfg, &w, false);
    let at_load = infer(&g, &w, Precision::Int8, &Serial);
    let from_blob = infer(&g, &blob, Precision::Int8, &Serial);
    assert_eq!(at_load.labels1, from_blob.labels1);
    assert_eq!(at_load.kept, from_blob.kept);
    assert_eq!(
        at_load.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        from_blob.x0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        "Stage II output bits"
    );
}
