//! `semradiff mem`: the memory footprint of a model on a sensor, from the
//! configuration alone (the arena planner), by phase; `--measure` also runs
//! one frame and prints the arena high-water mark next to the plan.

use crate::io::sensor_json;
use crate::model_io::file::explain_load_error;
use crate::model_io::generated::GeneratedWeights;
use crate::model_io::ModelFile;
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::backbone::PlanBreakdown;
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::{Pipeline, PipelinePlan};
use semradiff_runtime::Arena;
use std::path::PathBuf;

/// Arguments of `semradiff mem`.
#[derive(Debug, Args)]
pub struct MemArgs {
    /// A model file (safetensors or blob); its configuration is used.
    #[arg(long, value_name = "MODEL", conflicts_with = "preset", required_unless_present = "preset")]
    pub model: Option<PathBuf>,
    /// A model preset instead of a file.
    #[arg(long, value_parser = ["tiny", "ours-m", "ours-l"])]
    pub preset: Option<String>,
    /// Sensor / grid to plan for (default: the model's own): paper, tiny or a sensor JSON file.
    #[arg(long, value_name = "paper|tiny|FILE.json")]
    pub sensor: Option<String>,
    /// Worker threads the arena is planned for (per-worker scratch); 1 by
    /// default, the target board's count rather than this machine's (the
    /// commands that run work default to the available cores).
    #[arg(long, default_value_t = 1, value_parser = super::threads_arg)]
    pub threads: usize,
    /// Weight precision to plan for (default: the model's own; an int8 blob
    /// is int8, an f16 blob f16; int8-attn: int8 with the int8 attention core).
    #[arg(long, value_parser = ["f32", "f16", "int8", "int8-attn"])]
    pub precision: Option<String>,
    /// Longest EDM schedule a run may use (`edm:N`).
    #[arg(long, default_value_t = 40)]
    pub max_edm_steps: usize,
    /// Also run one synthetic frame and report the measured high-water mark.
    #[arg(long)]
    pub measure: bool,
    /// Print the breakdown as JSON.
    #[arg(long)]
    pub json: bool,
}

fn mib(b: usize) -> String {
    format!("{:>10.2} MiB", b as f64 / 1048576.0)
}

/// What `semradiff mem` reports, as data.
#[derive(Clone, Debug)]
pub struct MemReport {
    /// What was planned: `PATH (preset P)` or `preset P`.
    pub name: String,
    /// The configuration planned for (the sensor override applied).
    pub config: ModelConfig,
    /// The weight precision planned for.
    pub precision: Precision,
    /// The arena plan by phase, bytes.
    pub plan: PipelinePlan,
    /// What `--measure` found (`None` without it).
    pub measured: Option<Measured>,
}

/// The plan (and with `a.measure` the measurement) of `semradiff mem`;
/// the command prints it, the Python package returns it as [`to_json`].
pub fn plan_memory(a: &MemArgs) -> Result<MemReport> {
    let (mut cfg, name, file) = match (&a.model, &a.preset) {
        (Some(p), _) => {
            let f = ModelFile::open(p)?;
            (f.config().clone(), format!("{} (preset {})", p.display(), f.parsed.preset), Some(f))
        }
        (None, Some(p)) => (ModelConfig::preset(p).context("unknown preset")?, format!("preset {p}"), None),
        (None, None) => bail!("give --model or --preset"),
    };
    if let Some(s) = &a.sensor {
        cfg.preprocess = sensor_json::load_preprocess_config(s)?;
        cfg.validate()?;
    }
    let precision = match (a.precision.as_deref(), &file) {
        (Some("int8"), _) => Precision::Int8,
        (Some("int8-attn"), _) => Precision::Int8Attention,
        (Some("f16"), _) => Precision::F16,
        (Some(_), _) => Precision::F32,
        (None, Some(f)) => f.precision(),
        (None, None) => Precision::F32,
    };
    let limits =
        ModelLimits { max_voxels: cfg.max_voxels(), threads: a.threads, max_edm_steps: a.max_edm_steps, precision };
    let plan = Pipeline::plan_breakdown(&cfg, &limits)?;
    let measured = if a.measure {
        let m = measure(&cfg, &limits, &plan, file.as_ref());
        Some(match &a.model {
            Some(p) => m.with_context(|| format!("loading the model {}", p.display()))?,
            None => m?,
        })
    } else {
        None
    };
    Ok(MemReport { name, config: cfg, precision, plan, measured })
}

/// Runs the command.
pub fn run(a: &MemArgs) -> Result<()> {
    let MemReport { name, config: cfg, precision, plan, measured } = plan_memory(a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&to_json(&plan, measured))?);
        return Ok(());
    }
    let g = cfg.preprocess.grid.dims;
    println!(
        "{name}: sensor {}x{}x{} cube, grid {}x{}x{}, K = {}, q = {} %, M = {} voxels, {}, {}",
        cfg.preprocess.sensor.range.bins,
        cfg.preprocess.sensor.elevation.bins,
        cfg.preprocess.sensor.azimuth.bins,
        g[0],
        g[1],
        g[2],
        cfg.preprocess.frames,
        cfg.preprocess.q_percent,
        cfg.max_voxels(),
        super::threads_label(a.threads),
        precision.name()
    );
    println!("{}", super::kernels_line());
    println!("{:<44}{}", "pre-processing (ring of K frames, CFAR)", mib(plan.preprocess));
    let stage = |label: &str, b: &PlanBreakdown| {
        println!("{label:<44}{}", mib(b.total()));
        let what = match precision {
            Precision::Int8 | Precision::Int8Attention => "weights (packed int8 + f32)",
            Precision::F16 => "weights (packed f16 + f32)",
            Precision::F32 => "weights (packed f32)",
        };
        println!("  {:<42}{}", what, mib(b.weights));
        println!("  {:<42}{}", "structure (coords, orders, kernel maps)", mib(b.structure));
        println!("  {:<42}{}", "features", mib(b.features));
        println!("  {:<42}{}", "per-worker scratch", mib(b.scratch));
    };
    stage("Stage I (backbone + heads; shared buffers)", &plan.model.stage1);
    stage("Stage II (weights; uses Stage I's buffers)", &plan.model.stage2);
    if cfg.networks.teacher.is_some() {
        // `edm:N` runs it: Stage II's shape on the same buffers, its own weights.
        stage("EDM teacher (weights; uses Stage I's buffers)", &plan.model.teacher);
    }
    println!("{:<44}{}", "stage buffers (masks, condition, inputs)", mib(plan.model.stage_buffers));
    println!("{:<44}{}", format!("sampler (edm up to {} steps)", a.max_edm_steps), mib(plan.model.sampler));
    println!("{:<44}{}", "output (M semantic points)", mib(plan.model.output));
    println!("{:<44}{}", "total arena (planned)", mib(plan.total()));
    println!("{:<44}{}", "  of which weights", mib(plan.model.weights()));
    println!("{:<44}{}", "resident total (arena; weights live in it)", mib(plan.total()));
    if let Some(m) = measured {
        println!(
            "{:<44}{}  ({})",
            "measured high-water mark (one frame)",
            mib(m.high_water),
            if m.high_water == plan.total() { "= plan" } else { "differs from the plan!" }
        );
        if let Some(rss) = m.peak_rss {
            println!("{:<44}{}  (process peak RSS, incl. the model file and tool)", "measured VmHWM", mib(rss));
        }
        println!("one frame: M = {}, L = {}, N = {}", m.counts[0], m.counts[1], m.counts[2]);
        if m.high_water != plan.total() {
            bail!(
                "the planner's figure ({}) differs from the measured high-water mark ({})",
                plan.total(),
                m.high_water
            );
        }
    }
    Ok(())
}

/// What `--measure` found.
#[derive(Clone, Copy, Debug)]
pub struct Measured {
    /// The arena's measured high-water mark after one frame, bytes.
    pub high_water: usize,
    /// The process's peak RSS (VmHWM, Linux), bytes.
    pub peak_rss: Option<usize>,
    /// M, L, N of the frame.
    pub counts: [usize; 3],
}

fn measure(cfg: &ModelConfig, limits: &ModelLimits, plan: &PipelinePlan, file: Option<&ModelFile>) -> Result<Measured> {
    let generated;
    let src: &dyn WeightSource = match file {
        Some(f) => f,
        None => {
            generated = GeneratedWeights::for_model(cfg, 7)?;
            &generated
        }
    };
    let mut buf = crate::io::arena_buffer(Pipeline::plan(cfg, limits)?.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(cfg, limits, src, &mut arena).map_err(|e| explain_load_error(e, cfg, src))?;
    let cube = synthetic_cube(cfg.preprocess.sensor.bins(), 1);
    pipe.push_frame(&cube, &Pose::from_translation([0.0; 3]))?;
    let pool;
    let exec: &dyn Executor = if limits.threads > 1 {
        pool = ThreadPool::new(limits.threads)?;
        &pool
    } else {
        &Serial
    };
    let stats = pipe.infer(&InferOptions::default(), exec)?;
    let _ = plan;
    Ok(Measured {
        high_water: arena.high_water(),
        peak_rss: crate::profile::peak_rss(),
        counts: [stats.model.m, stats.model.l, stats.model.n],
    })
}

/// A cube of exponentially distributed noise power with a few strong bins
/// (a deterministic xorshift stream; only the memory use matters here).
pub fn synthetic_cube(bins: usize, seed: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..bins)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = ((x >> 40) as f32 + 0.5) / 16_777_216.0;
            let p = -u.ln();
            if i % 997 == 0 {
                p * 1000.0
            } else {
                p
            }
        })
        .collect()
}

/// The plan by phase as `mem --json` prints it (also `profile --json`'s
/// `arena`), bytes.
pub fn plan_json(p: &PipelinePlan) -> serde_json::Value {
    let stage = |b: &PlanBreakdown| serde_json::json!({"total": b.total(), "weights": b.weights, "structure": b.structure, "features": b.features, "scratch": b.scratch});
    serde_json::json!({
        "preprocess": p.preprocess,
        "stage1": stage(&p.model.stage1),
        "stage2": stage(&p.model.stage2),
        // The EDM teacher's weights (null without a teacher).
        "teacher": if p.model.teacher.total() > 0 { stage(&p.model.teacher) } else { serde_json::Value::Null },
        "stage_buffers": p.model.stage_buffers,
        "sampler": p.model.sampler,
        "output": p.model.output,
        "weights": p.model.weights(),
        "total": p.total(),
    })
}

/// The plan by phase (bytes) as JSON, as `mem --json` prints it:
/// `preprocess`, `stage1` / `stage2` / `teacher` (`total`, `weights`,
/// `structure`, `features`, `scratch`), `stage_buffers`, `sampler`,
/// `output`, `weights`, `total`, the measurement (or null) and the kernel set.
pub fn to_json(p: &PipelinePlan, m: Option<Measured>) -> serde_json::Value {
    let mut v = plan_json(p);
    v["measured_high_water"] = serde_json::json!(m.map(|m| m.high_water));
    v["measured_peak_rss"] = serde_json::json!(m.and_then(|m| m.peak_rss));
    v["kernels"] = serde_json::json!(semradiff_runtime::kernels::kernel_set().name());
    v["kernels_line"] = serde_json::json!(super::kernels_line());
    v
}
