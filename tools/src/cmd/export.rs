//! `semradiff export`: a model's safetensors state dicts -> a weight blob
//! (f32, f16 or int8 weights; BatchNorm folded where exact), with a
//! per-tensor table of shapes, dtypes, bytes and quantization errors.

use crate::model_io::config::{self, METADATA_KEY};
use crate::model_io::export::{export, ExportDtype, ExportOptions};
use crate::ptv3_io::safetensors_source::SafetensorsSource;
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

/// `--dtype`.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Dtype {
    /// f32 weights (as trained).
    F32,
    /// IEEE half weights, computed in f32.
    F16,
    /// Symmetric per-output-channel int8 weights.
    Int8,
}

/// Arguments of `semradiff export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Both stages' weights (f32 / f16 / bf16 safetensors).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub weights: PathBuf,
    /// Model configuration JSON (default: the `semradiff.model` metadata of --weights).
    #[arg(long, value_name = "MODEL.json")]
    pub config: Option<PathBuf>,
    /// Weight storage type.
    #[arg(long, value_enum)]
    pub dtype: Dtype,
    /// Output blob.
    #[arg(long, value_name = "MODEL.srb")]
    pub out: PathBuf,
    /// Key prefix of Stage I's state dict in --weights.
    #[arg(long, default_value = "stage1.")]
    pub stage1_prefix: String,
    /// Key prefix of Stage II's state dict in --weights.
    #[arg(long, default_value = "stage2.")]
    pub stage2_prefix: String,
    /// Key prefix of the EDM teacher's state dict in --weights (read when the
    /// configuration records a teacher).
    #[arg(long, default_value = "teacher.")]
    pub teacher_prefix: String,
    /// Keep BatchNorm separate (bit-identical f32 results to the safetensors file).
    #[arg(long)]
    pub no_fold_bn: bool,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print only the totals, not the per-tensor table.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs the command.
pub fn run(a: &ExportArgs) -> Result<()> {
    crate::io::out_dir::check_file_out(&a.out).context("--out")?;
    if a.out.exists() && !a.force {
        bail!("{} exists (use --force to replace it)", a.out.display());
    }
    let same = |p: &std::path::Path| a.out.canonicalize().ok().is_some_and(|o| p.canonicalize().is_ok_and(|p| p == o));
    if same(&a.weights) || a.config.as_deref().is_some_and(same) {
        bail!("--out {} is one of the inputs (even --force never replaces them)", a.out.display());
    }
    let src = SafetensorsSource::open(&a.weights).map_err(|e| anyhow!(e)).context("--weights")?;
    let parsed = match &a.config {
        Some(p) => {
            let text =
                crate::io::read_to_string_bounded(p, "a model configuration", crate::io::read_bounded::MAX_JSON_BYTES)?;
            config::parse(&text).map_err(|e| anyhow!("{}: {e}", p.display()))?
        }
        None => {
            let text = src.meta(METADATA_KEY).ok_or_else(|| {
                anyhow!(
                    "{} has no `{METADATA_KEY}` metadata; give the configuration with --config",
                    a.weights.display()
                )
            })?;
            config::parse(text).map_err(|e| anyhow!("{}: configuration: {e}", a.weights.display()))?
        }
    };
    let dtype = match a.dtype {
        Dtype::F32 => ExportDtype::F32,
        Dtype::F16 => ExportDtype::F16,
        Dtype::Int8 => ExportDtype::Int8,
    };
    let opts = ExportOptions {
        dtype,
        fold_batch_norm: !a.no_fold_bn,
        stage1_prefix: a.stage1_prefix.clone(),
        stage2_prefix: a.stage2_prefix.clone(),
        teacher_prefix: a.teacher_prefix.clone(),
        preset: parsed.preset.clone(),
    };
    let report = export(&src, &parsed.config, &opts).with_context(|| format!("exporting {}", a.weights.display()))?;
    crate::io::out_dir::write_file_atomic(&a.out, &report.blob)?;
    if !a.quiet {
        println!("{:<64} {:>22} {:>5} {:>10} {:>12}", "tensor", "shape", "dtype", "bytes", "max |err|");
        for t in &report.tensors {
            let shape = format!("{:?}", t.shape);
            println!("{:<64} {shape:>22} {:>5} {:>10} {:>12.3e}", t.name, t.dtype, t.bytes, t.max_abs_error);
        }
    }
    let mut by = std::collections::BTreeMap::<&str, (usize, usize)>::new();
    for t in &report.tensors {
        let e = by.entry(t.dtype).or_default();
        e.0 += 1;
        e.1 += t.bytes;
    }
    let parts: Vec<String> =
        by.iter().map(|(d, (n, b))| format!("{n} {d} ({:.2} MiB)", *b as f64 / 1048576.0)).collect();
    let worst = report.tensors.iter().max_by(|x, y| x.max_abs_error.total_cmp(&y.max_abs_error));
    println!(
        "{} tensors: {}; BatchNorm folded: {} fully, {} partly ({} channels kept behind the pooling max); blob {:.2} MiB -> {}",
        report.tensors.len(),
        parts.join(", "),
        report.folded[0],
        report.folded[1],
        report.unfolded_channels,
        report.blob.len() as f64 / 1048576.0,
        a.out.display()
    );
    if let Some(w) = worst.filter(|w| w.max_abs_error > 0.0) {
        println!("largest quantization error: {:.3e} in {}", w.max_abs_error, w.name);
    }
    Ok(())
}
