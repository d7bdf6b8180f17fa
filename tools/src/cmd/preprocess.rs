//! `semradiff preprocess`: spherical radar cubes + TUM poses -> the Stage I
//! input of every frame (paper Algorithm 1, spec "Pre-processing").
//!
//! ```text
//! semradiff preprocess --sensor paper|tiny|FILE.json --cubes DIR --poses FILE.tum --out DIR
//!                      [--threads N] [--force] [--ply binary|ascii]
//! ```
//!
//! * Cubes: every `*.npy` (`<f4`) and `*.bin` (+ `.json` sidecar) in `--cubes`,
//!   sorted by file name ([`crate::io::cube`]); each must have the sensor's
//!   shape `[R, E, A]`.
//! * Poses: the i-th pose line of `--poses` belongs to the i-th cube file
//!   (timestamps are recorded, not used for matching). More poses than cubes
//!   is a warning (the rest are unused); fewer is an error.
//! * Frame i (0-based, in order) is pushed into the accumulator and the last
//!   K frames are accumulated; written to `OUT/NNNNNN_voxel_index.npy`
//!   (M x 3 int32, grid coordinates `[x, y, z]`), `OUT/NNNNNN_features.npy`
//!   (M x 2 float32: `I_c`, `I_p`) and `OUT/NNNNNN_voxels.ply` (voxel centres
//!   with `intensity` and `rpc`), where NNNNNN is i zero-padded to six digits.
//!   One line per frame goes to stdout; `OUT/preprocess.json` records the
//!   configuration and per-frame counts.
//!
//! Nothing is half-written: the configuration, every pose and every cube's
//! header and size are checked before any work; outputs go to a hidden
//! staging directory next to `OUT` that is renamed to `OUT` only when every
//! frame succeeded, and removed otherwise. `OUT` must not exist or be an
//! empty directory, unless `--force` (then it is replaced, on success only).
//! Missing parent directories of `OUT` are created (the rule of every
//! command, [`crate::io::out_dir`]).

use crate::io::cube::{self, CubeFile};
use crate::io::npy;
use crate::io::out_dir::{OutDir, Staging};
use crate::io::ply::{Column, PlyFormat, PlyWriter};
use crate::io::sensor_json::{self, PreprocessConfigJson};
use crate::io::tum;
use anyhow::{anyhow, bail, Context, Result};
use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::radar::pfa::{FrameStats, Pfa, StageInput};
use semradiff_runtime::radar::{CartesianGrid, PreprocessConfig};
use semradiff_runtime::{Arena, Error as RuntimeError};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Arguments of `semradiff preprocess`.
#[derive(Debug, clap::Args)]
pub struct PreprocessArgs {
    /// Sensor and pre-processing configuration: the preset `paper` or `tiny`,
    /// or a JSON file (write `./paper` for a file named `paper`).
    #[arg(long, value_name = "paper|tiny|FILE.json")]
    pub sensor: String,
    /// Directory of cubes: `*.npy` (float32) and/or `*.bin` + `.json` sidecar,
    /// taken in file-name order.
    #[arg(long, value_name = "DIR")]
    pub cubes: PathBuf,
    /// TUM trajectory `t tx ty tz qx qy qz qw` (world_from_radar); the i-th
    /// pose belongs to the i-th cube file.
    #[arg(long, value_name = "FILE.tum")]
    pub poses: PathBuf,
    /// Output directory (created; must not exist or be empty unless --force).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Worker threads for the per-cube passes (results are identical for any
    /// value) [default: available cores, at most 16].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=16))]
    pub threads: Option<u16>,
    /// Replace OUT if it exists and is not empty (only once everything succeeded).
    #[arg(long)]
    pub force: bool,
    /// Encoding of the `NNNNNN_voxels.ply` files.
    #[arg(long, value_enum, default_value_t = PlyEncoding::Binary)]
    pub ply: PlyEncoding,
}

/// `--ply` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PlyEncoding {
    /// binary_little_endian.
    Binary,
    /// ASCII text.
    Ascii,
}

/// Per-frame record in `preprocess.json`.
#[derive(Debug, Serialize)]
struct FrameRecord {
    frame: usize,
    cube: String,
    timestamp: f64,
    /// Top-q points kept of this frame's cube.
    points: usize,
    detections_found: usize,
    detections_kept: usize,
    /// Frames accumulated (<= K), and their points, oldest first.
    accumulated_frames: usize,
    accumulated_points: Vec<u32>,
    dropped_fov: usize,
    dropped_grid: usize,
    nonempty_voxels: usize,
    /// M.
    voxels: usize,
    detections: usize,
    detections_dropped: usize,
}

/// `preprocess.json`.
#[derive(Debug, Serialize)]
struct Summary<'a> {
    tool: &'static str,
    version: &'static str,
    sensor: &'a str,
    cubes: String,
    poses: String,
    config: PreprocessConfigJson,
    /// M bound: floor(X Y Z q / 100).
    voxels_kept: usize,
    points_per_frame: usize,
    frames: Vec<FrameRecord>,
}

/// Runs `semradiff preprocess`.
pub fn run(args: &PreprocessArgs) -> Result<()> {
    // 1. Validate everything that can be validated before any work.
    let cfg = sensor_json::load_preprocess_config(&args.sensor).context("--sensor")?;
    let cubes = cube::list(&args.cubes)?;
    let poses = tum::read(&args.poses)?;
    check_pose_count(&args.poses, &args.cubes, poses.len(), cubes.len())?;
    warn_on_time_order(&args.poses, &poses[..cubes.len()]);
    let want = cfg.sensor.shape();
    for (i, c) in cubes.iter().enumerate() {
        // Header errors already name the file.
        let shape = c.shape().with_context(|| format!("frame {i}"))?;
        check_shape(&shape, want).with_context(|| frame_at(i, c))?;
    }
    let out = OutDir::check(&args.out, args.force, &[&args.cubes, &args.poses, Path::new(&args.sensor)])?;

    // 2. Run, writing into a staging directory.
    let staging = Staging::create(&out)?;
    let threads = args
        .threads
        .map_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get().min(16)), |n| n as usize);
    let plan = Pfa::plan(&cfg).context("planning the pre-processing memory")?;
    let mut buffer = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buffer);
    let mut pfa = Pfa::new(&cfg, &mut arena).context("setting up the pre-processing")?;
    let pool = ThreadPool::new(threads).context("starting the worker threads")?;
    let format = match args.ply {
        PlyEncoding::Binary => PlyFormat::BinaryLittleEndian,
        PlyEncoding::Ascii => PlyFormat::Ascii,
    };
    let mut records = Vec::with_capacity(cubes.len());
    for (i, (c, (timestamp, pose))) in cubes.iter().zip(&poses).enumerate() {
        let cube = c.load().with_context(|| format!("frame {i}"))?;
        check_shape(&cube.shape, want).with_context(|| frame_at(i, c))?;
        let frame =
            pfa.push_frame_on(&cube.data, pose, &pool).map_err(|e| explain(e, &cfg)).with_context(|| frame_at(i, c))?;
        let input = pfa.accumulate_on(&pool).with_context(|| frame_at(i, c))?;
        write_frame(&staging.path, i, &cfg.grid, &input, format).with_context(|| frame_at(i, c))?;
        let record = record(i, c, *timestamp, &frame, &input);
        println!(
            "frame {i} {}: points {}, voxels {} (of {} non-empty), dropped fov {} grid {}, detections {} ({} dropped)",
            record.cube,
            record.points,
            record.voxels,
            record.nonempty_voxels,
            record.dropped_fov,
            record.dropped_grid,
            record.detections,
            record.detections_dropped,
        );
        records.push(record);
    }
    let summary = Summary {
        tool: "semradiff preprocess",
        version: env!("CARGO_PKG_VERSION"),
        sensor: &args.sensor,
        cubes: args.cubes.display().to_string(),
        poses: args.poses.display().to_string(),
        config: PreprocessConfigJson::from(&cfg),
        voxels_kept: cfg.voxels_kept(),
        points_per_frame: cfg.points_per_frame(),
        frames: records,
    };
    let json_path = staging.path.join("preprocess.json");
    let text = serde_json::to_string_pretty(&summary).context("encoding preprocess.json")?;
    crate::io::out_dir::write_file_atomic(&json_path, (text + "\n").as_bytes())?;

    // 3. Publish.
    staging.commit(&out)?;
    println!("wrote {} frames to {}", cubes.len(), args.out.display());
    Ok(())
}

fn frame_at(i: usize, c: &CubeFile) -> String {
    format!("frame {i} ({})", c.path.display())
}

fn check_pose_count(poses: &Path, cubes: &Path, n_poses: usize, n_cubes: usize) -> Result<()> {
    if n_poses < n_cubes {
        bail!(
            "{} holds {n_poses} poses but {} holds {n_cubes} cube files: need one pose per cube \
             (the i-th pose line belongs to the i-th cube file in name order)",
            poses.display(),
            cubes.display()
        );
    }
    if n_poses > n_cubes {
        eprintln!(
            "warning: {} holds {n_poses} poses for {n_cubes} cube files; the {} extra at the end are unused",
            poses.display(),
            n_poses - n_cubes
        );
    }
    Ok(())
}

fn warn_on_time_order(path: &Path, poses: &[tum::Stamped]) {
    if let Some(i) = (1..poses.len()).find(|&i| poses[i].0 <= poses[i - 1].0) {
        eprintln!(
            "warning: {}: timestamps do not increase at pose {i} ({} after {}); poses are matched to cubes by order",
            path.display(),
            poses[i].0,
            poses[i - 1].0
        );
    }
}

fn check_shape(shape: &[usize], want: [usize; 3]) -> Result<()> {
    if shape.contains(&0) {
        bail!("the cube holds no values (shape {shape:?}); expected [R, E, A] = {want:?}");
    }
    if shape != want {
        bail!("cube shape {shape:?} does not match the sensor's [R, E, A] = {want:?}");
    }
    Ok(())
}

/// Adds the `(r, e, a)` bin to bad-value errors of the cube.
fn explain(e: RuntimeError, cfg: &PreprocessConfig) -> anyhow::Error {
    match e {
        RuntimeError::BadValue { what: "cube", index, .. } if index < cfg.sensor.bins() => {
            let (r, el, a) = cfg.sensor.unflatten(index);
            anyhow!("{e} (bin [range {r}, elevation {el}, azimuth {a}])")
        }
        other => other.into(),
    }
}

fn record(i: usize, c: &CubeFile, timestamp: f64, frame: &FrameStats, input: &StageInput<'_>) -> FrameRecord {
    let s = &input.stats;
    FrameRecord {
        frame: i,
        cube: c.name(),
        timestamp,
        points: frame.points,
        detections_found: frame.detections_found,
        detections_kept: frame.detections_kept,
        accumulated_frames: s.frames,
        accumulated_points: s.points_per_frame.to_vec(),
        dropped_fov: s.dropped_fov,
        dropped_grid: s.dropped_grid,
        nonempty_voxels: s.nonempty_voxels,
        voxels: s.voxels,
        detections: s.detections,
        detections_dropped: s.detections_dropped,
    }
}

fn write_frame(dir: &Path, i: usize, grid: &CartesianGrid, input: &StageInput<'_>, format: PlyFormat) -> Result<()> {
    let m = input.voxel_index.len();
    // Grid axes hold at most 65535 voxels (validated), so every index fits i32.
    let index: Vec<i32> = input.voxel_index.iter().flatten().map(|&v| v as i32).collect();
    npy::write(&dir.join(format!("{i:06}_voxel_index.npy")), &[m, 3], &index)?;
    let features: Vec<f32> = input.intensity.iter().zip(input.rpc).flat_map(|(&c, &p)| [c, p]).collect();
    npy::write(&dir.join(format!("{i:06}_features.npy")), &[m, 2], &features)?;
    let centres: Vec<[f32; 3]> = input.voxel_index.iter().map(|&idx| grid.voxel_centre(idx)).collect();
    let mut ply = PlyWriter::from_points(&centres);
    ply.comment(&format!("semradiff preprocess frame {i}: voxel centres (m, current radar frame)"));
    ply.add("intensity", Column::F32(input.intensity.to_vec()))?;
    ply.add("rpc", Column::F32(input.rpc.to_vec()))?;
    ply.write_file(&dir.join(format!("{i:06}_voxels.ply")), format)?;
    Ok(())
}
