//! `semradiff run`: a model on a simulated (or recorded) sequence directory
//! -> per-frame semantic point clouds (PLY with class colours, PCD), a line
//! per frame and a summary (frames/s, per-stage ms, M / L / N).
//!
//! Every frame is pushed into the pre-processing ring and inferred (the
//! first K - 1 frames accumulate fewer than K frames, as on a drone that
//! just took off). Outputs go to a staging directory renamed to `--out` on
//! success only.

use crate::dataset::{Sequence, CLASS_COLOURS};
use crate::io::out_dir::{OutDir, Staging};
use crate::io::ply::{Column, PlyFormat, PlyWriter};
use crate::io::sensor_json;
use crate::model_io::file::explain_load_error;
use crate::model_io::ModelFile;
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits, SemanticPoint};
use semradiff_runtime::semradiff::pipeline::{Pipeline, PipelineStats};
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

/// Arguments of `semradiff run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Model: f32 safetensors (init-model, trainer) or blob (export); detected from the bytes.
    #[arg(long, value_name = "MODEL")]
    pub model: PathBuf,
    /// Sequence directory (`semradiff simulate` format, docs/dataset.md).
    #[arg(long, value_name = "SEQDIR")]
    pub data: PathBuf,
    /// Sampler: cd (one step, default of the model), cd:N, cd:S1,S2,... (the
    /// student), edm:N (the model's EDM teacher).
    #[arg(long)]
    pub sampler: Option<String>,
    /// Run edm:N on the distilled student with EDM preconditioning (a model
    /// without a teacher needs it for edm:N; said on stderr and in run.json).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (must not exist or be empty unless --force).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
    /// Only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Replace a non-empty --out.
    #[arg(long)]
    pub force: bool,
    /// Do not draw a progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// With an int8 blob: run the attention core in int8 too (faster, less
    /// accurate; check it with `quant-check --int8-attention` first).
    #[arg(long)]
    pub int8_attention: bool,
    /// The path to print for `--out` (a caller staging it, like `demo`,
    /// names the final path rather than its hidden staging directory).
    #[arg(skip)]
    pub shown_as: Option<PathBuf>,
}

/// Nanoseconds since the first call (the runtime's tick clock).
fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// One frame's record in `run.json`.
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    /// Frame index.
    pub frame: usize,
    /// Frames accumulated.
    pub frames_in_ring: usize,
    /// Stage I voxels.
    pub m: usize,
    /// Voxels kept by Stage I.
    pub l: usize,
    /// Output points.
    pub n: usize,
    /// Points per class 0..S (class 0 is always 0).
    pub per_class: Vec<usize>,
    /// Stage II network evaluations.
    pub evaluations: usize,
    /// Milliseconds: push (filter + CFAR), accumulation, Stage I, Stage II, output.
    pub ms: [f64; 5],
}

/// `run.json`.
#[derive(Debug, Serialize)]
struct Summary {
    tool: &'static str,
    version: &'static str,
    model: String,
    model_kind: String,
    preset: String,
    data: String,
    sampler: String,
    /// The Stage II network the sampler ran: `student` or `teacher`.
    stage2_network: &'static str,
    seed: u64,
    threads: usize,
    /// Weight precision the model ran in (`f32`, `f16`, `int8`: the file's own).
    precision: &'static str,
    arena_bytes: usize,
    frames: Vec<FrameRecord>,
    mean_ms: [f64; 5],
    frames_per_second: f64,
}

/// Runs the command.
pub fn run(a: &RunArgs) -> Result<()> {
    let model = ModelFile::open(&a.model)?;
    let cfg = model.config().clone();
    let seq = Sequence::open_checked(&a.data)?;
    let seq_cfg = seq.meta.preprocess();
    if seq_cfg.sensor != cfg.preprocess.sensor || seq_cfg.grid != cfg.preprocess.grid {
        bail!(
            "the model was configured for another sensor or grid than {}:\n  model:    {}\n  sequence: {}",
            a.data.display(),
            sensor_json::to_value(&cfg.preprocess),
            sensor_json::to_value(&seq_cfg)
        );
    }
    let sampler = match &a.sampler {
        Some(s) => SamplerKind::parse(s, &cfg.sigma).with_context(|| format!("--sampler {s}"))?,
        None => cfg.sampler.clone(),
    };
    let network = super::stage2_network(&cfg, &sampler, a.edm_on_student, &format!("{}", a.model.display()))?;
    let edm_steps = match sampler {
        SamplerKind::EdmHeun { steps } => steps,
        _ => 1,
    };
    let frames = a.frames.unwrap_or(seq.len()).min(seq.len());
    if frames == 0 {
        bail!("{}: no frames to run", a.data.display());
    }
    let out = OutDir::check(&a.out, a.force, &[&a.data, &a.model])?;
    let staging = Staging::create(&out)?;

    // An int8 blob runs on the int8 kernels (its stored weights as they are).
    let precision = model.precision_with(a.int8_attention).with_context(|| format!("--model {}", a.model.display()))?;
    let limits = ModelLimits { max_voxels: cfg.max_voxels(), threads: a.threads, max_edm_steps: edm_steps, precision };
    let plan = Pipeline::plan(&cfg, &limits)?;
    let mut buf = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(&cfg, &limits, &model, &mut arena)
        .map_err(|e| explain_load_error(e, &cfg, &model))
        .with_context(|| format!("loading the model {}", a.model.display()))?;
    let pool;
    let exec: &dyn Executor = if a.threads > 1 {
        pool = ThreadPool::new(a.threads)?;
        &pool
    } else {
        &Serial
    };
    let bar = if a.quiet { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(frames as u64) };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {per_sec}, eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let opts =
        InferOptions { seed: a.seed, sampler: Some(&sampler), clock: Some(now_ns), edm_on_student: a.edm_on_student };
    let mut records = Vec::with_capacity(frames);
    let started = Instant::now();
    for i in 0..frames {
        let frame = seq.frame_checked(i, false)?;
        let pose = seq.pose(i).with_context(|| format!("frame {i}: no pose"))?;
        let t0 = now_ns();
        pipe.push_frame(&frame.cube, pose).with_context(|| format!("frame {i}"))?;
        let t1 = now_ns();
        let stats = pipe.infer(&opts, exec).with_context(|| format!("frame {i}"))?;
        let rec = record(i, &stats, pipe.points(), cfg.classes, t1 - t0);
        write_points(&staging.path, i, pipe.points())?;
        let line = format!(
            "frame {i}: M {} L {} N {} [{}] | push {:.1} ms, accumulate {:.1}, stage I {:.1}, stage II {:.1} ({} eval), output {:.2}",
            rec.m,
            rec.l,
            rec.n,
            rec.per_class[1..].iter().map(|c| c.to_string()).collect::<Vec<_>>().join(" "),
            rec.ms[0],
            rec.ms[1],
            rec.ms[2],
            rec.ms[3],
            rec.evaluations,
            rec.ms[4]
        );
        // A hidden bar (no terminal, --quiet) swallows println.
        if bar.is_hidden() {
            println!("{line}");
        } else {
            bar.println(line);
        }
        records.push(rec);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    let mut mean = [0.0; 5];
    for r in &records {
        for (m, v) in mean.iter_mut().zip(r.ms) {
            *m += v / records.len() as f64;
        }
    }
    let summary = Summary {
        tool: "semradiff run",
        version: env!("CARGO_PKG_VERSION"),
        model: a.model.display().to_string(),
        model_kind: format!("{:?}", model.kind),
        preset: model.parsed.preset.clone(),
        data: a.data.display().to_string(),
        sampler: sampler.to_string(),
        stage2_network: network.name(),
        seed: a.seed,
        threads: a.threads,
        precision: precision.name(),
        arena_bytes: plan.bytes(),
        frames: records.clone(),
        mean_ms: mean,
        frames_per_second: frames as f64 / wall,
    };
    let text = serde_json::to_string_pretty(&summary)?;
    crate::io::out_dir::write_file_atomic(&staging.path.join("run.json"), (text + "\n").as_bytes())
        .context("writing run.json")?;
    staging.commit(&out)?;
    let mean_of = |f: fn(&FrameRecord) -> usize| records.iter().map(f).sum::<usize>() as f64 / records.len() as f64;
    println!(
        "{frames} frames in {wall:.2} s ({:.2} frames/s), sampler {sampler} ({}), {}, {} weights, arena {:.1} MiB",
        frames as f64 / wall,
        network.name(),
        super::threads_label(a.threads),
        precision.name(),
        plan.bytes() as f64 / 1048576.0
    );
    println!(
        "mean per frame: push {:.1} ms, accumulate {:.1} ms, stage I {:.1} ms, stage II {:.1} ms, output {:.2} ms; M {:.0}, L {:.0}, N {:.0}",
        mean[0],
        mean[1],
        mean[2],
        mean[3],
        mean[4],
        mean_of(|r| r.m),
        mean_of(|r| r.l),
        mean_of(|r| r.n)
    );
    println!("wrote {} (NNNNNN.ply, NNNNNN.pcd, run.json)", a.shown_as.as_ref().unwrap_or(&a.out).display());
    Ok(())
}

fn record(i: usize, s: &PipelineStats, points: &[SemanticPoint], classes: usize, push_ns: u64) -> FrameRecord {
    let mut per_class = vec![0; classes];
    for p in points {
        if let Some(c) = per_class.get_mut(p.label as usize) {
            *c += 1;
        }
    }
    let ms = |t: u64| t as f64 / 1e6;
    FrameRecord {
        frame: i,
        frames_in_ring: s.preprocess.frames,
        m: s.model.m,
        l: s.model.l,
        n: s.model.n,
        per_class,
        evaluations: s.model.evaluations,
        ms: [
            ms(push_ns),
            ms(s.preprocess_ticks),
            ms(s.model.stage1_ticks),
            ms(s.model.stage2_ticks),
            ms(s.model.output_ticks),
        ],
    }
}

/// Colour of a class (grey for unknown indices).
fn colour(label: u32) -> [u8; 3] {
    CLASS_COLOURS.get(label as usize).copied().unwrap_or([128, 128, 128])
}

/// `NNNNNN.ply` (binary: x, y, z, label, red, green, blue) and `NNNNNN.pcd`
/// (ASCII PCD v0.7: x y z label rgb).
fn write_points(dir: &Path, i: usize, points: &[SemanticPoint]) -> Result<()> {
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| p.position).collect();
    let mut ply = PlyWriter::from_points(&xyz);
    ply.comment("semradiff run: semantic voxel centres, radar frame (x forward, y left, z up), metres");
    ply.comment("labels: 1 ground, 2 tree, 3 pole, 4 wire");
    ply.add("label", Column::U8(points.iter().map(|p| p.label as u8).collect()))?;
    ply.add_rgb(&points.iter().map(|p| colour(p.label)).collect::<Vec<_>>())?;
    ply.write_file(&dir.join(format!("{i:06}.ply")), PlyFormat::BinaryLittleEndian)?;
    let path = dir.join(format!("{i:06}.pcd"));
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).with_context(|| format!("{}", path.display()))?);
    writeln!(f, "# .PCD v0.7 - semradiff run (labels: 1 ground, 2 tree, 3 pole, 4 wire)")?;
    writeln!(f, "VERSION 0.7\nFIELDS x y z label rgb\nSIZE 4 4 4 4 4\nTYPE F F F U U\nCOUNT 1 1 1 1 1")?;
    writeln!(f, "WIDTH {}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}\nDATA ascii", points.len(), points.len())?;
    for p in points {
        let [r, g, b] = colour(p.label);
        let rgb = (r as u32) << 16 | (g as u32) << 8 | b as u32;
        writeln!(f, "{} {} {} {} {rgb}", p.position[0], p.position[1], p.position[2], p.label)?;
    }
    f.flush().with_context(|| format!("{}", path.display()))?;
    Ok(())
}
