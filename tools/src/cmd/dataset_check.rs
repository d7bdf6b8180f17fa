//! `semradiff dataset check DIR`: validates a sequence directory (see
//! `docs/dataset.md`) and prints statistics: LiDAR points per class, the
//! cube's noise floor, SNR at the ground-truth points per class, and the CFAR
//! detections' precision / recall against the ground truth at 0.25 m and
//! 0.5 m (the paper's metric definitions, plus the conventional recall).
//! Exits with an error when any check fails.

use crate::dataset::check;
use anyhow::{bail, Context, Result};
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

/// Runs `semradiff dataset ...`.
pub fn run(args: &DatasetArgs) -> Result<()> {
    match &args.command {
        DatasetCommand::Check(a) => run_check(a),
    }
}

fn run_check(args: &CheckArgs) -> Result<()> {
    let rep = check::check(&args.dir, !args.quick)?;
    print!("{}", check::format_report(&rep, &args.dir));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rep)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    if !rep.errors.is_empty() {
        bail!("{}: {} problem(s)", args.dir.display(), rep.errors.len());
    }
    Ok(())
}
