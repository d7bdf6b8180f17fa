//! `semradiff backbone-run`: run a user's PTv3 checkpoint on one point cloud
//! and write every stage's output, to compare against PyTorch.

use crate::ptv3_io::config_json;
use crate::ptv3_io::safetensors_source::SafetensorsSource;
use anyhow::{bail, ensure, Context, Result};
use clap::{Args, ValueEnum};
use safetensors::tensor::{Dtype, TensorView};
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::{check_weights, WeightSource};
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision, Ptv3Config, Stage, Tap};
use semradiff_runtime::sparse::subm_conv::ConvLayout;
use semradiff_runtime::Arena;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Checkpoint conv weight layout.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Layout {
    /// spconv 2.x `[out, k, k, k, in]`.
    Spconv2,
    /// spconv 1.x `[k, k, k, in, out]`.
    Spconv1,
}

/// Arguments of `semradiff backbone-run`.
#[derive(Debug, Args)]
pub struct BackboneRunArgs {
    /// Pointcept constructor kwargs as JSON (see docs/backbone-run.md).
    #[arg(long, value_name = "PTV3.json")]
    pub config: PathBuf,
    /// The state dict as safetensors (F32, F16 or BF16 tensors).
    #[arg(long, value_name = "W.safetensors")]
    pub weights: PathBuf,
    /// Key prefix of the backbone in the state dict (e.g. `backbone.`, `module.backbone.`).
    #[arg(long, default_value = "")]
    pub prefix: String,
    /// Input: `grid_coord` (int32 N x 3, distinct, >= 0) and `feat` (f32 N x in_channels).
    #[arg(long, value_name = "IN.safetensors")]
    pub input: PathBuf,
    /// Output safetensors (see docs/backbone-run.md for its tensors).
    #[arg(long, value_name = "OUT.safetensors")]
    pub out: PathBuf,
    /// Conv weight layout when the shape cannot tell (default: detect).
    #[arg(long)]
    pub conv_layout: Option<Layout>,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
}

fn stage_key(stage: Stage) -> String {
    match stage {
        Stage::Embedding => "embedding".into(),
        Stage::Encoder(s) => format!("enc{s}"),
        Stage::Decoder(s) => format!("dec{s}"),
    }
}

/// One stage's output of [`forward`].
#[derive(Clone, Debug, PartialEq)]
pub struct StageOutput {
    /// `rows x channels` features, row-major.
    pub feat: Vec<f32>,
    /// `rows` voxel coordinates of the level (pooled: `coord >> shift`).
    pub grid_coord: Vec<[i32; 3]>,
    /// Rows (points at this level).
    pub rows: usize,
    /// Feature width.
    pub channels: usize,
}

/// What [`forward`] returns: the final features and every stage's output.
#[derive(Clone, Debug, PartialEq)]
pub struct BackboneOutput {
    /// `N x channels` output features, in input row order.
    pub feat: Vec<f32>,
    /// Output feature width (`dec_channels[0]`).
    pub channels: usize,
    /// Every stage by key (`embedding`, `enc0`.., `dec0`..), as `backbone-run` writes them.
    pub stages: BTreeMap<String, StageOutput>,
    /// Arena bytes the forward was planned with.
    pub arena_bytes: usize,
}

/// Checks every tensor of `weights` against `cfg` (all mismatches in one
/// error, one line each) and that every weight is finite (naming the
/// tensor and flat index). [`forward`] runs it first.
pub fn check_backbone_weights(cfg: &Ptv3Config, weights: &dyn WeightSource, opts: LoadOptions<'_>) -> Result<()> {
    let mut issues = Vec::new();
    let counts = check_weights(cfg, weights, opts, None, &mut |i| {
        let show = |d: Option<semradiff_runtime::ptv3::weights::Dims>| d.map_or("-".to_string(), |d| d.to_string());
        issues.push(format!("  {:?} {} (expected {}, found {})", i.kind, i.name, show(i.expected), show(i.found)));
    })?;
    if !counts.is_clean() {
        bail!("the weights do not match the configuration:\n{}", issues.join("\n"));
    }
    if let Some(bad) = crate::ptv3_io::first_non_finite(weights) {
        bail!("{bad}");
    }
    Ok(())
}

/// Runs a PTv3 checkpoint on one point cloud: `coords` (N voxel
/// coordinates, distinct, >= 0) and `feat` (`N x cfg.in_channels` f32,
/// row-major; `feat_shape` its shape as given, checked). Checks every
/// tensor against the configuration first (all mismatches in one error),
/// refuses non-finite weights or inputs naming the tensor and index, and
/// an output that overflows f32 naming the stage. `threads` workers
/// (bit-identical for any count), weights in `precision`.
/// `backbone-run` and the Python package call it.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    cfg: &Ptv3Config,
    weights: &dyn WeightSource,
    opts: LoadOptions<'_>,
    coords: &[[i32; 3]],
    feat: &[f32],
    feat_shape: &[usize],
    threads: usize,
    precision: Precision,
) -> Result<BackboneOutput> {
    check_backbone_weights(cfg, weights, opts)?;
    ensure!(!coords.is_empty(), "`grid_coord` is empty");
    ensure!(
        feat_shape == [coords.len(), cfg.in_channels],
        "`feat` has shape {feat_shape:?}, expected [{}, {}]",
        coords.len(),
        cfg.in_channels
    );
    if let Some(i) = feat.iter().position(|v| !v.is_finite()) {
        bail!("tensor `feat` holds {} at flat index {i}", feat[i]);
    }
    ensure!((1..=super::MAX_THREADS).contains(&threads), "threads must be in 1..={}", super::MAX_THREADS);
    let limits = Limits { max_points: coords.len(), grid: None, threads, precision };
    let plan = Backbone::plan(cfg, &limits)?;
    let mut buf = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buf);
    let mut backbone = Backbone::new(cfg, &limits, weights, opts, &mut arena)?;
    let pool;
    let exec: &dyn Executor = if threads > 1 {
        pool = ThreadPool::new(threads)?;
        &pool
    } else {
        &Serial
    };
    let mut out = vec![0.0f32; coords.len() * cfg.out_channels()];
    let mut stages = BTreeMap::new();
    // The first stage whose output is not finite (overflowing inputs or
    // weights): reported instead of returning NaN tensors.
    let mut first_bad: Option<(String, usize)> = None;
    backbone.forward_with_taps(coords, feat, &mut out, exec, &mut |t: &Tap<'_>| {
        if first_bad.is_none() {
            if let Some(i) = t.feat.iter().position(|v| !v.is_finite()) {
                first_bad = Some((stage_key(t.stage), i));
            }
        }
        let grid_coord = t.grid_coord.iter().map(|c| c.map(|v| v as i32)).collect();
        let stage = StageOutput { feat: t.feat.to_vec(), grid_coord, rows: t.grid_coord.len(), channels: t.channels };
        stages.insert(stage_key(t.stage), stage);
    })?;
    if let Some((stage, i)) = first_bad {
        bail!("stage `{stage}` output holds NaN or infinity at flat index {i}: the inputs or weights overflow f32");
    }
    Ok(BackboneOutput { feat: out, channels: cfg.out_channels(), stages, arena_bytes: plan.bytes() })
}

/// Runs the command.
pub fn run(a: &BackboneRunArgs) -> Result<()> {
    crate::io::out_dir::refuse_inputs("--out", &a.out, &[&a.config, &a.weights, &a.input])?;
    crate::io::out_dir::check_file_out(&a.out).context("--out")?;
    let text = crate::io::read_to_string_bounded(
        &a.config,
        "a PTv3 JSON configuration",
        crate::io::read_bounded::MAX_JSON_BYTES,
    )?;
    let cfg =
        config_json::parse(&text).map_err(anyhow::Error::msg).with_context(|| format!("{}", a.config.display()))?;
    let weights = SafetensorsSource::open(&a.weights).map_err(anyhow::Error::msg)?;
    let opts = LoadOptions {
        prefix: &a.prefix,
        conv_layout: a.conv_layout.map(|l| match l {
            Layout::Spconv2 => ConvLayout::Spconv2,
            Layout::Spconv1 => ConvLayout::Spconv1,
        }),
    };
    // Every offending tensor, before anything runs, naming the weights file.
    check_backbone_weights(&cfg, &weights, opts).with_context(|| format!("{}", a.weights.display()))?;
    // Input errors name the file and the tensor.
    let inp = a.input.display();
    let input = SafetensorsSource::open(&a.input).map_err(anyhow::Error::msg)?;
    let coords = input.i32_rows3("grid_coord").map_err(anyhow::Error::msg).with_context(|| format!("{inp}"))?;
    let (feat, shape) = input.f32s("feat").map_err(anyhow::Error::msg).with_context(|| format!("{inp}"))?;
    let r = forward(&cfg, &weights, opts, &coords, &feat, &shape, a.threads, Precision::F32)
        .with_context(|| format!("running on {inp}"))?;
    let out_bytes: Vec<u8> = r.feat.iter().flat_map(|v| v.to_le_bytes()).collect();
    let n = out_bytes.len() / 4 / r.channels;
    let taps: Vec<(String, Vec<u8>, Vec<u8>, &StageOutput)> = r
        .stages
        .iter()
        .map(|(k, s)| {
            let f = s.feat.iter().flat_map(|v| v.to_le_bytes()).collect();
            let g = s.grid_coord.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
            (k.clone(), f, g, s)
        })
        .collect();
    let names: Vec<(String, String)> =
        taps.iter().map(|(k, ..)| (format!("{k}.feat"), format!("{k}.grid_coord"))).collect();
    let mut tensors = vec![("feat".to_string(), TensorView::new(Dtype::F32, vec![n, r.channels], &out_bytes)?)];
    for ((key, f, g, s), (fname, gname)) in taps.iter().zip(&names) {
        tensors.push((fname.clone(), TensorView::new(Dtype::F32, vec![s.rows, s.channels], f)?));
        if key != "embedding" {
            tensors.push((gname.clone(), TensorView::new(Dtype::I32, vec![s.rows, 3], g)?));
        }
    }
    let bytes = safetensors::serialize(tensors, None)?;
    crate::io::out_dir::write_file_atomic(&a.out, &bytes)?;
    println!(
        "{n} points -> {n} x {} features; {} stages; arena {:.1} MiB; wrote {}",
        r.channels,
        taps.len(),
        r.arena_bytes as f64 / 1048576.0,
        a.out.display()
    );
    Ok(())
}
