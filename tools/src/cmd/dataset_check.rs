//! `semradiff dataset check DIR`: validates a sequence directory (see
//! `docs/dataset.md`) and prints statistics: LiDAR points per class, the
//! cube's noise floor, SNR at the ground-truth points per class, and the CFAR
//! detections' precision / recall against the ground truth at 0.25 m and
//! 0.5 m (the paper's metric definitions, plus the conventional recall).
//! Exits with code 3 ([`super::exit_code::GATE_FAILED`]) when any check
//! fails, a frame file that cannot be read (missing, not a regular file,
//! over its size limit) included: that is a problem of the dataset, listed
//! with the others. 1 when the check cannot start: the directory or its
//! `sequence.json` cannot be read. `semradiff dataset build` writes
//! the training samples (`crate::dataset::build`), `semradiff dataset
//! export` the cubes (`.npy`) and poses (TUM) `semradiff preprocess` takes
//! (`crate::dataset::export`).

use crate::dataset::check;
use anyhow::{Context, Result};
use std::path::PathBuf;

/// `semradiff dataset ...`.
#[derive(Debug, clap::Args)]
pub struct DatasetArgs {
    /// The dataset subcommand.
    #[command(subcommand)]
    pub command: DatasetCommand,
}

/// Dataset subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Validate a sequence directory and print its statistics.
    Check(CheckArgs),
    /// Training samples: Stage I input and training targets per frame (docs/dataset.md).
    Build(BuildArgs),
    /// Cubes (NNNNNN.npy) and poses (poses.tum) as `semradiff preprocess` takes them.
    Export(ExportArgs),
}

/// Arguments of `semradiff dataset check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// Sequence directory.
    pub dir: PathBuf,
    /// Only validate (skip SNR and CFAR statistics).
    #[arg(long)]
    pub quick: bool,
    /// Also write the report as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Arguments of `semradiff dataset build`.
#[derive(Debug, clap::Args)]
pub struct BuildArgs {
    /// Sequence directory (`semradiff simulate` format).
    pub dir: PathBuf,
    /// Output directory: `NNNNNN.safetensors` per frame and `build.json`.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Pre-processing configuration (`paper`, `tiny` or a `--sensor FILE.json`
    /// of `semradiff preprocess`, e.g. a model's `preprocess` section); its
    /// sensor and grid must be the sequence's. Default: the sequence's `config`.
    #[arg(long, value_name = "CONFIG")]
    pub config: Option<String>,
    /// Kernel edge (odd) of the structural blur and the semantic dilation.
    #[arg(long, default_value_t = 3)]
    pub kernel: usize,
    /// Standard deviation of the structural blur, voxels.
    #[arg(long, default_value_t = 1.0)]
    pub sigma: f32,
    /// Do not copy the LiDAR points into the samples.
    #[arg(long)]
    pub no_lidar: bool,
    /// Pre-processing worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
    /// Replace a non-empty --out.
    #[arg(long)]
    pub force: bool,
    /// Print one line per frame.
    #[arg(long)]
    pub verbose: bool,
}

/// Arguments of `semradiff dataset export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Sequence directory (`semradiff simulate` format).
    #[arg(long, value_name = "SEQDIR")]
    pub data: PathBuf,
    /// Output directory: `NNNNNN.npy` per frame, `poses.tum`, `sensor.json`, `export.json`.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Only the first N frames.
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Replace a non-empty --out.
    #[arg(long)]
    pub force: bool,
}

/// Runs `semradiff dataset ...`.
pub fn run(args: &DatasetArgs) -> Result<()> {
    match &args.command {
        DatasetCommand::Check(a) => run_check(a),
        DatasetCommand::Build(a) => run_build(a),
        DatasetCommand::Export(a) => run_export(a),
    }
}

fn run_check(args: &CheckArgs) -> Result<()> {
    if let Some(out) = &args.json {
        crate::io::out_dir::refuse_inputs("--json", out, &[&args.dir])?;
        crate::io::out_dir::check_file_out(out).context("--json")?;
    }
    let rep = check::check(&args.dir, !args.quick)?;
    print!("{}", check::format_report(&rep, &args.dir));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rep)?;
        crate::io::out_dir::write_file_atomic(path, (text + "\n").as_bytes()).context("--json")?;
    }
    if !rep.errors.is_empty() {
        return Err(super::GateFailure(format!("{}: {} problem(s)", args.dir.display(), rep.errors.len())).into());
    }
    Ok(())
}

fn run_build(a: &BuildArgs) -> Result<()> {
    let params = crate::dataset::build::TargetParams { kernel: a.kernel, sigma: a.sigma };
    let config = match &a.config {
        Some(c) => Some(crate::io::sensor_json::load_preprocess_config(c).context("--config")?),
        None => None,
    };
    let opts = crate::dataset::build::BuildOptions {
        config: config.as_ref(),
        params: &params,
        lidar: !a.no_lidar,
        threads: a.threads,
        verbose: a.verbose,
    };
    let s = crate::dataset::build::build(&a.dir, &a.out, a.force, &opts)?;
    let m: usize = s.frames.iter().map(|f| f.m).sum();
    let occ: usize = s.frames.iter().map(|f| f.m_occupied).sum();
    println!(
        "{} frames, {m} voxels ({occ} with LiDAR), semantic targets per class {:?}; wrote {}",
        s.frames.len(),
        s.semantic_per_class,
        a.out.display()
    );
    Ok(())
}

fn run_export(a: &ExportArgs) -> Result<()> {
    let s = crate::dataset::export::export(&a.data, &a.out, a.frames, a.force)?;
    let [r, e, az] = s.cube.shape;
    println!(
        "{} frames ({r} x {e} x {az} float32 cubes), {}, {}; wrote {}",
        s.frames,
        s.poses,
        s.sensor,
        a.out.display()
    );
    Ok(())
}
