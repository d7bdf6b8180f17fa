//! Subcommands of the `semradiff` binary (one module each) and the top-level
//! command line.

pub mod backbone_run;
pub mod dataset_check;
pub mod demo;
pub mod eval;
pub mod export;
pub mod init_model;
pub mod mem;
pub mod preprocess;
pub mod profile;
pub mod quant_check;
pub mod render;
pub mod run;
pub mod simulate;

use clap::{Parser, Subcommand};

/// Exit codes of `semradiff` (README, "Exit codes").
pub mod exit_code {
    /// Success (a gate or check that ran and passed included).
    pub const SUCCESS: u8 = 0;
    /// An error: bad input, an unreadable or unwritable file, a refused
    /// output path, an internal failure.
    pub const ERROR: u8 = 1;
    /// A usage error: unknown flag, missing or malformed argument (clap).
    pub const USAGE: u8 = 2;
    /// A gate or check ran to completion and failed: `quant-check` thresholds,
    /// `dataset check` problems.
    pub const GATE_FAILED: u8 = 3;
}

/// A gate or check that ran to completion and failed: exits with
/// [`exit_code::GATE_FAILED`], so scripts tell it apart from an error.
#[derive(Debug)]
pub struct GateFailure(pub String);

impl std::fmt::Display for GateFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for GateFailure {}

/// The exit code of a command's error: [`exit_code::GATE_FAILED`] for a
/// [`GateFailure`] (with or without added context), else [`exit_code::ERROR`].
pub fn exit_code_of(e: &anyhow::Error) -> u8 {
    if e.downcast_ref::<GateFailure>().is_some() {
        exit_code::GATE_FAILED
    } else {
        exit_code::ERROR
    }
}

/// Most worker threads a command accepts (the runtime's `MAX_THREADS`).
pub const MAX_THREADS: usize = semradiff_runtime::ptv3::config::MAX_THREADS;

/// The default `--threads` of every command that runs work: the available
/// cores, at most 16 (results are identical for any thread count).
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 16)
}

/// `N thread` / `N threads`.
pub fn threads_label(n: usize) -> String {
    format!("{n} thread{}", if n == 1 { "" } else { "s" })
}

/// `--threads`: an integer in `1..=MAX_THREADS`.
pub fn threads_arg(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        _ => Err(format!("expected a thread count in 1..={MAX_THREADS}, got `{s}`")),
    }
}

/// `--threads` of the commands that spawn a thread per chunk (`simulate`):
/// an integer in `1..=16`.
pub fn few_threads_arg(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=16).contains(&n) => Ok(n),
        _ => Err(format!("expected a thread count in 1..=16, got `{s}`")),
    }
}

/// Which Stage II network `sampler` runs on `cfg` (docs/model-format.md,
/// "Samplers and networks"): `cd` the student, `edm:N` the EDM teacher, or
/// with `--edm-on-student` the student under EDM preconditioning, which is
/// then said on stderr (`what` names the run, e.g. `--model M`). A model
/// without a teacher refuses `edm:N` without the flag.
pub fn stage2_network(
    cfg: &semradiff_runtime::semradiff::model::ModelConfig,
    sampler: &semradiff_runtime::semradiff::sampler::SamplerKind,
    edm_on_student: bool,
    what: &str,
) -> anyhow::Result<semradiff_runtime::semradiff::model::Stage2Network> {
    use semradiff_runtime::semradiff::model::Stage2Network;
    use semradiff_runtime::semradiff::sampler::SamplerKind;
    let is_edm = matches!(sampler, SamplerKind::EdmHeun { .. });
    if is_edm && cfg.networks.teacher.is_none() && !edm_on_student {
        anyhow::bail!(
            "{sampler} runs the model's EDM teacher, and {what} has none (no `teacher.*` tensors, no \
             `stage2_networks.teacher`); pass --edm-on-student to run the distilled student with EDM \
             preconditioning instead (not the paper's EDM baseline)"
        );
    }
    let (network, precond) = cfg.stage2_network_for(sampler, edm_on_student)?;
    if is_edm && network == Stage2Network::Student {
        eprintln!(
            "note: {sampler} on {what} runs the distilled student (`stage2.*`) with {} preconditioning \
             (--edm-on-student), not an EDM teacher",
            precond.name()
        );
    }
    Ok(network)
}

/// A finite number (thresholds: NaN or infinity would disable a gate).
pub fn finite_arg(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!("expected a finite number, got `{s}`")),
    }
}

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
    /// Dataset tools (`dataset check DIR`, `dataset build DIR --out DIR`, `dataset export --data DIR --out DIR`).
    Dataset(dataset_check::DatasetArgs),
    /// PNG views of dataset frames (ground truth, cube, CFAR).
    Render(render::RenderArgs),
    /// Run a PTv3 checkpoint on one point cloud and write every stage's output.
    BackboneRun(backbone_run::BackboneRunArgs),
    /// A complete random model (both stages) with its configuration, before training.
    InitModel(init_model::InitModelArgs),
    /// Run a model on a sequence: per-frame semantic point clouds (PLY, PCD) and timings.
    Run(run::RunArgs),
    /// Memory footprint of a model on a sensor (arena plan by phase; --measure).
    Mem(mem::MemArgs),
    /// Model safetensors -> weight blob (f32, f16 or int8; BatchNorm folded).
    Export(export::ExportArgs),
    /// Accuracy of an exported (f16 / int8) model against f32 on a sequence.
    QuantCheck(quant_check::QuantCheckArgs),
    /// The paper's metric table (CFAR, Stage I, Sem-RaDiff one-step / int8 / EDM) on a sequence.
    Eval(eval::EvalArgs),
    /// Per-stage latency (p50 / p95), FLOPs, fraction of this machine's GEMM peak, arena and RSS, per precision x threads.
    Profile(profile::ProfileArgs),
    /// Quick start: simulate a held-out sequence, run the bundled model, print CFAR vs Sem-RaDiff, write renders.
    Demo(demo::DemoArgs),
}

/// Runs a parsed command line.
pub fn run(cli: &Cli) -> anyhow::Result<()> {
    limit_kernels_from_env()?;
    match &cli.command {
        Command::Preprocess(args) => preprocess::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Dataset(args) => dataset_check::run(args),
        Command::Render(args) => render::run(args),
        Command::BackboneRun(args) => backbone_run::run(args),
        Command::InitModel(args) => init_model::run(args),
        Command::Run(args) => run::run(args),
        Command::Mem(args) => mem::run(args),
        Command::Export(args) => export::run(args),
        Command::QuantCheck(args) => quant_check::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Profile(args) => profile::run(args),
    }
}

/// The environment variable that caps the compute kernels of a command
/// (`generic`, `avx2`, `avx512`, `neon`): e.g. `SEMRADIFF_ISA=avx2` runs the
/// AVX2 kernels on an AVX-512 machine, `generic` the portable ones.
pub const ISA_ENV: &str = "SEMRADIFF_ISA";

/// The kernel set the runtime's kernel table chose for this process (after
/// [`ISA_ENV`]) and the CPU features its probe saw, as one line:
/// `kernels: avx2 (cpu: avx2 fma f16c popcnt)`; `cpu: none` when the probe
/// found no feature the table uses. `semradiff --version` and `mem` print it.
pub fn kernels_line() -> String {
    use semradiff_runtime::kernels::{self, cpu};
    let found = cpu::features();
    let names: Vec<&str> = cpu::Features::NAMED.iter().filter(|(f, _)| found.has(*f)).map(|(_, n)| *n).collect();
    let cpu = if names.is_empty() { "none".to_string() } else { names.join(" ") };
    format!("kernels: {} (cpu: {cpu})", kernels::kernel_set().name())
}

/// The `--version` text: the package version, then [`kernels_line`] on the
/// next line (clap prints `semradiff <this>`).
pub fn version_text() -> String {
    format!("{}\n{}", env!("CARGO_PKG_VERSION"), kernels_line())
}

/// Applies [`ISA_ENV`] when set: an unknown name, or kernels this CPU (or
/// build) cannot run, is an error rather than a silent fallback.
pub fn limit_kernels_from_env() -> anyhow::Result<()> {
    use semradiff_runtime::kernels::{self, Isa};
    let Some(raw) = std::env::var_os(ISA_ENV) else { return Ok(()) };
    let name = raw.to_string_lossy();
    let want = Isa::from_name(name.trim()).ok_or_else(|| {
        anyhow::anyhow!("{ISA_ENV}={name}: unknown kernel set (expected generic, avx2, avx512 or neon)")
    })?;
    kernels::limit_isa(Some(want));
    let got = kernels::isa();
    if got != want {
        kernels::limit_isa(None);
        anyhow::bail!(
            "{ISA_ENV}={name}: this CPU does not run the {} kernels (its best: {})",
            want.name(),
            kernels::isa().name()
        );
    }
    Ok(())
}
