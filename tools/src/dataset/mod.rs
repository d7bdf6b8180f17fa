//! The simulated-sequence dataset format (documented in `docs/dataset.md`):
//!
//! ```text
//! DIR/sequence.json        sensor + grid + CFAR, radar / LiDAR / flight models, seed, classes
//! DIR/poses.tum            world_from_radar per frame (TUM text), as recorded (with pose noise if any)
//! DIR/poses_true.tum       the exact poses (only when pose noise was added)
//! DIR/NNNNNN.safetensors   per frame: cube (R x E x A, F32 or F16), lidar_xyz (N x 3 F32),
//!                          lidar_label (N U8), cfar_flat (D U32), cfar_power (D F32)
//! ```
//!
//! [`write_frame`] / [`Sequence`] are the writer and the reader; [`check`]
//! validates a directory and gathers statistics; [`build`] writes training
//! samples and [`export`] the plain cubes (`.npy`) and poses (TUM) of a
//! sequence.

pub mod build;
pub mod check;
pub mod export;
pub mod nn;

use crate::io::read_bounded::{read_file_bounded, read_to_string_bounded, MAX_SEQUENCE_JSON_BYTES};
use crate::io::sensor_json::PreprocessConfigJson;
use crate::io::tum;
use crate::sim::{lidar::LidarModel, radar::RadarModel, scene::SceneParams, trajectory::TrajectoryParams};
use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use semradiff_runtime::radar::{Pose, PreprocessConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `format` value of `sequence.json`.
pub const FORMAT: &str = "semradiff-sequence";
/// Current format version.
pub const VERSION: u32 = 1;
/// Largest finite f16; f16 cubes saturate here.
pub const F16_MAX: f32 = 65504.0;
/// Paper colours (RGB) of classes 0..=4: free (grey), ground blue, tree green, pole pink, wire red.
pub const CLASS_COLOURS: [[u8; 3]; 5] = [[128, 128, 128], [0, 0, 255], [0, 255, 0], [255, 192, 203], [255, 0, 0]];

/// Storage type of the cube tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CubeDtype {
    /// IEEE binary32.
    F32,
    /// IEEE binary16 (values above 65504 saturate there).
    F16,
}

/// The cube's description in `sequence.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CubeMeta {
    /// `"f32"` or `"f16"`.
    pub dtype: CubeDtype,
    /// `[R, E, A]`.
    pub shape: [usize; 3],
    /// Always `"range,elevation,azimuth"` (row-major).
    pub order: String,
    /// Mean receiver-noise power in cube units (cube / noise_power = SNR).
    pub noise_power: f64,
    /// Free text.
    pub units: String,
}

/// `sequence.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceMeta {
    /// [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// Tool and version that wrote it.
    pub generator: String,
    /// Preset name.
    pub preset: String,
    /// Scene seed.
    pub seed: u64,
    /// Frames.
    pub frames: usize,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Sensor geometry, Cartesian grid, K, q and CFAR (the `--sensor` JSON of `semradiff preprocess`).
    pub config: PreprocessConfigJson,
    /// Cube tensor description.
    pub cube: CubeMeta,
    /// Class names, index order.
    pub classes: Vec<String>,
    /// Class colours (RGB), index order.
    pub class_colours: Vec<[u8; 3]>,
    /// Radar model.
    pub radar: RadarModel,
    /// Ground-truth scanner model.
    pub lidar: LidarModel,
    /// Flight model.
    pub trajectory: TrajectoryParams,
    /// Scene content parameters.
    pub scene: SceneParams,
    /// Pose file (recorded poses).
    pub poses: String,
    /// Exact poses, when pose noise was added.
    #[serde(default)]
    pub poses_true: Option<String>,
    /// Frame files in order.
    pub frame_files: Vec<String>,
}

/// Bytes allowed for a frame file's safetensors header (five tensor entries
/// and the `semradiff` metadata take well under a kilobyte).
pub const FRAME_HEADER_ALLOWANCE: u64 = 1 << 20;

/// Timestamps that agree within this many seconds (plus `1e-12 |t|`, the
/// rounding of a printed f64) are equal: far below any frame period, also
/// for epoch-sized times (1.7e9 s: 1.7 ms).
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-6;

impl SequenceMeta {
    /// The runtime configuration (sensor, grid, CFAR).
    pub fn preprocess(&self) -> PreprocessConfig {
        PreprocessConfig::from(&self.config)
    }

    /// The largest frame file the configuration implies:
    /// [`FRAME_HEADER_ALLOWANCE`] + an f32 cube (`R E A` x 4 bytes) + at most
    /// one detection per bin (`R E A` x 8) + at most one LiDAR point per
    /// beam (`lines` x `floor(elevation span / el_step_deg) + 1` x 13 bytes),
    /// never more than [`MAX_FRAME_BYTES`](crate::io::read_bounded::MAX_FRAME_BYTES).
    pub fn max_frame_bytes(&self) -> u64 {
        let max = crate::io::read_bounded::MAX_FRAME_BYTES;
        let sensor = self.preprocess().sensor;
        let bins = sensor.shape().iter().fold(1f64, |n, &d| n * d as f64);
        let span = sensor.elevation.max_deg as f64 - sensor.elevation.min_deg as f64;
        let per_line = (span / self.lidar.el_step_deg).floor();
        if !(per_line.is_finite() && per_line >= 0.0) {
            return max;
        }
        let points = self.lidar.lines as f64 * (per_line + 1.0);
        let bytes = FRAME_HEADER_ALLOWANCE as f64 + bins * 12.0 + points * 13.0;
        // `as` saturates; the minimum keeps the documented ceiling.
        (bytes as u64).min(max)
    }

    /// The timestamp frame `i` has by the format: `i / rate_hz`.
    pub fn expected_timestamp(&self, i: usize) -> f64 {
        i as f64 / self.rate_hz
    }
}

/// Whether `a` and `b` are the same time ([`TIMESTAMP_TOLERANCE_S`]); false
/// when either is NaN or infinite (the comparison cannot pass vacuously).
pub fn same_time(a: f64, b: f64) -> bool {
    let tol = TIMESTAMP_TOLERANCE_S + 1e-12 * a.abs().max(b.abs());
    a.is_finite() && b.is_finite() && (a - b).abs() <= tol
}

/// One frame's tensors.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameData {
    /// `[R, E, A]`.
    pub shape: [usize; 3],
    /// Cube power (widened to f32 when stored as f16).
    pub cube: Vec<f32>,
    /// Radar-frame points, metres.
    pub lidar_xyz: Vec<[f32; 3]>,
    /// Class per point.
    pub lidar_label: Vec<u8>,
    /// CFAR detections: flat cube index.
    pub cfar_flat: Vec<u32>,
    /// CFAR detections: power.
    pub cfar_power: Vec<f32>,
    /// Seconds.
    pub timestamp: f64,
}

/// File name of frame `i`: `NNNNNN.safetensors`.
pub fn frame_file(i: usize) -> String {
    format!("{i:06}.safetensors")
}

fn le_bytes_f32(v: impl Iterator<Item = f32>) -> Vec<u8> {
    v.flat_map(f32::to_le_bytes).collect()
}

/// Encodes a frame as safetensors bytes. Returns the bytes and the number of
/// cube values that saturated at [`F16_MAX`] (f16 only).
pub fn encode_frame(frame: &FrameData, index: usize, dtype: CubeDtype) -> Result<(Vec<u8>, usize)> {
    let [r, e, a] = frame.shape;
    ensure!(frame.cube.len() == r * e * a, "cube has {} values, shape {:?}", frame.cube.len(), frame.shape);
    ensure!(frame.lidar_xyz.len() == frame.lidar_label.len(), "lidar_xyz and lidar_label lengths differ");
    ensure!(frame.cfar_flat.len() == frame.cfar_power.len(), "cfar_flat and cfar_power lengths differ");
    let mut clipped = 0;
    let (cube_bytes, cube_dtype) = match dtype {
        CubeDtype::F32 => (le_bytes_f32(frame.cube.iter().copied()), Dtype::F32),
        CubeDtype::F16 => {
            let mut out = Vec::with_capacity(frame.cube.len() * 2);
            for &v in &frame.cube {
                if v > F16_MAX {
                    clipped += 1;
                }
                out.extend(half::f16::from_f32(v.min(F16_MAX)).to_le_bytes());
            }
            (out, Dtype::F16)
        }
    };
    let xyz = le_bytes_f32(frame.lidar_xyz.iter().flatten().copied());
    let flat: Vec<u8> = frame.cfar_flat.iter().flat_map(|v| v.to_le_bytes()).collect();
    let power = le_bytes_f32(frame.cfar_power.iter().copied());
    let (n, d) = (frame.lidar_label.len(), frame.cfar_flat.len());
    fn view(dt: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<TensorView<'_>> {
        TensorView::new(dt, shape, bytes).map_err(anyhow::Error::from)
    }
    let tensors = vec![
        ("cube", view(cube_dtype, vec![r, e, a], &cube_bytes)?),
        ("lidar_xyz", view(Dtype::F32, vec![n, 3], &xyz)?),
        ("lidar_label", view(Dtype::U8, vec![n], &frame.lidar_label)?),
        ("cfar_flat", view(Dtype::U32, vec![d], &flat)?),
        ("cfar_power", view(Dtype::F32, vec![d], &power)?),
    ];
    // One metadata key only: safetensors writes a HashMap, whose order would
    // otherwise make the bytes non-deterministic.
    let meta = serde_json::json!({"frame": index, "timestamp": frame.timestamp}).to_string();
    let info = std::collections::HashMap::from([("semradiff".to_string(), meta)]);
    let bytes = safetensors::serialize(tensors, Some(info))?;
    Ok((bytes, clipped))
}

fn f32s(view: &TensorView, name: &str) -> Result<Vec<f32>> {
    ensure!(view.dtype() == Dtype::F32, "{name}: dtype {:?}, expected F32", view.dtype());
    Ok(view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// The frame file's `semradiff` metadata (`{"frame": i, "timestamp": t}`):
/// `(i, t)`. Missing or malformed metadata, a frame number that is not a
/// non-negative integer and a timestamp that is not a finite number are
/// errors (a frame without a timestamp could not be checked against its pose).
fn frame_meta(meta: &safetensors::tensor::Metadata) -> Result<(u64, f64)> {
    let text = meta.metadata().as_ref().and_then(|m| m.get("semradiff")).ok_or_else(|| {
        anyhow::anyhow!("no `semradiff` metadata (`{{\"frame\": i, \"timestamp\": t}}`) in the header")
    })?;
    let v: serde_json::Value =
        serde_json::from_str(text).map_err(|e| anyhow::anyhow!("the `semradiff` metadata is not JSON: {e}"))?;
    let frame = v["frame"].as_u64().ok_or_else(|| {
        anyhow::anyhow!("the `semradiff` metadata's `frame` is {} (expected a non-negative integer)", v["frame"])
    })?;
    let t = v["timestamp"].as_f64().filter(|t| t.is_finite()).ok_or_else(|| {
        anyhow::anyhow!("the `semradiff` metadata's `timestamp` is {} (expected a finite number)", v["timestamp"])
    })?;
    Ok((frame, t))
}

/// The frame number a frame file's metadata states, if it states one.
pub fn frame_number(bytes: &[u8]) -> Option<u64> {
    let (_, meta) = SafeTensors::read_metadata(bytes).ok()?;
    frame_meta(&meta).ok().map(|(i, _)| i)
}

/// Decodes safetensors bytes of a frame (checks names, dtypes and shapes).
pub fn decode_frame(bytes: &[u8]) -> Result<FrameData> {
    let (_, meta) = SafeTensors::read_metadata(bytes)?;
    let st = SafeTensors::deserialize(bytes)?;
    let cube = st.tensor("cube").context("tensor `cube`")?;
    let shape: [usize; 3] =
        cube.shape().try_into().map_err(|_| anyhow::anyhow!("cube: shape {:?} is not 3-D", cube.shape()))?;
    let cube_values = match cube.dtype() {
        Dtype::F32 => f32s(&cube, "cube")?,
        Dtype::F16 => cube.data().chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        other => bail!("cube: dtype {other:?}, expected F32 or F16"),
    };
    let xyz = st.tensor("lidar_xyz").context("tensor `lidar_xyz`")?;
    ensure!(xyz.shape().len() == 2 && xyz.shape()[1] == 3, "lidar_xyz: shape {:?}, expected [N, 3]", xyz.shape());
    let xyz_values = f32s(&xyz, "lidar_xyz")?;
    let label = st.tensor("lidar_label").context("tensor `lidar_label`")?;
    ensure!(label.dtype() == Dtype::U8, "lidar_label: dtype {:?}, expected U8", label.dtype());
    ensure!(label.shape() == [xyz.shape()[0]], "lidar_label: shape {:?}, expected [{}]", label.shape(), xyz.shape()[0]);
    // Both are part of the format (D may be 0): a missing one is an error,
    // not "no detections".
    let f = st.tensor("cfar_flat").context("tensor `cfar_flat`")?;
    let p = st.tensor("cfar_power").context("tensor `cfar_power`")?;
    ensure!(f.dtype() == Dtype::U32, "cfar_flat: dtype {:?}, expected U32", f.dtype());
    ensure!(f.shape().len() == 1 && p.shape() == f.shape(), "cfar_flat / cfar_power shapes differ");
    let cfar_flat = f.data().chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let cfar_power = f32s(&p, "cfar_power")?;
    let (_, timestamp) = frame_meta(&meta)?;
    Ok(FrameData {
        shape,
        cube: cube_values,
        lidar_xyz: xyz_values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        lidar_label: label.data().to_vec(),
        cfar_flat,
        cfar_power,
        timestamp,
    })
}

/// An opened sequence directory.
#[derive(Clone, Debug)]
pub struct Sequence {
    /// The directory.
    pub dir: PathBuf,
    /// `sequence.json`.
    pub meta: SequenceMeta,
    /// Recorded poses with timestamps.
    pub poses: Vec<tum::Stamped>,
}

impl Sequence {
    /// Reads `DIR/sequence.json` and the poses.
    pub fn open(dir: &Path) -> Result<Sequence> {
        let path = dir.join("sequence.json");
        let text = read_to_string_bounded(&path, "a sequence.json", MAX_SEQUENCE_JSON_BYTES)?;
        let meta: SequenceMeta = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        ensure!(meta.format == FORMAT, "{}: format `{}`, expected `{FORMAT}`", path.display(), meta.format);
        ensure!(meta.version == VERSION, "{}: version {}, this reader knows {VERSION}", path.display(), meta.version);
        let poses = tum::read_bounded(&dir.join(&meta.poses), tum::max_bytes_for(meta.frames))?;
        Ok(Sequence { dir: dir.to_path_buf(), meta, poses })
    }

    /// The sequence-level rules `dataset check` applies: `Err` with the
    /// reason when the configuration itself is invalid (nothing else can be
    /// checked then), else every violated rule (one file and one pose per
    /// frame, `cube.shape` equal to the sensor's, a positive finite noise
    /// power, a positive finite `rate_hz`).
    pub fn problems(&self) -> std::result::Result<Vec<String>, String> {
        let m = &self.meta;
        let cfg = m.preprocess();
        cfg.validate().map_err(|e| format!("sequence.json: configuration: {e}"))?;
        let mut p = Vec::new();
        if !(m.rate_hz.is_finite() && m.rate_hz > 0.0) {
            p.push(format!("rate_hz {} is not a positive finite frame rate", m.rate_hz));
        }
        if !(m.cube.noise_power.is_finite() && m.cube.noise_power > 0.0) {
            p.push(format!("cube.noise_power {} is not a positive finite power", m.cube.noise_power));
        }
        if m.cube.shape != cfg.sensor.shape() {
            p.push(format!("cube.shape {:?} differs from the sensor's {:?}", m.cube.shape, cfg.sensor.shape()));
        }
        if m.frame_files.len() != m.frames {
            p.push(format!("{} frame files listed for {} frames", m.frame_files.len(), m.frames));
        }
        if self.poses.len() != m.frames {
            p.push(format!("{}: {} poses for {} frames", m.poses, self.poses.len(), m.frames));
        }
        Ok(p)
    }

    /// [`Sequence::open`] plus [`Sequence::problems`], for the commands that
    /// consume a sequence: any problem is an error naming `sequence.json`.
    pub fn open_checked(dir: &Path) -> Result<Sequence> {
        let seq = Self::open(dir)?;
        let at = dir.join("sequence.json");
        match seq.problems() {
            Err(e) => bail!("{}: {e}", dir.display()),
            Ok(p) if !p.is_empty() => bail!("{}: {}", at.display(), p.join("; ")),
            Ok(_) => Ok(seq),
        }
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.meta.frame_files.len()
    }

    /// True for a sequence without frames.
    pub fn is_empty(&self) -> bool {
        self.meta.frame_files.is_empty()
    }

    /// Reads frame `i`: a regular file of at most
    /// [`SequenceMeta::max_frame_bytes`], whose metadata states frame `i`
    /// and a finite timestamp, and whose cube is stored as `cube.dtype` says.
    pub fn frame(&self, i: usize) -> Result<FrameData> {
        let name =
            self.meta.frame_files.get(i).with_context(|| format!("frame {i} beyond the {} frames", self.len()))?;
        let path = self.dir.join(name);
        let bytes = read_file_bounded(&path, "a dataset frame file", self.meta.max_frame_bytes())?;
        let (_, header) = SafeTensors::read_metadata(&bytes).with_context(|| format!("decoding {}", path.display()))?;
        let (k, _) = frame_meta(&header).with_context(|| format!("decoding {}", path.display()))?;
        if k != i as u64 {
            bail!("{}: its metadata says frame {k}, but it is listed as frame {i}", path.display());
        }
        let stored = header.info("cube").map(|t| t.dtype);
        let declared = match self.meta.cube.dtype {
            CubeDtype::F32 => Dtype::F32,
            CubeDtype::F16 => Dtype::F16,
        };
        if let Some(d) = stored.filter(|&d| d != declared) {
            bail!(
                "{}: tensor `cube` is stored as {d:?}, but sequence.json's cube.dtype is {:?}",
                path.display(),
                declared
            );
        }
        decode_frame(&bytes).with_context(|| format!("decoding {}", path.display()))
    }

    /// What is wrong with frame `i`'s timestamp `t`: it must be its pose
    /// line's and the format's `i / rate_hz` (a duplicated or missing pose
    /// line shifts every later pose). Comparisons are written so that a NaN
    /// fails them.
    pub fn timestamp_problems(&self, i: usize, t: f64) -> Vec<String> {
        let mut p = Vec::new();
        match self.poses.get(i) {
            Some((tp, _)) if !same_time(*tp, t) => {
                p.push(format!("timestamp {t} differs from its pose's {tp} ({} line {})", self.meta.poses, i + 1))
            }
            Some(_) => {}
            None => p.push(format!("no pose for it in {} ({} poses)", self.meta.poses, self.poses.len())),
        }
        let want = self.meta.expected_timestamp(i);
        if !same_time(want, t) {
            p.push(format!("timestamp {t} is not frame {i} / rate_hz {} = {want} s", self.meta.rate_hz));
        }
        p
    }

    /// Reads frame `i` and checks it against the sequence before use: the
    /// cube's shape is the sensor's and its timestamp is its pose's (a
    /// duplicated or missing pose line would shift every later pose); with
    /// `truth`, also what `dataset check` requires of the ground truth and
    /// the CFAR detections (labels 1..=4, finite points inside the FOV,
    /// strictly ascending in-range `cfar_flat`); without, the cube's values
    /// still (finite, non-negative). The error names the frame, its file,
    /// the tensor and index, and every problem.
    pub fn frame_checked(&self, i: usize, truth: bool) -> Result<FrameData> {
        let frame = self.frame(i)?;
        let sensor = self.meta.preprocess().sensor;
        sensor.validate().map_err(|e| anyhow::anyhow!("sequence.json: sensor: {e}"))?;
        let mut problems = if truth {
            check::frame_errors(&frame, &sensor, &sensor.fov())
        } else {
            check::shape_error(&frame, &sensor).into_iter().chain(check::cube_value_error(&frame)).collect()
        };
        problems.extend(self.timestamp_problems(i, frame.timestamp));
        ensure!(problems.is_empty(), "frame {i} ({}): {}", self.meta.frame_files[i], problems.join("; "));
        Ok(frame)
    }

    /// Recorded pose of frame `i`.
    pub fn pose(&self, i: usize) -> Option<&Pose> {
        self.poses.get(i).map(|(_, p)| p)
    }
}

/// Writes `DIR/NNNNNN.safetensors`; returns the number of saturated f16 values.
pub fn write_frame(dir: &Path, index: usize, frame: &FrameData, dtype: CubeDtype) -> Result<usize> {
    let (bytes, clipped) = encode_frame(frame, index, dtype)?;
    let path = dir.join(frame_file(index));
    std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    Ok(clipped)
}

/// Writes `DIR/sequence.json`.
pub fn write_meta(dir: &Path, meta: &SequenceMeta) -> Result<()> {
    let path = dir.join("sequence.json");
    let text = serde_json::to_string_pretty(meta)?;
    std::fs::write(&path, text + "\n").with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::same_time;

    #[test]
    fn same_time_cannot_pass_vacuously_and_stays_tight_at_epoch_times() {
        assert!(same_time(0.4, 2.0 / 5.0) && same_time(12.0, 12.0 + 5e-7));
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(!same_time(bad, 1.0) && !same_time(1.0, bad) && !same_time(bad, bad));
        }
        // A pose one frame off (0.2 s at 5 Hz) never matches, at any time.
        for t in [0.0, 1e3, 1e6, 1.7e9] {
            assert!(same_time(t, t) && !same_time(t, t + 0.2) && !same_time(t + 0.01, t), "t = {t}");
        }
    }
}
