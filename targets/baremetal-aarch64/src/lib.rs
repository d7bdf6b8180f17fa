//! `semradiff-baremetal-aarch64`: the code the firmware and its host twin share.
//!
//! Everything that decides the output lives here, so that the bare-metal
//! build (`src/main.rs`, `aarch64-unknown-none` under QEMU) and the host
//! build (`src/bin/host.rs`, x86_64 with std) run the same code on the same
//! bytes:
//!
//! - [`BlobWeights`] (`semradiff_quant::blob`, the one blob adapter, also
//!   behind `semradiff run`): the runtime's `WeightSource` over a zero-copy
//!   [`Blob`] (f32 as is, f16 widened exactly, int8 codes and scales as
//!   stored);
//! - [`run`]: checks the blob, plans and carves the arena for the blob's
//!   precision ([`precision_of`]: an int8 blob on the int8 kernels, an f16
//!   blob on the f16-weight kernels, the rule `semradiff run` uses), loads both
//!   stages, pushes the K frames, infers once (one-step consistency, seed 1,
//!   [`Serial`]) and returns a [`Report`];
//! - [`Report::write`]: the lines both builds print, the `digest` line first
//!   (N, points per class, 64-bit FNV-1a over the points).
//!
//! The model configuration is [`ModelConfig::preset`]`("tiny")`; the blob's
//! JSON header is not parsed (no JSON parser on bare metal), only checked to
//! name that preset (see [`check_config`]).
#![no_std]
#![deny(unsafe_code)]
#![warn(missing_docs)]

use core::fmt;

pub use semradiff_quant::blob::{precision_of, BlobWeights};
use semradiff_quant::blob::{preset_of, Blob, BlobError};
use semradiff_runtime::kernels::Serial;
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits, SemanticPoint};
use semradiff_runtime::semradiff::pipeline::{Pipeline, PipelinePlan, PipelineStats};
use semradiff_runtime::Arena;

/// The model preset the firmware is built for.
pub const PRESET: &str = "tiny";
/// Noise seed of the inference (Stage II's `z`).
pub const SEED: u64 = 1;
/// Classes reported per point count (1 ground, 2 tree, 3 pole, 4 wire).
pub const CLASSES: usize = 5;
/// Values per pose in the assets: `tx ty tz qx qy qz qw` (TUM order, f64).
pub const POSE_VALUES: usize = 7;

/// What can go wrong before or during the run.
#[derive(Clone, Copy, Debug)]
pub enum FwError {
    /// The weight blob was refused by its reader.
    Blob(BlobError),
    /// The blob's configuration does not name the preset the firmware runs.
    WrongPreset,
    /// The static arena is smaller than the plan.
    ArenaTooSmall {
        /// Bytes of the caller's buffer.
        have: usize,
        /// Bytes `Pipeline::arena_bytes` asks for.
        need: usize,
    },
    /// The arena does not start at a 64-byte boundary (the plan assumes it).
    ArenaMisaligned,
    /// The frame assets do not have the sizes the configuration implies.
    BadAssets(&'static str),
    /// The runtime refused something (configuration, weights, frame, arena).
    Runtime(semradiff_runtime::Error),
}

impl From<semradiff_runtime::Error> for FwError {
    fn from(e: semradiff_runtime::Error) -> Self {
        FwError::Runtime(e)
    }
}

impl From<BlobError> for FwError {
    fn from(e: BlobError) -> Self {
        FwError::Blob(e)
    }
}

impl fmt::Display for FwError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FwError::Blob(e) => write!(f, "weight blob: {e}"),
            FwError::WrongPreset => {
                write!(f, "the blob's configuration does not contain \"preset\":\"{PRESET}\" (this firmware runs the {PRESET} preset)")
            }
            FwError::ArenaTooSmall { have, need } => write!(
                f,
                "static arena too small: {have} bytes, Pipeline::arena_bytes needs {need}; \
                 regenerate the assets (make-assets.sh) and rebuild"
            ),
            FwError::ArenaMisaligned => write!(f, "the arena must start at a 64-byte aligned address"),
            FwError::BadAssets(what) => write!(f, "assets: {what}"),
            FwError::Runtime(e) => write!(f, "runtime: {e}"),
        }
    }
}

/// The precision of the blob in `bytes` (parsed and checked).
pub fn blob_precision(bytes: &[u8]) -> Result<Precision, FwError> {
    Ok(BlobWeights::new(Blob::parse(bytes)?).precision())
}

/// The configuration and arena limits the firmware runs with: the `tiny`
/// preset, M voxels, one worker, one-step sampling (no EDM schedule, so the
/// sampler part of the arena is planned for a single step), weights in
/// `precision`.
pub fn config(precision: Precision) -> (ModelConfig, ModelLimits) {
    // `preset("tiny")` is a constant of the runtime; it exists.
    let cfg = match ModelConfig::preset(PRESET) {
        Some(c) => c,
        None => unreachable_preset(),
    };
    let mut limits = ModelLimits::for_config(&cfg, 1);
    limits.max_edm_steps = 1;
    limits.precision = precision;
    (cfg, limits)
}

#[cold]
fn unreachable_preset() -> ! {
    panic!("the runtime has no `{PRESET}` preset")
}

/// `Pipeline::arena_bytes` for [`config`]: what the static arena must hold.
pub fn arena_bytes(precision: Precision) -> Result<usize, FwError> {
    let (cfg, limits) = config(precision);
    Ok(Pipeline::arena_bytes(&cfg, &limits)?)
}

/// Checks that the blob's JSON configuration names the firmware's preset.
///
/// **Decision:** the configuration is not parsed on the device; the firmware
/// runs [`ModelConfig::preset`]`("tiny")` and only requires the header to be
/// a version-1 `semradiff-model` configuration naming `"preset":"tiny"`
/// (the no_std rule of [`preset_of`], shared with the C ABI's no_std build).
/// The tensor check of `Pipeline::new` then refuses a blob whose shapes
/// differ from the preset's, and `run.sh` checks the rest (sigma schedule,
/// sampler, sensor) by comparing with `semradiff run`, which does parse the
/// header.
pub fn check_config(blob: &Blob<'_>) -> Result<(), FwError> {
    match preset_of(blob) {
        Some(PRESET) => Ok(()),
        _ => Err(FwError::WrongPreset),
    }
}

/// 64-bit FNV-1a.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fnv1a(pub u64);

impl Fnv1a {
    /// The offset basis.
    pub const fn new() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }

    /// Feeds bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= u64::from(x);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }

    /// Feeds a u32 as 4 little-endian bytes.
    pub fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }
}

impl Default for Fnv1a {
    fn default() -> Self {
        Self::new()
    }
}

/// The digest of an output point cloud.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Digest {
    /// Points (N).
    pub n: usize,
    /// Points per class; index 0 (free) is always 0.
    pub per_class: [usize; CLASSES],
    /// FNV-1a over every point in output order: `position` (3 f32, their
    /// IEEE bits), `label`, `voxel` (3), each as a little-endian u32.
    pub fnv: u64,
}

impl Digest {
    /// Digest of `points`.
    pub fn of(points: &[SemanticPoint]) -> Self {
        let mut h = Fnv1a::new();
        let mut per_class = [0; CLASSES];
        for p in points {
            for v in p.position {
                h.u32(v.to_bits());
            }
            h.u32(p.label);
            for v in p.voxel {
                h.u32(v);
            }
            if let Some(c) = per_class.get_mut(p.label as usize) {
                *c += 1;
            }
        }
        Digest { n: points.len(), per_class, fnv: h.0 }
    }
}

/// FNV-1a over bytes.
pub fn fnv_bytes(b: &[u8]) -> u64 {
    let mut h = Fnv1a::new();
    h.bytes(b);
    h.0
}

/// FNV-1a over the IEEE bits of `x` (little-endian u32 each).
pub fn fnv_f32(x: &[f32]) -> u64 {
    let mut h = Fnv1a::new();
    for v in x {
        h.u32(v.to_bits());
    }
    h.0
}

/// What one run produced.
#[derive(Clone, Debug)]
pub struct Report {
    /// The output digest (the line compared between builds).
    pub digest: Digest,
    /// FNV-1a of Stage II's final `x` (L x S f32): equal bits upstream.
    pub x_fnv: u64,
    /// Counts and clock ticks of the inference.
    pub stats: PipelineStats,
    /// Bytes the plan asked for.
    pub arena_planned: usize,
    /// The plan by phase.
    pub plan: PipelinePlan,
    /// Bytes the arena actually used (high-water mark).
    pub arena_used: usize,
    /// Weight tensors per stored dtype `[f32, f16, int8]`.
    pub dtypes: [usize; 3],
    /// The precision the model ran in ([`precision_of`] the dtypes).
    pub precision: Precision,
    /// The kernel set the table chose for the run (`generic`, `neon`,
    /// `avx2`...).
    pub kernels: semradiff_runtime::kernels::KernelSet,
    /// Clock ticks per second (0 without a clock).
    pub ticks_per_s: u64,
    /// FNV-1a of the input bytes: blob, cubes, poses.
    pub inputs_fnv: [u64; 3],
}

impl Report {
    /// Writes the report. `run.sh` compares the `digest` line (the output
    /// points) and the `inputs` line (the same bytes went in) verbatim
    /// between the firmware and the host binary; `stage2-x` (the bits of
    /// Stage II's final floats) is compared when both run the same kernels.
    pub fn write(&self, w: &mut dyn fmt::Write) -> fmt::Result {
        let d = &self.digest;
        writeln!(
            w,
            "digest N={} class1={} class2={} class3={} class4={} fnv1a64={:016x}",
            d.n, d.per_class[1], d.per_class[2], d.per_class[3], d.per_class[4], d.fnv
        )?;
        let [b, c, p] = self.inputs_fnv;
        writeln!(w, "inputs blob={b:016x} cubes={c:016x} poses={p:016x}")?;
        let s = &self.stats.model;
        writeln!(w, "stage2-x L={} S={} fnv1a64={:016x}", s.l, CLASSES, self.x_fnv)?;
        writeln!(
            w,
            "counts M={} L={} N={} evaluations={} frames={} detections={}",
            s.m, s.l, s.n, s.evaluations, self.stats.preprocess.frames, self.stats.preprocess.detections
        )?;
        writeln!(
            w,
            "arena planned={} used={} | weights f32={} f16={} int8={} | precision {} | kernels {}",
            self.arena_planned,
            self.arena_used,
            self.dtypes[0],
            self.dtypes[1],
            self.dtypes[2],
            self.precision.name(),
            self.kernels.name()
        )?;
        let (p, m) = (&self.plan, &self.plan.model);
        let part = |b: &semradiff_runtime::ptv3::backbone::PlanBreakdown| {
            (b.total(), b.weights, b.structure, b.features, b.scratch)
        };
        writeln!(
            w,
            "plan pre-processing={} stage1={:?} stage2={:?} (total, weights, structure, features, scratch) buffers={} sampler={} output={}",
            p.preprocess,
            part(&m.stage1),
            part(&m.stage2),
            m.stage_buffers,
            m.sampler,
            m.output
        )?;
        if self.ticks_per_s > 0 {
            let ms = |t: u64| t as f64 * 1000.0 / self.ticks_per_s as f64;
            writeln!(
                w,
                "time accumulate {:.1} ms, stage I {:.1} ms, stage II {:.1} ms, output {:.2} ms",
                ms(self.stats.preprocess_ticks),
                ms(s.stage1_ticks),
                ms(s.stage2_ticks),
                ms(s.output_ticks)
            )?;
        }
        Ok(())
    }
}

/// The clock the stage timings use: a tick counter and its rate.
#[derive(Clone, Copy, Debug)]
pub struct Clock {
    /// Monotonic ticks.
    pub now: fn() -> u64,
    /// Ticks per second.
    pub ticks_per_s: u64,
}

/// The embedded inputs, as bytes (little-endian).
#[derive(Clone, Copy, Debug)]
pub struct Assets<'a> {
    /// The `.srb` weight blob, 64-byte aligned in memory.
    pub blob: &'a [u8],
    /// K cubes of `R x E x A` f32 linear power, concatenated (4-byte aligned).
    pub cubes: &'a [u8],
    /// K poses of [`POSE_VALUES`] f64 (`tx ty tz qx qy qz qw`, world_from_radar).
    pub poses: &'a [u8],
}

/// Runs the tiny pipeline on `assets` in `arena` (64-byte aligned, at least
/// [`arena_bytes`] long): parse and check the blob, load both stages, push
/// every frame, infer once (seed [`SEED`], the model's one-step sampler,
/// [`Serial`]) and digest the points. `after_load` is called once the
/// weights are loaded, before the first frame (the firmware measures its
/// stack there).
pub fn run(
    assets: &Assets<'_>,
    arena: &mut [u8],
    clock: Option<Clock>,
    after_load: Option<&mut dyn FnMut()>,
) -> Result<Report, FwError> {
    if cfg!(target_endian = "big") {
        return Err(FwError::BadAssets("the assets are little-endian; this target is big-endian"));
    }
    let blob = Blob::parse(assets.blob)?;
    check_config(&blob)?;
    let weights = BlobWeights::new(blob);
    let (cfg, limits) = config(weights.precision());
    let need = Pipeline::arena_bytes(&cfg, &limits)?;
    if arena.len() < need {
        return Err(FwError::ArenaTooSmall { have: arena.len(), need });
    }
    if !(arena.as_ptr() as usize).is_multiple_of(64) {
        return Err(FwError::ArenaMisaligned);
    }

    let s = &cfg.preprocess.sensor;
    let bins = s.range.bins * s.elevation.bins * s.azimuth.bins;
    let cubes: &[f32] =
        bytemuck::try_cast_slice(assets.cubes).map_err(|_| FwError::BadAssets("cube bytes not 4-byte aligned"))?;
    if cubes.is_empty() || !cubes.len().is_multiple_of(bins) {
        return Err(FwError::BadAssets("cube bytes are not a whole number of R x E x A f32 cubes"));
    }
    let frames = cubes.len() / bins;
    if assets.poses.len() != frames * POSE_VALUES * 8 {
        return Err(FwError::BadAssets("not one pose (7 f64) per cube"));
    }

    let mut arena = Arena::new(arena);
    let mut pipe = Pipeline::new(&cfg, &limits, &weights, &mut arena)?;
    if let Some(f) = after_load {
        f();
    }
    for (cube, p) in cubes.chunks_exact(bins).zip(assets.poses.chunks_exact(POSE_VALUES * 8)) {
        let mut v = [0f64; POSE_VALUES];
        for (o, b) in v.iter_mut().zip(p.chunks_exact(8)) {
            *o = f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
        }
        let pose = Pose::from_translation_quaternion([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])?;
        pipe.push_frame(cube, &pose)?;
    }
    let opts = InferOptions { seed: SEED, clock: clock.map(|c| c.now), ..Default::default() };
    let stats = pipe.infer(&opts, &Serial)?;
    let digest = Digest::of(pipe.points());
    let x_fnv = fnv_f32(pipe.model().stage2_output());
    drop(pipe);
    Ok(Report {
        digest,
        x_fnv,
        stats,
        arena_planned: need,
        plan: Pipeline::plan_breakdown(&cfg, &limits)?,
        arena_used: arena.high_water(),
        dtypes: weights.dtype_counts(),
        precision: limits.precision,
        kernels: semradiff_runtime::kernels::kernel_set(),
        ticks_per_s: clock.map_or(0, |c| c.ticks_per_s),
        inputs_fnv: [fnv_bytes(assets.blob), fnv_bytes(assets.cubes), fnv_bytes(assets.poses)],
    })
}
