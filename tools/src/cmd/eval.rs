//! `semradiff eval`: the paper's metric table on a sequence with LiDAR
//! ground truth. Rows: CFAR (the frame's detections at their bin centres),
//! Stage I only (the coarse voxels Stage I keeps, with their labels),
//! Sem-RaDiff one-step (f32 model, and an int8 blob if given) and
//! Sem-RaDiff EDM (Heun, `--edm-steps`, 40 by default, on the model's EDM
//! teacher; a model without one gets no EDM row unless `--edm-on-student`,
//! which runs the student under EDM preconditioning and says so in the
//! row's label). Frames are pushed
//! in order; the first K - 1 (ring not yet full) are not scored unless
//! `--score-warmup`. Several `--data` sequences are scored in one call (each
//! from an empty ring), and every row covers the scored frames of all of
//! them: per-frame means, metrics on the counts pooled over those frames,
//! and the label confusion (`eval::table`). Prints the Markdown report,
//! writes JSON.

use crate::dataset::check::detection_points;
use crate::dataset::Sequence;
use crate::eval::metrics::{evaluate, geometric, Confusion, Counts, Metrics, CLASSES};
use crate::eval::table::{markdown, summarize, Row, TAUS};
use crate::model_io::file::explain_load_error;
use crate::model_io::ModelFile;
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits, Stage2Network};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use std::path::PathBuf;

/// Arguments of `semradiff eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The model (f32 safetensors or a blob).
    #[arg(long, value_name = "MODEL")]
    pub model: PathBuf,
    /// Also score this exported (int8) blob, one-step.
    #[arg(long, value_name = "MODEL.srb")]
    pub int8: Option<PathBuf>,
    /// Run the --int8 blob with the int8 attention core (`run --int8-attention`).
    #[arg(long, requires = "int8")]
    pub int8_attention: bool,
    /// Sequence directories with LiDAR ground truth (one or more; the rows cover all of them).
    #[arg(long, value_name = "SEQDIR", num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// EDM Heun steps of the EDM row, run on the model's EDM teacher (0: no
    /// EDM row; default 40, or none for a model without a teacher).
    #[arg(long)]
    pub edm_steps: Option<usize>,
    /// Run the EDM row on the distilled student with EDM preconditioning
    /// (a model without a teacher; the row's label says so).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Only the first N frames of each sequence.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Also score the first K - 1 frames (fewer than K accumulated).
    #[arg(long)]
    pub score_warmup: bool,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
    /// Write the rows as JSON.
    #[arg(long, value_name = "REPORT.json")]
    pub json: Option<PathBuf>,
    /// Write the Markdown table.
    #[arg(long, value_name = "REPORT.md")]
    pub markdown: Option<PathBuf>,
}

/// Per-frame metrics of one method at both thresholds.
#[derive(Default)]
struct Scores {
    at: [Vec<Metrics>; 2],
}

impl Scores {
    fn add(&mut self, xyz: &[[f32; 3]], labels: Option<&[u8]>, gt: &[[f32; 3]], gt_label: &[u8]) {
        for (t, &tau) in TAUS.iter().enumerate() {
            let m = match labels {
                Some(l) => evaluate(xyz, l, gt, gt_label, tau),
                None => Metrics {
                    tau,
                    all: geometric(xyz, gt, tau),
                    per_class_iou: [None; CLASSES],
                    per_class: [Counts::default(); CLASSES],
                    miou: None,
                    confusion: Confusion::default(),
                },
            };
            self.at[t].push(m);
        }
    }

    fn row(&self, method: &str, semantic: bool) -> Row {
        Row { method: method.into(), at: [summarize(&self.at[0], semantic), summarize(&self.at[1], semantic)] }
    }
}

/// Per-frame scores of every method, over all sequences.
#[derive(Default)]
struct Methods {
    cfar: Scores,
    stage1: Scores,
    ours: Scores,
    ours8: Scores,
    ours_edm: Scores,
    scored: usize,
}

/// The rows of `semradiff eval` for `a` (also used by `semradiff demo`).
pub fn evaluate_rows(a: &EvalArgs) -> Result<Vec<Row>> {
    let cfg = ModelFile::open(&a.model)?.config().clone();
    // The EDM row runs the teacher; without one, only on request (the flag)
    // or refused when asked for by --edm-steps.
    let has_teacher = cfg.networks.teacher.is_some();
    let edm_steps = match a.edm_steps {
        Some(n) => n,
        None if has_teacher || a.edm_on_student => 40,
        None => {
            eprintln!(
                "note: no EDM row: --model {} has no EDM teacher (--edm-on-student runs the student with EDM \
                 preconditioning)",
                a.model.display()
            );
            0
        }
    };
    let edm = SamplerKind::EdmHeun { steps: edm_steps.max(1) };
    let edm_label = if edm_steps > 0 {
        let what = format!("--model {}", a.model.display());
        match super::stage2_network(&cfg, &edm, a.edm_on_student, &what)? {
            Stage2Network::Teacher => format!("Sem-RaDiff EDM-{edm_steps} (f32, teacher)"),
            Stage2Network::Student => format!("Sem-RaDiff EDM-{edm_steps} (f32, student with EDM preconditioning)"),
        }
    } else {
        String::new()
    };
    let mut all = Methods::default();
    let mut int8_seen = false;
    for data in &a.data {
        int8_seen = score_sequence(a, edm_steps, data, &mut all)?;
    }
    if all.scored == 0 {
        let k = cfg.preprocess.frames;
        bail!("no frame scored: the sequences have fewer than K = {k} frames (use --score-warmup)");
    }
    let mut rows = vec![all.cfar.row("CFAR", false), all.stage1.row("Stage I only (coarse voxels)", true)];
    rows.push(all.ours.row("Sem-RaDiff one-step (f32)", true));
    if int8_seen {
        let label = if a.int8_attention {
            "Sem-RaDiff one-step (int8 blob, int8 attention)"
        } else {
            "Sem-RaDiff one-step (int8 blob)"
        };
        rows.push(all.ours8.row(label, true));
    }
    if edm_steps > 0 {
        rows.push(all.ours_edm.row(&edm_label, true));
    }
    Ok(rows)
}

/// Scores the frames of one sequence into `all` (a fresh pipeline, so the
/// ring starts empty); returns whether an int8 blob was run.
fn score_sequence(a: &EvalArgs, edm_steps: usize, data: &std::path::Path, all: &mut Methods) -> Result<bool> {
    let model = ModelFile::open(&a.model)?;
    let cfg = model.config().clone();
    let seq = Sequence::open_checked(data)?;
    let sc = seq.meta.preprocess();
    if sc.grid != cfg.preprocess.grid || sc.sensor != cfg.preprocess.sensor {
        bail!("the model was configured for another sensor or grid than {}", data.display());
    }
    let edm = SamplerKind::EdmHeun { steps: edm_steps.max(1) };
    let int8 = a.int8.as_ref().map(|p| ModelFile::open(p)).transpose()?;
    if let (Some(p), Some(m)) = (&a.int8, &int8) {
        if m.precision() != Precision::Int8 {
            bail!(
                "--int8 {}: a {} model, not an int8 blob (semradiff export --dtype int8)",
                p.display(),
                m.precision().name()
            );
        }
        let c8 = m.config();
        if c8.stage1 != cfg.stage1 || c8.stage2 != cfg.stage2 || c8.preprocess != cfg.preprocess {
            bail!("--int8 {} holds another model configuration than --model {}", p.display(), a.model.display());
        }
    }
    let limits = ModelLimits {
        max_voxels: cfg.max_voxels(),
        threads: a.threads,
        max_edm_steps: edm_steps.max(1),
        precision: model.precision(),
    };
    let bytes = Pipeline::plan(&cfg, &limits)?.bytes_unaligned();
    let mut buf = crate::io::arena_buffer(bytes)?;
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(&cfg, &limits, &model, &mut arena)
        .map_err(|e| explain_load_error(e, &cfg, &model))
        .with_context(|| format!("loading --model {}", a.model.display()))?;
    // An int8 blob runs on the int8 kernels.
    let precision8 = match &int8 {
        Some(m) => m.precision_with(a.int8_attention)?,
        None => limits.precision,
    };
    let limits8 = ModelLimits { precision: precision8, ..limits };
    let bytes8 = if int8.is_some() { Pipeline::plan(&cfg, &limits8)?.bytes_unaligned() } else { 0 };
    let mut buf8 = crate::io::arena_buffer(bytes8)?;
    let mut arena8 = Arena::new(&mut buf8);
    let mut pipe8 = match &int8 {
        Some(m) => Some(
            Pipeline::new(&cfg, &limits8, m, &mut arena8).map_err(|e| explain_load_error(e, &cfg, m)).with_context(
                || format!("loading --int8 {}", a.int8.as_deref().unwrap_or(std::path::Path::new("")).display()),
            )?,
        ),
        None => None,
    };
    let pool;
    let exec: &dyn Executor = if a.threads > 1 {
        pool = ThreadPool::new(a.threads)?;
        &pool
    } else {
        &Serial
    };
    let cd = SamplerKind::one_step(&cfg.sigma);
    let frames = a.frames.unwrap_or(seq.len()).min(seq.len());
    let Methods { cfar, stage1, ours, ours8, ours_edm, scored } = all;
    let sensor = cfg.preprocess.sensor;
    let at = |i: usize| format!("{}: frame {i}", data.display());
    for i in 0..frames {
        let f = seq.frame_checked(i, true)?;
        let pose = seq.pose(i).with_context(|| format!("{}: no pose", at(i)))?;
        pipe.push_frame(&f.cube, pose).with_context(|| at(i))?;
        if let Some(p) = pipe8.as_mut() {
            p.push_frame(&f.cube, pose).with_context(|| at(i))?;
        }
        if pipe.frames() < cfg.preprocess.frames && !a.score_warmup {
            continue;
        }
        *scored += 1;
        let (gt, gl) = (&f.lidar_xyz, &f.lidar_label);
        cfar.add(&detection_points(&sensor, &f.cfar_flat), None, gt, gl);
        pipe.infer(&InferOptions { seed: a.seed, sampler: Some(&cd), clock: None, edm_on_student: false }, exec)?;
        {
            let v = pipe.model().stage1();
            let xyz: Vec<[f32; 3]> = v.coords.iter().map(|&c| cfg.preprocess.grid.voxel_centre(c)).collect();
            let lab: Vec<u8> = v.keep.iter().map(|&k| v.labels[k as usize]).collect();
            stage1.add(&xyz, Some(&lab), gt, gl);
        }
        let pts = pipe.points();
        let (xyz, lab): (Vec<_>, Vec<_>) = pts.iter().map(|p| (p.position, p.label as u8)).unzip();
        ours.add(&xyz, Some(&lab), gt, gl);
        if let Some(p) = pipe8.as_mut() {
            p.infer(&InferOptions { seed: a.seed, sampler: Some(&cd), clock: None, edm_on_student: false }, exec)?;
            let (xyz, lab): (Vec<_>, Vec<_>) = p.points().iter().map(|p| (p.position, p.label as u8)).unzip();
            ours8.add(&xyz, Some(&lab), gt, gl);
        }
        if edm_steps > 0 {
            let opts =
                InferOptions { seed: a.seed, sampler: Some(&edm), clock: None, edm_on_student: a.edm_on_student };
            pipe.infer(&opts, exec)?;
            let (xyz, lab): (Vec<_>, Vec<_>) = pipe.points().iter().map(|p| (p.position, p.label as u8)).unzip();
            ours_edm.add(&xyz, Some(&lab), gt, gl);
        }
    }
    Ok(pipe8.is_some())
}

/// Runs the command.
pub fn run(a: &EvalArgs) -> Result<()> {
    // A report path that is one of the inputs would overwrite it.
    let mut inputs = vec![a.model.as_path()];
    inputs.extend(a.data.iter().map(|d| d.as_path()));
    inputs.extend(a.int8.as_deref());
    for (flag, out) in [("--json", &a.json), ("--markdown", &a.markdown)] {
        if let Some(out) = out {
            crate::io::out_dir::refuse_inputs(flag, out, &inputs)?;
            crate::io::out_dir::check_file_out(out).context(flag)?;
        }
    }
    let rows = evaluate_rows(a)?;
    let md = markdown(&rows);
    let names: Vec<String> = a.data.iter().map(|d| d.display().to_string()).collect();
    println!("{} scored frame(s) of {}\n", rows[0].at[0].frames, names.join(", "));
    print!("{md}");
    if let Some(p) = &a.markdown {
        crate::io::out_dir::write_file_atomic(p, md.as_bytes()).context("--markdown")?;
    }
    if let Some(p) = &a.json {
        crate::io::out_dir::write_file_atomic(p, (serde_json::to_string_pretty(&rows)? + "\n").as_bytes())
            .context("--json")?;
    }
    Ok(())
}
