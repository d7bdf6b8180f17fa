//! The `#[repr(C)]` types of the header: precision, limits, pose, point,
//! cube shape and statistics. No Rust type appears in the header; the two
//! handles (`semradiff_model`, `semradiff_pipeline`) are opaque.

use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::pipeline::PipelineStats;

/// Weight precision of both backbones. In `semradiff_limits` the field is a
/// `uint32_t` holding one of these values (any other value is refused with
/// `SEMRADIFF_ERR_ARGUMENT`, never undefined behaviour).
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[allow(non_camel_case_types)]
pub enum semradiff_precision {
    /// The model's own: a blob's stored dtype (int8 -> INT8, f16 -> F16,
    /// f32 -> F32), an f32 safetensors file -> F32.
    SEMRADIFF_PRECISION_MODEL = 0,
    /// Every weight f32 (bit-exact with the repository's goldens).
    SEMRADIFF_PRECISION_F32 = 1,
    /// Matrices kept as IEEE halves, computed in f32.
    SEMRADIFF_PRECISION_F16 = 2,
    /// Block layers int8 with per-channel scales (stems, heads f32).
    SEMRADIFF_PRECISION_INT8 = 3,
    /// INT8 with the attention core in int8 too (opt-in, less accurate).
    SEMRADIFF_PRECISION_INT8_ATTENTION = 4,
}

impl semradiff_precision {
    /// The C value as a precision (`None`: not an enumerator).
    pub const fn from_raw(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::SEMRADIFF_PRECISION_MODEL,
            1 => Self::SEMRADIFF_PRECISION_F32,
            2 => Self::SEMRADIFF_PRECISION_F16,
            3 => Self::SEMRADIFF_PRECISION_INT8,
            4 => Self::SEMRADIFF_PRECISION_INT8_ATTENTION,
            _ => return None,
        })
    }

    /// The runtime's precision (`model`'s own for `SEMRADIFF_PRECISION_MODEL`).
    pub const fn resolve(self, model: Precision) -> Precision {
        match self {
            Self::SEMRADIFF_PRECISION_MODEL => model,
            Self::SEMRADIFF_PRECISION_F32 => Precision::F32,
            Self::SEMRADIFF_PRECISION_F16 => Precision::F16,
            Self::SEMRADIFF_PRECISION_INT8 => Precision::Int8,
            Self::SEMRADIFF_PRECISION_INT8_ATTENTION => Precision::Int8Attention,
        }
    }

    /// The C value of a runtime precision.
    pub const fn of(p: Precision) -> Self {
        match p {
            Precision::F32 => Self::SEMRADIFF_PRECISION_F32,
            Precision::F16 => Self::SEMRADIFF_PRECISION_F16,
            Precision::Int8 => Self::SEMRADIFF_PRECISION_INT8,
            Precision::Int8Attention => Self::SEMRADIFF_PRECISION_INT8_ATTENTION,
        }
    }
}

/// What a pipeline's arena is planned for (`semradiff_model_default_limits`
/// fills the usual values).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct semradiff_limits {
    /// Stage I voxel cap M (0 = the model's M; never below it). Also the
    /// most output points a pipeline holds.
    pub max_voxels: u64,
    /// Worker threads, the calling thread included (1 = the calling thread
    /// only; 2..=256 needs the std build, which starts a pool of
    /// `threads - 1` workers at create). The output does not depend on it.
    pub threads: u32,
    /// Longest `edm:N` schedule a later `semradiff_pipeline_infer` may ask
    /// for (1..=1000; consistency samplers need 1). Sizes the sampler part
    /// of the arena.
    pub max_edm_steps: u32,
    /// A `semradiff_precision` value.
    pub precision: u32,
}

/// The pose of one frame: world_from_radar (maps radar-frame points into
/// the world frame) and the time it was taken.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct semradiff_pose {
    /// Seconds; finite and not below the previous push's (equal allowed;
    /// `semradiff_pipeline_reset` forgets it).
    pub timestamp_s: f64,
    /// world_from_radar translation, metres (x, y, z).
    pub translation_m: [f64; 3],
    /// world_from_radar rotation as a unit quaternion in TUM order
    /// (qx, qy, qz, qw); its norm must be 1 within the runtime's tolerance
    /// (1e-3; the runtime normalises it).
    pub quaternion_xyzw: [f64; 4],
}

/// One output point: a voxel centre in the current (last pushed) radar
/// frame, metres (x forward, y left, z up), and its class label (1 ground,
/// 2 tree, 3 pole, 4 wire; 0, free space, is never output). 16 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct semradiff_point {
    /// Forward, metres.
    pub x: f32,
    /// Left, metres.
    pub y: f32,
    /// Up, metres.
    pub z: f32,
    /// Class label (1..classes-1).
    pub label: u32,
}

/// The radar cube a model takes: R range x E elevation x A azimuth bins.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct semradiff_cube_shape {
    /// R: range bins.
    pub range_bins: u32,
    /// E: elevation bins.
    pub elevation_bins: u32,
    /// A: azimuth bins.
    pub azimuth_bins: u32,
}

/// Counts and wall times of one `semradiff_pipeline_infer`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct semradiff_stats {
    /// Pre-processing: frames accumulated (<= K).
    pub frames: u64,
    /// Pre-processing: filtered points of all accumulated frames.
    pub points_in: u64,
    /// Pre-processing: voxels handed to Stage I (= `m`).
    pub voxels: u64,
    /// Pre-processing: CFAR detections of all accumulated frames.
    pub detections: u64,
    /// Stage I voxels M.
    pub m: u64,
    /// Voxels Stage I kept for Stage II, L.
    pub l: u64,
    /// Output points N (= the count `semradiff_pipeline_points` gives).
    pub n: u64,
    /// Stage II network evaluations.
    pub evaluations: u64,
    /// Accumulation wall time, nanoseconds (std: monotonic clock; no_std: 0).
    pub preprocess_ns: u64,
    /// Stage I wall time, nanoseconds (no_std: 0).
    pub stage1_ns: u64,
    /// Stage II wall time, nanoseconds (no_std: 0).
    pub stage2_ns: u64,
    /// Output (labels, voxel centres) wall time, nanoseconds (no_std: 0).
    pub output_ns: u64,
    /// Pre-processing: points of the last frame outside the field of view.
    pub dropped_fov: u64,
    /// Pre-processing: points inside the field of view but outside the grid.
    pub dropped_grid: u64,
    /// Pre-processing: distinct voxels hit before the top-M selection.
    pub nonempty_voxels: u64,
}

impl semradiff_stats {
    /// From the runtime's statistics (ticks are nanoseconds in this crate).
    pub fn of(s: &PipelineStats) -> Self {
        let p = &s.preprocess;
        let m = &s.model;
        let n = |v: usize| v as u64;
        semradiff_stats {
            frames: n(p.frames),
            points_in: p.points_per_frame.iter().map(|&c| u64::from(c)).sum(),
            voxels: n(p.voxels),
            detections: n(p.detections),
            m: n(m.m),
            l: n(m.l),
            n: n(m.n),
            evaluations: n(m.evaluations),
            preprocess_ns: s.preprocess_ticks,
            stage1_ns: m.stage1_ticks,
            stage2_ns: m.stage2_ticks,
            output_ns: m.output_ticks,
            dropped_fov: n(p.dropped_fov),
            dropped_grid: n(p.dropped_grid),
            nonempty_voxels: n(p.nonempty_voxels),
        }
    }
}
