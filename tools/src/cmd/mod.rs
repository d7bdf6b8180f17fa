//! Subcommands of the `semradiff` binary (one module each) and the top-level
//! command line.

pub mod preprocess;

use clap::{Parser, Subcommand};

/// `semradiff`: the Sem-RaDiff radar pipeline on files.
#[derive(Debug, Parser)]
#[command(name = "semradiff", version, about = "Sem-RaDiff radar perception on files", long_about = None)]
pub struct Cli {
    /// The subcommand.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Radar cubes + poses -> Stage I input (voxel index, [I_c, I_p]) per frame.
    Preprocess(preprocess::PreprocessArgs),
}

/// Runs a parsed command line.
pub fn run(cli: &Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Preprocess(args) => preprocess::run(args),
    }
}
