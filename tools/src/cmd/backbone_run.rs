//! `semradiff backbone-run`: run a user's PTv3 checkpoint on one point cloud
//! and write every stage's output, to compare against PyTorch.

use crate::ptv3_io::config_json;
use crate::ptv3_io::safetensors_source::SafetensorsSource;
use anyhow::{bail, ensure, Context, Result};
use clap::{Args, ValueEnum};
use safetensors::tensor::{Dtype, TensorView};
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::check_weights;
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision, Stage, Tap};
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
    // Every offending tensor, before anything runs.
    let mut issues = Vec::new();
    let counts = check_weights(&cfg, &weights, opts, None, &mut |i| {
        let show = |d: Option<semradiff_runtime::ptv3::weights::Dims>| d.map_or("-".to_string(), |d| d.to_string());
        issues.push(format!("  {:?} {} (expected {}, found {})", i.kind, i.name, show(i.expected), show(i.found)));
    })?;
    if !counts.is_clean() {
        bail!("{} does not match the configuration:\n{}", a.weights.display(), issues.join("\n"));
    }
    if let Some(bad) = crate::ptv3_io::first_non_finite(&weights) {
        bail!("{}: {bad}", a.weights.display());
    }
    // Input errors name the file and the tensor.
    let inp = a.input.display();
    let input = SafetensorsSource::open(&a.input).map_err(anyhow::Error::msg)?;
    let coords = input.i32_rows3("grid_coord").map_err(anyhow::Error::msg).with_context(|| format!("{inp}"))?;
    let (feat, shape) = input.f32s("feat").map_err(anyhow::Error::msg).with_context(|| format!("{inp}"))?;
    ensure!(!coords.is_empty(), "{inp}: `grid_coord` is empty");
    ensure!(
        shape == [coords.len(), cfg.in_channels],
        "{inp}: `feat` has shape {shape:?}, expected [{}, {}]",
        coords.len(),
        cfg.in_channels
    );
    if let Some(i) = feat.iter().position(|v| !v.is_finite()) {
        bail!("{inp}: tensor `feat` holds {} at flat index {i}", feat[i]);
    }
    ensure!(a.threads >= 1, "--threads must be at least 1");
    let limits = Limits { max_points: coords.len(), grid: None, threads: a.threads, precision: Precision::F32 };
    let plan = Backbone::plan(&cfg, &limits)?;
    let mut buf = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buf);
    let mut backbone = Backbone::new(&cfg, &limits, &weights, opts, &mut arena)?;
    let pool;
    let exec: &dyn Executor = if a.threads > 1 {
        pool = ThreadPool::new(a.threads)?;
        &pool
    } else {
        &Serial
    };
    let mut out = vec![0.0f32; coords.len() * cfg.out_channels()];
    let mut taps: BTreeMap<String, (Vec<u8>, Vec<u8>, usize, usize)> = BTreeMap::new();
    // The first stage whose output is not finite (overflowing inputs or
    // weights): reported instead of writing NaN tensors.
    let mut first_bad: Option<(String, usize)> = None;
    let forward = backbone.forward_with_taps(&coords, &feat, &mut out, exec, &mut |t: &Tap<'_>| {
        if first_bad.is_none() {
            if let Some(i) = t.feat.iter().position(|v| !v.is_finite()) {
                first_bad = Some((stage_key(t.stage), i));
            }
        }
        let f: Vec<u8> = t.feat.iter().flat_map(|v| v.to_le_bytes()).collect();
        let g: Vec<u8> = t.grid_coord.iter().flatten().flat_map(|&v| (v as i32).to_le_bytes()).collect();
        taps.insert(stage_key(t.stage), (f, g, t.grid_coord.len(), t.channels));
    });
    forward.with_context(|| format!("running on {inp}"))?;
    if let Some((stage, i)) = first_bad {
        bail!("stage `{stage}` output holds NaN or infinity at flat index {i}: the inputs or weights overflow f32");
    }
    let out_bytes: Vec<u8> = out.iter().flat_map(|v| v.to_le_bytes()).collect();
    let names: Vec<(String, String)> = taps.keys().map(|k| (format!("{k}.feat"), format!("{k}.grid_coord"))).collect();
    let mut tensors =
        vec![("feat".to_string(), TensorView::new(Dtype::F32, vec![coords.len(), cfg.out_channels()], &out_bytes)?)];
    for ((key, (f, g, rows, ch)), (fname, gname)) in taps.iter().zip(&names) {
        tensors.push((fname.clone(), TensorView::new(Dtype::F32, vec![*rows, *ch], f)?));
        if key != "embedding" {
            tensors.push((gname.clone(), TensorView::new(Dtype::I32, vec![*rows, 3], g)?));
        }
    }
    let bytes = safetensors::serialize(tensors, None)?;
    crate::io::out_dir::write_file_atomic(&a.out, &bytes)?;
    println!(
        "{} points -> {} x {} features; {} stages; arena {:.1} MiB; wrote {}",
        coords.len(),
        coords.len(),
        cfg.out_channels(),
        taps.len(),
        plan.bytes() as f64 / 1048576.0,
        a.out.display()
    );
    Ok(())
}
