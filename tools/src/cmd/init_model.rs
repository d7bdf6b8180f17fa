//! `semradiff init-model`: a complete random model (both stages, heads,
//! sigma embedding) with realistic fan-in scaled weights and non-trivial
//! BatchNorm statistics (tools/reference/GENERATED_WEIGHTS.md, full tensor
//! names), its configuration in the safetensors metadata — so `run`, `mem`,
//! `export` and `quant-check` can be tried before a trained model exists.

use crate::model_io::config::METADATA_KEY;
use crate::model_io::file::write_safetensors;
use crate::model_io::generated::GeneratedWeights;
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::semradiff::model::ModelConfig;
use std::path::PathBuf;

/// Arguments of `semradiff init-model`.
#[derive(Debug, Args)]
pub struct InitModelArgs {
    /// Model preset (tiny: tiny sensor; ours-m / ours-l: paper sensor).
    #[arg(long, value_parser = ["tiny", "ours-m", "ours-l"])]
    pub preset: String,
    /// Weight seed (GENERATED_WEIGHTS.md).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Output model file (f32 safetensors).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub out: PathBuf,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
}

/// Runs the command.
pub fn run(a: &InitModelArgs) -> Result<()> {
    crate::io::out_dir::check_file_out(&a.out).context("--out")?;
    if a.out.exists() && !a.force {
        bail!("{} exists (use --force to replace it)", a.out.display());
    }
    let cfg = ModelConfig::preset(&a.preset).context("unknown preset")?;
    let gen = GeneratedWeights::for_model(&cfg, a.seed)?;
    let mut tensors = Vec::new();
    let mut params = [0usize; 2];
    for (name, shape) in gen.shapes() {
        let mut v = vec![0.0f32; shape.iter().product()];
        gen.read(name, &mut v)?;
        if !name.ends_with(".running_mean") && !name.ends_with(".running_var") {
            params[usize::from(name.starts_with("stage2."))] += v.len();
        }
        tensors.push((name.to_string(), shape.to_vec(), v));
    }
    let meta = [("semradiff.generated_seed", a.seed.to_string()), ("semradiff.tool", "semradiff init-model".into())];
    let bytes = write_safetensors(&a.out, &cfg, &a.preset, &meta, &tensors)?;
    println!(
        "{}: preset {}, seed {}, {} tensors, {:.2} M parameters (Stage I {:.2} M, Stage II {:.2} M), {:.1} MiB; configuration in metadata `{METADATA_KEY}`",
        a.out.display(),
        a.preset,
        a.seed,
        tensors.len(),
        (params[0] + params[1]) as f64 / 1e6,
        params[0] as f64 / 1e6,
        params[1] as f64 / 1e6,
        bytes as f64 / 1048576.0
    );
    Ok(())
}
