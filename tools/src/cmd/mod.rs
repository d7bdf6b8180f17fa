//! Subcommands of the `semradiff` binary (one module each) and the top-level
//! command line.

pub mod backbone_run;
pub mod dataset_check;
pub mod preprocess;
pub mod render;
pub mod simulate;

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
    /// Synthetic agricultural radar sequence (cubes, CFAR, LiDAR-like ground truth).
    Simulate(simulate::SimulateArgs),
    /// Dataset tools (`dataset check DIR`).
    Dataset(dataset_check::DatasetArgs),
    /// PNG views of dataset frames (ground truth, cube, CFAR).
    Render(render::RenderArgs),
    /// Run a PTv3 checkpoint on one point cloud and write every stage's output.
    BackboneRun(backbone_run::BackboneRunArgs),
}

/// Runs a parsed command line.
pub fn run(cli: &Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Preprocess(args) => preprocess::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Dataset(args) => dataset_check::run(args),
        Command::Render(args) => render::run(args),
        Command::BackboneRun(args) => backbone_run::run(args),
    }
}
