//! `semradiff quant-check`: the f32 model and its exported blob side by side
//! on a sequence directory. Per backbone stage of both networks: SQNR (dB)
//! and cosine similarity of the activations (rows matched by voxel); Stage I
//! label / keep agreement; final label agreement on the voxels both runs
//! kept; the paper's metrics against the LiDAR ground truth at 0.25 m and
//! 0.5 m for both, with the deltas. Prints a table, writes JSON, and exits
//! with its own code 3 ([`super::exit_code::GATE_FAILED`]; 1 is an error)
//! when a threshold is violated, so a release can be gated on it.

use crate::dataset::Sequence;
use crate::eval::metrics::{evaluate, Metrics};
use crate::eval::table::summarize;
use crate::model_io::file::explain_load_error;
use crate::model_io::ModelFile;
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::Stage;
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits, ModelTap, Network, SemanticPoint, Stage2Network};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Arguments of `semradiff quant-check`.
#[derive(Debug, Args)]
pub struct QuantCheckArgs {
    /// The reference model (f32 safetensors, or any model file).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub weights: PathBuf,
    /// The exported model to check (blob, or any model file).
    #[arg(long, value_name = "MODEL.srb")]
    pub blob: PathBuf,
    /// Run the int8 blob with the int8 attention core as well (what `run
    /// --int8-attention` does), to gate that mode.
    #[arg(long)]
    pub int8_attention: bool,
    /// Sequence directory with LiDAR ground truth (docs/dataset.md).
    #[arg(long, value_name = "SEQDIR")]
    pub data: PathBuf,
    /// Only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Sampler for both runs (default: the model's); edm:N runs the EDM teachers.
    #[arg(long)]
    pub sampler: Option<String>,
    /// Run edm:N on the students with EDM preconditioning (models without a teacher).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Noise seed (the same for both runs).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
    /// Write the report as JSON here.
    #[arg(long, value_name = "REPORT.json")]
    pub json: Option<PathBuf>,
    /// Fail when mIoU at 0.5 m drops by more than this many points (percent).
    #[arg(long, value_parser = super::finite_arg)]
    pub max_miou_drop: Option<f64>,
    /// Fail when the final label agreement on shared voxels is below this (percent).
    #[arg(long, value_parser = super::finite_arg)]
    pub min_label_agreement: Option<f64>,
}

/// SQNR / cosine accumulators of one stage.
#[derive(Clone, Debug, Default)]
struct Acc {
    signal: f64,
    noise: f64,
    dot: f64,
    ref_sq: f64,
    q_sq: f64,
    rows: usize,
    missing: usize,
}

/// One stage's activation agreement.
#[derive(Clone, Debug, Serialize)]
pub struct LayerReport {
    /// `stage1.enc2`, `stage2.dec0`, ... (`teacher.dec0`, ... when the
    /// sampler runs the EDM teacher).
    pub name: String,
    /// 10 log10(sum ref^2 / sum (q - ref)^2); `None` when identical.
    pub sqnr_db: Option<f64>,
    /// Cosine similarity of the flattened activations.
    pub cosine: f64,
    /// Rows compared (voxels present in both runs), over all frames.
    pub rows: usize,
    /// Rows of the reference absent from the checked run.
    pub unmatched_rows: usize,
}

/// Metric values of both models at one threshold (means over frames).
#[derive(Clone, Debug, Default, Serialize)]
pub struct MetricRow {
    /// Chamfer distance, metres.
    pub cd: Option<f64>,
    /// IoU, percent.
    pub iou: Option<f64>,
    /// Precision, percent.
    pub precision: Option<f64>,
    /// Recall, percent.
    pub recall: Option<f64>,
    /// mIoU, percent.
    pub miou: Option<f64>,
}

/// `semradiff quant-check` report.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Reference model.
    pub weights: String,
    /// Checked model.
    pub blob: String,
    /// Precision the checked model ran in (`f32`, `f16`, `int8`, `int8-attn`).
    pub blob_precision: String,
    /// Frames compared.
    pub frames: usize,
    /// Per backbone stage.
    pub layers: Vec<LayerReport>,
    /// Stage I argmax agreement over all M voxels, percent.
    pub stage1_label_agreement: f64,
    /// Stage I keep (label != free) agreement, percent.
    pub stage1_keep_agreement: f64,
    /// Largest |struct mask difference|.
    pub stage1_struct_mask_max_diff: f64,
    /// Voxels both runs passed to Stage II.
    pub shared_voxels: usize,
    /// Final label agreement on them, percent.
    pub final_label_agreement: f64,
    /// Metrics by threshold (`0.25`, `0.5`): reference, checked, checked - reference.
    pub metrics: BTreeMap<String, [MetricRow; 3]>,
    /// Thresholds violated (empty: pass).
    pub violations: Vec<String>,
}

/// `stage1.enc0`, `stage2.dec1`, ...; Stage II taps of a sampler that runs
/// the EDM teacher are named `teacher.*`.
fn key(t: &ModelTap<'_>, stage2: Stage2Network) -> String {
    let net = match (t.network, stage2) {
        (Network::Stage1, _) => "stage1",
        (Network::Stage2(_), Stage2Network::Student) => "stage2",
        (Network::Stage2(_), Stage2Network::Teacher) => "teacher",
    };
    let st = match t.tap.stage {
        Stage::Embedding => "embedding".to_string(),
        Stage::Encoder(s) => format!("enc{s}"),
        Stage::Decoder(s) => format!("dec{s}"),
    };
    format!("{net}.{st}")
}

type Captured = HashMap<String, (HashMap<[u32; 3], usize>, Vec<f32>, usize)>;

fn pct(x: usize, n: usize) -> f64 {
    if n == 0 {
        100.0
    } else {
        100.0 * x as f64 / n as f64
    }
}

fn row(ms: &[Metrics]) -> MetricRow {
    let s = summarize(ms, true);
    MetricRow { cd: s.cd, iou: s.iou, precision: s.precision, recall: s.recall, miou: s.miou }
}

fn diff(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    Some(b? - a?)
}

fn points(p: &[SemanticPoint]) -> (Vec<[f32; 3]>, Vec<u8>) {
    (p.iter().map(|p| p.position).collect(), p.iter().map(|p| p.label as u8).collect())
}

/// What [`compare`] runs: the command's options besides the files.
#[derive(Clone, Debug, Default)]
pub struct CompareOptions {
    /// Only the first N frames (`None`: all).
    pub frames: Option<usize>,
    /// Sampler for both runs (`None`: the model's).
    pub sampler: Option<String>,
    /// Noise seed (the same for both runs).
    pub seed: u64,
    /// Worker threads (1..=16; results are identical for any value).
    pub threads: usize,
    /// Run an int8 checked model with the int8 attention core.
    pub int8_attention: bool,
    /// `edm:N` on the students with EDM preconditioning (models without an
    /// EDM teacher; otherwise `edm:N` compares the teachers).
    pub edm_on_student: bool,
    /// Violation when mIoU at 0.5 m drops by more than this (points).
    pub max_miou_drop: Option<f64>,
    /// Violation when the final label agreement is below this (percent).
    pub min_label_agreement: Option<f64>,
}

/// Runs the command.
pub fn run(a: &QuantCheckArgs) -> Result<()> {
    if let Some(out) = &a.json {
        crate::io::out_dir::refuse_inputs("--json", out, &[&a.weights, &a.blob, &a.data])?;
        crate::io::out_dir::check_file_out(out).context("--json")?;
    }
    let reference = ModelFile::open(&a.weights)?;
    let checked = ModelFile::open(&a.blob)?;
    let opts = CompareOptions {
        frames: a.frames,
        sampler: a.sampler.clone(),
        seed: a.seed,
        threads: a.threads,
        int8_attention: a.int8_attention,
        edm_on_student: a.edm_on_student,
        max_miou_drop: a.max_miou_drop,
        min_label_agreement: a.min_label_agreement,
    };
    let (wname, bname) = (a.weights.display().to_string(), a.blob.display().to_string());
    let report = compare((&reference, &wname), (&checked, &bname), &a.data, &opts)?;
    print_report(&report);
    if let Some(p) = &a.json {
        crate::io::out_dir::write_file_atomic(p, (serde_json::to_string_pretty(&report)? + "\n").as_bytes())
            .context("--json")?;
    }
    if !report.violations.is_empty() {
        return Err(super::GateFailure(format!("quant-check failed: {}", report.violations.join("; "))).into());
    }
    Ok(())
}

/// The quant-check report of `checked` against `reference` (each a model
/// and the name the report gives it, e.g. its path) on the sequence
/// directory `data`: per-stage SQNR and cosine, Stage I and final label
/// agreement, the metrics of both and their deltas, and the thresholds of
/// `o` that were violated (`Report::violations`; not an error here).
/// `quant-check` and the Python package call it.
pub fn compare(
    (reference, weights_name): (&ModelFile, &str),
    (checked, blob_name): (&ModelFile, &str),
    data: &Path,
    o: &CompareOptions,
) -> Result<Report> {
    let cfg = reference.config().clone();
    let cfg_b = checked.config();
    if cfg_b.stage1 != cfg.stage1 || cfg_b.stage2 != cfg.stage2 || cfg_b.preprocess != cfg.preprocess {
        bail!("{weights_name} and {blob_name} hold different model configurations");
    }
    let seq = Sequence::open_checked(data)?;
    if seq.meta.preprocess().grid != cfg.preprocess.grid || seq.meta.preprocess().sensor != cfg.preprocess.sensor {
        bail!("the model was configured for another sensor or grid than {}", data.display());
    }
    let sampler = match &o.sampler {
        Some(s) => SamplerKind::parse(s, &cfg.sigma).with_context(|| format!("--sampler {s}"))?,
        None => cfg.sampler.clone(),
    };
    // edm:N compares the teachers; a teacher-less model refuses it.
    let stage2 = super::stage2_network(&cfg, &sampler, o.edm_on_student, weights_name)?;
    let edm_steps = if let SamplerKind::EdmHeun { steps } = sampler { steps } else { 1 };
    // Each file in its own precision: an int8 blob on the int8 kernels.
    let limits_a = ModelLimits {
        max_voxels: cfg.max_voxels(),
        threads: o.threads,
        max_edm_steps: edm_steps,
        precision: reference.precision(),
    };
    let precision_b = checked.precision_with(o.int8_attention).with_context(|| format!("--blob {blob_name}"))?;
    let limits_b = ModelLimits { precision: precision_b, ..limits_a };
    let mut buf_a = crate::io::arena_buffer(Pipeline::plan(&cfg, &limits_a)?.bytes_unaligned())?;
    let mut buf_b = crate::io::arena_buffer(Pipeline::plan(&cfg, &limits_b)?.bytes_unaligned())?;
    let (mut arena_a, mut arena_b) = (Arena::new(&mut buf_a), Arena::new(&mut buf_b));
    let mut pa = Pipeline::new(&cfg, &limits_a, reference, &mut arena_a)
        .map_err(|e| explain_load_error(e, &cfg, reference))
        .with_context(|| format!("loading --weights {weights_name}"))?;
    let mut pb = Pipeline::new(&cfg, &limits_b, checked, &mut arena_b)
        .map_err(|e| explain_load_error(e, &cfg, checked))
        .with_context(|| format!("loading --blob {blob_name}"))?;
    let pool;
    let exec: &dyn Executor = if o.threads > 1 {
        pool = ThreadPool::new(o.threads)?;
        &pool
    } else {
        &Serial
    };
    let opts = InferOptions { seed: o.seed, sampler: Some(&sampler), clock: None, edm_on_student: o.edm_on_student };
    let frames = o.frames.unwrap_or(seq.len()).min(seq.len());
    if frames == 0 {
        bail!("{}: no frames", data.display());
    }
    let mut accs: BTreeMap<String, Acc> = BTreeMap::new();
    let (mut s1_same, mut s1_keep_same, mut s1_total, mut mask_diff) = (0usize, 0usize, 0usize, 0.0f64);
    let (mut shared, mut shared_same) = (0usize, 0usize);
    let mut metrics: [[Vec<Metrics>; 2]; 2] = Default::default();
    let s = cfg.classes;
    for i in 0..frames {
        let frame = seq.frame_checked(i, true)?;
        let pose = seq.pose(i).with_context(|| format!("frame {i}: no pose"))?;
        pa.push_frame(&frame.cube, pose).with_context(|| format!("frame {i}"))?;
        // Reference run: keep every stage's activations of the last evaluation.
        let mut cap: Captured = HashMap::new();
        let input = {
            let inp = pa.accumulate().with_context(|| format!("frame {i}"))?;
            (inp.voxel_index.to_vec(), inp.intensity.to_vec(), inp.rpc.to_vec())
        };
        pa.model().infer_with_taps(&input.0, &input.1, &input.2, &opts, exec, &mut |t| {
            let idx = t.tap.grid_coord.iter().enumerate().map(|(r, &c)| (c, r)).collect();
            cap.insert(key(t, stage2), (idx, t.tap.feat.to_vec(), t.tap.channels));
        })?;
        pb.model().infer_with_taps(&input.0, &input.1, &input.2, &opts, exec, &mut |t| {
            let Some((idx, want, c)) = cap.get(&key(t, stage2)) else { return };
            let acc = accs.entry(key(t, stage2)).or_default();
            let c = *c;
            if c != t.tap.channels {
                return;
            }
            for (r, coord) in t.tap.grid_coord.iter().enumerate() {
                let Some(&j) = idx.get(coord) else {
                    acc.missing += 1;
                    continue;
                };
                acc.rows += 1;
                for k in 0..c {
                    let (x, q) = (want[j * c + k] as f64, t.tap.feat[r * c + k] as f64);
                    acc.signal += x * x;
                    acc.noise += (q - x) * (q - x);
                    acc.dot += x * q;
                    acc.ref_sq += x * x;
                    acc.q_sq += q * q;
                }
            }
        })?;
        // Stage I agreement (same M voxels, same order).
        let (va, vb) = (pa.model().stage1(), pb.model().stage1());
        s1_total += va.labels.len();
        for (x, y) in va.labels.iter().zip(vb.labels) {
            s1_same += usize::from(x == y);
            s1_keep_same += usize::from((*x == 0) == (*y == 0));
        }
        for (x, y) in va.struct_mask.iter().zip(vb.struct_mask) {
            mask_diff = mask_diff.max((x - y).abs() as f64);
        }
        // Final labels on the voxels both runs passed to Stage II.
        let rows_a: HashMap<[u32; 3], usize> = va.coords.iter().enumerate().map(|(r, &c)| (c, r)).collect();
        let coords_b = vb.coords.to_vec();
        let (xa, xb) = (pa.model().stage2_output().to_vec(), pb.model().stage2_output().to_vec());
        for (r, c) in coords_b.iter().enumerate() {
            if let Some(&j) = rows_a.get(c) {
                shared += 1;
                let la = semradiff_runtime::semradiff::model::argmax(&xa[j * s..(j + 1) * s]);
                let lb = semradiff_runtime::semradiff::model::argmax(&xb[r * s..(r + 1) * s]);
                shared_same += usize::from(la == lb);
            }
        }
        for (m, pipe) in [&mut pa, &mut pb].into_iter().enumerate() {
            let (xyz, lab) = points(pipe.points());
            for (t, tau) in [0.25f32, 0.5].into_iter().enumerate() {
                metrics[t][m].push(evaluate(&xyz, &lab, &frame.lidar_xyz, &frame.lidar_label, tau));
            }
        }
    }
    let layers: Vec<LayerReport> = accs
        .iter()
        .map(|(k, a)| LayerReport {
            name: k.clone(),
            sqnr_db: (a.noise > 0.0).then(|| 10.0 * (a.signal / a.noise).log10()),
            cosine: if a.ref_sq > 0.0 && a.q_sq > 0.0 { a.dot / (a.ref_sq.sqrt() * a.q_sq.sqrt()) } else { 1.0 },
            rows: a.rows,
            unmatched_rows: a.missing,
        })
        .collect();
    let mut table = BTreeMap::new();
    for (t, tau) in ["0.25", "0.5"].into_iter().enumerate() {
        let (r, q) = (row(&metrics[t][0]), row(&metrics[t][1]));
        let d = MetricRow {
            cd: diff(r.cd, q.cd),
            iou: diff(r.iou, q.iou),
            precision: diff(r.precision, q.precision),
            recall: diff(r.recall, q.recall),
            miou: diff(r.miou, q.miou),
        };
        table.insert(tau.to_string(), [r, q, d]);
    }
    let mut report = Report {
        weights: weights_name.to_string(),
        blob: blob_name.to_string(),
        blob_precision: precision_b.name().to_string(),
        frames,
        layers,
        stage1_label_agreement: pct(s1_same, s1_total),
        stage1_keep_agreement: pct(s1_keep_same, s1_total),
        stage1_struct_mask_max_diff: mask_diff,
        shared_voxels: shared,
        final_label_agreement: pct(shared_same, shared),
        metrics: table,
        violations: Vec::new(),
    };
    // A gate over nothing would pass vacuously (e.g. a sequence of empty
    // cubes: no voxel kept, no class scored).
    let gated = o.max_miou_drop.is_some() || o.min_label_agreement.is_some();
    if gated && shared == 0 {
        report.violations.push("no voxel was kept by both runs: there is nothing to compare".into());
    }
    if let Some(max) = o.max_miou_drop {
        match report.metrics["0.5"][2].miou {
            Some(d) if -d > max => {
                report.violations.push(format!("mIoU at 0.5 m drops by {:.4} points (allowed {max})", -d))
            }
            Some(_) => {}
            None => report.violations.push("mIoU at 0.5 m is undefined (no class scored in either run)".into()),
        }
    }
    if let Some(min) = o.min_label_agreement {
        if report.final_label_agreement < min {
            report
                .violations
                .push(format!("final label agreement {:.2} % is below {min} %", report.final_label_agreement));
        }
    }
    Ok(report)
}

fn print_report(r: &Report) {
    println!("{} ({}) vs {} on {} frame(s)", r.blob, r.blob_precision, r.weights, r.frames);
    println!("{:<20} {:>10} {:>12} {:>10}", "stage", "SQNR dB", "cosine", "rows");
    for l in &r.layers {
        let sq = l.sqnr_db.map_or("exact".to_string(), |v| format!("{v:.1}"));
        println!("{:<20} {sq:>10} {:>12.6} {:>10}", l.name, l.cosine, l.rows);
    }
    println!(
        "Stage I: label agreement {:.2} %, keep agreement {:.2} %, max |struct mask diff| {:.2e}",
        r.stage1_label_agreement, r.stage1_keep_agreement, r.stage1_struct_mask_max_diff
    );
    println!("final labels: {:.2} % agree on {} shared voxels", r.final_label_agreement, r.shared_voxels);
    let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
    println!(
        "{:<10} {:<8} {:>8} {:>8} {:>10} {:>8} {:>8}",
        "tau (m)", "model", "CD (m)", "IoU %", "Prec. %", "Rec. %", "mIoU %"
    );
    for (tau, rows) in &r.metrics {
        for (name, m) in ["f32", "checked", "delta"].iter().zip(rows) {
            println!(
                "{tau:<10} {name:<8} {:>8} {:>8} {:>10} {:>8} {:>8}",
                f(m.cd, 3),
                f(m.iou, 2),
                f(m.precision, 2),
                f(m.recall, 2),
                f(m.miou, 2)
            );
        }
    }
    if r.violations.is_empty() {
        println!("pass");
    }
}
