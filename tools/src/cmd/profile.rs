//! `semradiff profile`: the board engineer's command. Runs the whole
//! pipeline (a model file, or a preset with generated weights) on a
//! sequence or on synthetic frames, for every precision x thread count
//! asked, and prints per stage (PFA, CFAR, Stage I, Stage II, output) the
//! latency p50 / p95 over the frames, the FLOPs and effective GFLOP/s
//! (the `backbone` bench's count, [`crate::profile::flops`]), the fraction
//! of this machine's GEMM peak as the runtime's own kernels reach it
//! ([`crate::profile::peak`]), the arena by phase (= `semradiff mem`), the
//! weight bytes, the process's peak resident memory and the kernels the
//! dispatch chose.
//!
//! Only frames with a full ring (K frames accumulated) are profiled: a
//! sequence's first K - 1 frames, and K - 1 synthetic frames before the
//! requested ones, only fill it.

use crate::dataset::Sequence;
use crate::io::sensor_json;
use crate::model_io::file::explain_load_error;
use crate::model_io::generated::GeneratedWeights;
use crate::model_io::ModelFile;
use crate::profile::flops::{stage1_flops, stage2_eval_flops};
use crate::profile::peak::{PeakKind, PeakProblem, PEAK_K, PEAK_M, PEAK_N};
use crate::profile::{peak_rss, percentile, reset_peak_rss};
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::{Precision, Stage};
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits, Network};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Instant;

/// Arguments of `semradiff profile`.
#[derive(Debug, Args)]
pub struct ProfileArgs {
    /// A model file (safetensors or blob).
    #[arg(long, value_name = "MODEL", conflicts_with = "preset", required_unless_present = "preset")]
    pub model: Option<PathBuf>,
    /// A model preset with generated (random) weights instead of a file.
    #[arg(long, value_parser = ["tiny", "ours-m", "ours-l"])]
    pub preset: Option<String>,
    /// Sensor / grid (default: the model's own): paper, tiny or a sensor JSON file.
    #[arg(long, value_name = "paper|tiny|FILE.json")]
    pub sensor: Option<String>,
    /// A sequence directory to run on (its sensor must be the model's).
    #[arg(long, value_name = "SEQDIR", conflicts_with = "frames")]
    pub data: Option<PathBuf>,
    /// Synthetic frames to profile (after K - 1 that fill the ring); 8 by default.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Precisions, comma-separated (default: the model's own; f32 for a preset).
    #[arg(long, value_delimiter = ',', value_parser = ["f32", "f16", "int8", "int8-attn"])]
    pub precision: Vec<String>,
    /// Thread counts, comma-separated (default: 1 and the available cores).
    #[arg(long, value_delimiter = ',', value_parser = super::threads_arg)]
    pub threads: Vec<usize>,
    /// Sampler (default: the model's): cd, cd:N, edm:N (the model's EDM teacher).
    #[arg(long)]
    pub sampler: Option<String>,
    /// Run edm:N on the student with EDM preconditioning (a model without a teacher).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Noise seed (and the synthetic frames' and generated weights' seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Timed rounds of the GEMM peak problem per kernel and thread count (the best counts).
    #[arg(long, default_value_t = 5)]
    pub peak_rounds: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Nanoseconds since the first call.
fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// The stages a frame is split into, in pipeline order.
const STAGES: [&str; 5] = ["pfa", "cfar", "stage1", "stage2", "output"];

/// One profiled frame.
struct FrameSample {
    /// Milliseconds per [`STAGES`] entry.
    ms: [f64; 5],
    /// FLOPs of Stage I and of Stage II (all its network evaluations).
    flops: [f64; 2],
    counts: [usize; 4],
}

/// Where the frames come from.
enum Frames {
    Synthetic { count: usize },
    Sequence { seq: Box<Sequence>, path: PathBuf },
}

/// Runs the command.
pub fn run(a: &ProfileArgs) -> Result<()> {
    let (mut cfg, name, file) = match (&a.model, &a.preset) {
        (Some(p), _) => {
            let f = ModelFile::open(p)?;
            (f.config().clone(), p.display().to_string(), Some(f))
        }
        (None, Some(p)) => {
            (ModelConfig::preset(p).context("unknown preset")?, format!("generated weights (seed {})", a.seed), None)
        }
        (None, None) => bail!("give --model or --preset"),
    };
    if let Some(s) = &a.sensor {
        cfg.preprocess = sensor_json::load_preprocess_config(s)?;
        cfg.validate()?;
    }
    let preset = file.as_ref().map_or_else(|| a.preset.clone().unwrap_or_default(), |f| f.parsed.preset.clone());
    let frames = match &a.data {
        Some(p) => {
            let seq = Sequence::open_checked(p)?;
            let sc = seq.meta.preprocess();
            if sc.sensor != cfg.preprocess.sensor || sc.grid != cfg.preprocess.grid {
                bail!("{}: recorded with another sensor or grid than the model's (give --sensor)", p.display());
            }
            if seq.is_empty() {
                bail!("{}: no frames", p.display());
            }
            Frames::Sequence { seq: Box::new(seq), path: p.clone() }
        }
        None => Frames::Synthetic { count: a.frames.unwrap_or(8) },
    };
    if matches!(frames, Frames::Synthetic { count: 0 }) {
        bail!("--frames 0: nothing to profile");
    }
    let precisions = precisions(a, file.as_ref())?;
    let mut threads = a.threads.clone();
    if threads.is_empty() {
        threads = vec![1, super::default_threads()];
    }
    threads.dedup();
    let sampler = match &a.sampler {
        Some(s) => SamplerKind::parse(s, &cfg.sigma).with_context(|| format!("--sampler {s}"))?,
        None => cfg.sampler.clone(),
    };
    super::stage2_network(&cfg, &sampler, a.edm_on_student, "the profiled model")?;
    let generated;
    let src: &dyn WeightSource = match &file {
        Some(f) => f,
        None => {
            generated = GeneratedWeights::for_model(&cfg, a.seed)?;
            &generated
        }
    };

    // The GEMM peak per thread count, measured before the pipeline runs.
    let mut pools: BTreeMap<usize, ThreadPool> = BTreeMap::new();
    for &t in threads.iter().filter(|&&t| t > 1) {
        pools.insert(t, ThreadPool::new(t)?);
    }
    let exec_for = |t: usize| -> &dyn Executor { pools.get(&t).map_or(&Serial as &dyn Executor, |p| p) };
    let mut peaks = BTreeMap::new();
    {
        let problem = PeakProblem::new();
        for &t in &threads {
            let f32_peak = problem.peak_gflops(PeakKind::F32, exec_for(t), a.peak_rounds)?;
            let i8_peak = problem.peak_gflops(PeakKind::Int8, exec_for(t), a.peak_rounds)?;
            peaks.insert(t, [f32_peak, i8_peak]);
        }
    }

    let job =
        Job { cfg: &cfg, src, frames: &frames, sampler: &sampler, edm_on_student: a.edm_on_student, seed: a.seed };
    let mut runs = Vec::new();
    let mut profiled = 0;
    for &p in &precisions {
        for &t in &threads {
            let r = profile_one(&job, p, t, exec_for(t))
                .with_context(|| format!("{} weights, {}", p.name(), super::threads_label(t)))?;
            profiled = r.samples.len();
            runs.push(report(p, t, peaks[&t], r));
        }
    }
    let data = match &frames {
        Frames::Synthetic { .. } => json!({"kind": "synthetic", "seed": a.seed}),
        Frames::Sequence { path, .. } => json!({"kind": "sequence", "path": path.display().to_string()}),
    };
    let s = &cfg.preprocess.sensor;
    let out = json!({
        "tool": "semradiff profile",
        "version": env!("CARGO_PKG_VERSION"),
        "model": name,
        "preset": preset,
        "sensor": {
            "cube": [s.range.bins, s.elevation.bins, s.azimuth.bins],
            "grid": cfg.preprocess.grid.dims,
            "frames_accumulated": cfg.preprocess.frames,
            "q_percent": cfg.preprocess.q_percent,
            "max_voxels": cfg.max_voxels(),
        },
        "data": data,
        "frames_profiled": profiled,
        "sampler": sampler.to_string(),
        "seed": a.seed,
        "kernels": semradiff_runtime::kernels::kernel_set().name(),
        "kernels_line": super::kernels_line(),
        "build": build_json(),
        "gemm_peak": peaks.iter().map(|(t, [f, i])| json!({
            "threads": t, "f32_gflops": f, "int8_gflops": i, "shape_mnk": [PEAK_M, PEAK_N, PEAK_K],
        })).collect::<Vec<_>>(),
        "runs": runs,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_text(&out);
    }
    Ok(())
}

/// How this binary was compiled, for the reader of its timings: a build
/// with debug assertions (cargo's `dev` / `test` profiles, whose overflow
/// checks sit in every index computation of the kernels) ran the int8
/// GEMM at about 0.3x and the f32 one at about 0.5x of a `--release`
/// build on the AVX2 build machine (benches/README.md, "Release against
/// test profile"), so its
/// fractions of peak and precision ratios are not the machine's.
fn build_json() -> serde_json::Value {
    let debug = cfg!(debug_assertions);
    let warning = debug.then_some(
        "warning: this binary has debug assertions (a dev / test profile build): its timings are not \
         representative; build with `cargo build --release -p semradiff-tools` to profile",
    );
    json!({ "debug_assertions": debug, "warning": warning })
}

/// The precisions to profile: the flag's, or the model's own. A blob runs
/// only in its own precision (int8 also as int8-attn); f32 weights (a
/// safetensors file, a preset) run in any (quantized or rounded at load).
fn precisions(a: &ProfileArgs, file: Option<&ModelFile>) -> Result<Vec<Precision>> {
    let own = file.map_or(Precision::F32, ModelFile::precision);
    if a.precision.is_empty() {
        return Ok(vec![own]);
    }
    let mut out = Vec::new();
    for name in &a.precision {
        let p = match name.as_str() {
            "f16" => Precision::F16,
            "int8" => Precision::Int8,
            "int8-attn" => Precision::Int8Attention,
            _ => Precision::F32,
        };
        let ok = own == Precision::F32 || p == own || (own == Precision::Int8 && p == Precision::Int8Attention);
        if !ok {
            bail!(
                "--precision {name}: this model is a blob of {} weights and runs only in {}; profile its f32 safetensors for other precisions",
                own.name(),
                own.name()
            );
        }
        if !out.contains(&p) {
            out.push(p);
        }
    }
    Ok(out)
}

/// The measurements of one precision x thread count.
struct Measured {
    samples: Vec<FrameSample>,
    plan: semradiff_runtime::semradiff::pipeline::PipelinePlan,
    peak_rss: Option<usize>,
}

/// What every run of one `profile` call shares.
struct Job<'j> {
    cfg: &'j ModelConfig,
    src: &'j dyn WeightSource,
    frames: &'j Frames,
    sampler: &'j SamplerKind,
    edm_on_student: bool,
    seed: u64,
}

fn profile_one(job: &Job<'_>, precision: Precision, threads: usize, exec: &dyn Executor) -> Result<Measured> {
    let Job { cfg, src, frames, sampler, edm_on_student, seed } = *job;
    reset_peak_rss();
    let edm_steps = match sampler {
        SamplerKind::EdmHeun { steps } => *steps,
        _ => 1,
    };
    let limits = ModelLimits { max_voxels: cfg.max_voxels(), threads, max_edm_steps: edm_steps, precision };
    let plan = Pipeline::plan_breakdown(cfg, &limits)?;
    let mut buf = crate::io::arena_buffer(Pipeline::plan(cfg, &limits)?.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(cfg, &limits, src, &mut arena).map_err(|e| explain_load_error(e, cfg, src))?;
    let opts = InferOptions { seed, sampler: Some(sampler), clock: Some(now_ns), edm_on_student };
    let k = cfg.preprocess.frames;
    let (total, first_timed) = match frames {
        Frames::Synthetic { count } => (k - 1 + count, k - 1),
        Frames::Sequence { seq, .. } => (seq.len(), if seq.len() >= k { k - 1 } else { 0 }),
    };
    let bins = cfg.preprocess.sensor.bins();
    let mut levels: [Vec<Vec<[u32; 3]>>; 2] = [Vec::new(), Vec::new()];
    let mut samples = Vec::new();
    for i in 0..total {
        let (cube, pose) = match frames {
            Frames::Synthetic { .. } => (
                super::mem::synthetic_cube(bins, seed.wrapping_add(i as u64 + 1)),
                Pose::from_translation([0.5 * i as f64, 0.0, 0.0]),
            ),
            Frames::Sequence { seq, .. } => {
                let f = seq.frame_checked(i, false)?;
                (f.cube, *seq.pose(i).with_context(|| format!("frame {i}: no pose"))?)
            }
        };
        let (_, push) = pipe.push_frame_timed(&cube, &pose, exec, now_ns).with_context(|| format!("frame {i}"))?;
        for l in &mut levels {
            l.clear();
        }
        let stats = pipe
            .infer_with_taps(&opts, exec, &mut |t| {
                let (Stage::Encoder(s), net) = (t.tap.stage, t.network) else { return };
                let slot = match net {
                    Network::Stage1 => &mut levels[0],
                    Network::Stage2(0) => &mut levels[1],
                    Network::Stage2(_) => return,
                };
                if slot.len() <= s {
                    slot.resize(s + 1, Vec::new());
                }
                slot[s].clear();
                slot[s].extend_from_slice(t.tap.grid_coord);
            })
            .with_context(|| format!("frame {i}"))?;
        if i < first_timed {
            continue;
        }
        let ms = |t: u64| t as f64 / 1e6;
        let m = &stats.model;
        samples.push(FrameSample {
            ms: [
                ms(push.filter + stats.preprocess_ticks),
                ms(push.cfar),
                ms(m.stage1_ticks),
                ms(m.stage2_ticks),
                ms(m.output_ticks),
            ],
            flops: [
                stage1_flops(&cfg.stage1, cfg.classes, &levels[0]),
                m.evaluations as f64 * stage2_eval_flops(&cfg.stage2, cfg.classes, &levels[1]),
            ],
            counts: [m.m, m.l, m.n, m.evaluations],
        });
    }
    Ok(Measured { samples, plan, peak_rss: peak_rss() })
}

/// One run's JSON: latency percentiles, FLOPs, GFLOP/s and peak fractions
/// per stage, the arena by phase (`semradiff mem --json`'s fields).
fn report(p: Precision, threads: usize, peak: [f64; 2], r: Measured) -> Value {
    let n = r.samples.len().max(1) as f64;
    let int8 = matches!(p, Precision::Int8 | Precision::Int8Attention);
    let mut stages = Vec::new();
    for (j, name) in STAGES.iter().enumerate() {
        let ms: Vec<f64> = r.samples.iter().map(|s| s.ms[j]).collect();
        let total_ms: f64 = ms.iter().sum();
        let flops = match j {
            2 => Some(r.samples.iter().map(|s| s.flops[0]).sum::<f64>()),
            3 => Some(r.samples.iter().map(|s| s.flops[1]).sum::<f64>()),
            _ => None,
        };
        let gflops = flops.filter(|_| total_ms > 0.0).map(|f| f / (total_ms * 1e6));
        stages.push(json!({
            "stage": name,
            "p50_ms": percentile(&ms, 50.0),
            "p95_ms": percentile(&ms, 95.0),
            "mean_ms": total_ms / n,
            "gflop_per_frame": flops.map(|f| f / n / 1e9),
            "gflops": gflops,
            "fraction_of_f32_peak": gflops.map(|g| g / peak[0]),
            "fraction_of_int8_peak": gflops.filter(|_| int8).map(|g| g / peak[1]),
        }));
    }
    let frame_ms: Vec<f64> = r.samples.iter().map(|s| s.ms.iter().sum()).collect();
    let mean = |j: usize| r.samples.iter().map(|s| s.counts[j] as f64).sum::<f64>() / n;
    json!({
        "precision": p.name(),
        "threads": threads,
        "frames": r.samples.len(),
        "arena": super::mem::plan_json(&r.plan),
        "arena_bytes": r.plan.total(),
        "weight_bytes": r.plan.model.weights(),
        "peak_rss_bytes": r.peak_rss,
        "mean_voxels": {"m": mean(0), "l": mean(1), "n": mean(2)},
        "evaluations": mean(3),
        "stages": stages,
        "frame_ms": {
            "p50": percentile(&frame_ms, 50.0),
            "p95": percentile(&frame_ms, 95.0),
            "mean": frame_ms.iter().sum::<f64>() / n,
        },
    })
}

fn print_text(v: &Value) {
    let f = |x: &Value| x.as_f64().map_or("-".to_string(), |x| format!("{x:.2}"));
    let mib = |x: &Value| x.as_f64().map_or("n/a".to_string(), |x| format!("{:.1} MiB", x / 1048576.0));
    let s = &v["sensor"];
    println!(
        "semradiff profile: {} (preset {}), cube {}, grid {}, K = {}, q = {} %, M <= {}; {} frame(s) profiled ({}), sampler {}",
        v["model"].as_str().unwrap_or(""),
        v["preset"].as_str().unwrap_or(""),
        s["cube"],
        s["grid"],
        s["frames_accumulated"],
        s["q_percent"],
        s["max_voxels"],
        v["frames_profiled"],
        v["data"]["path"].as_str().unwrap_or("synthetic"),
        v["sampler"].as_str().unwrap_or("")
    );
    println!("{}", v["kernels_line"].as_str().unwrap_or(""));
    if let Some(w) = v["build"]["warning"].as_str() {
        println!("{w}");
    }
    for p in v["gemm_peak"].as_array().into_iter().flatten() {
        println!(
            "GEMM peak ({}, the runtime's kernels), {} thread(s): f32 {} GFLOP/s, int8 {} GFLOP/s",
            p["shape_mnk"],
            p["threads"],
            f(&p["f32_gflops"]),
            f(&p["int8_gflops"])
        );
    }
    for r in v["runs"].as_array().into_iter().flatten() {
        let a = &r["arena"];
        println!(
            "\n{} weights, {} thread(s): arena {} (weights {}; pre-processing {}, Stage I {}, Stage II {}, stage buffers {}, sampler {}, output {}), peak RSS {}",
            r["precision"].as_str().unwrap_or(""),
            r["threads"],
            mib(&r["arena_bytes"]),
            mib(&r["weight_bytes"]),
            mib(&a["preprocess"]),
            mib(&a["stage1"]["total"]),
            mib(&a["stage2"]["total"]),
            mib(&a["stage_buffers"]),
            mib(&a["sampler"]),
            mib(&a["output"]),
            mib(&r["peak_rss_bytes"])
        );
        println!(
            "  {} frames, mean M {:.0} L {:.0} N {:.0}, {} network evaluation(s) per frame",
            r["frames"],
            r["mean_voxels"]["m"].as_f64().unwrap_or(0.0),
            r["mean_voxels"]["l"].as_f64().unwrap_or(0.0),
            r["mean_voxels"]["n"].as_f64().unwrap_or(0.0),
            f(&r["evaluations"])
        );
        println!(
            "  {:<8}{:>10}{:>10}{:>10}{:>10}{:>12}{:>13}",
            "stage", "p50 ms", "p95 ms", "GFLOP", "GFLOP/s", "% f32 peak", "% int8 peak"
        );
        let pct = |x: &Value| x.as_f64().map_or("-".to_string(), |x| format!("{:.1}", 100.0 * x));
        for st in r["stages"].as_array().into_iter().flatten() {
            println!(
                "  {:<8}{:>10}{:>10}{:>10}{:>10}{:>12}{:>13}",
                st["stage"].as_str().unwrap_or(""),
                f(&st["p50_ms"]),
                f(&st["p95_ms"]),
                st["gflop_per_frame"].as_f64().map_or("-".to_string(), |x| format!("{x:.3}")),
                f(&st["gflops"]),
                pct(&st["fraction_of_f32_peak"]),
                pct(&st["fraction_of_int8_peak"])
            );
        }
        println!("  {:<8}{:>10}{:>10}", "frame", f(&r["frame_ms"]["p50"]), f(&r["frame_ms"]["p95"]));
    }
}
