//! `semradiff dataset export`: a sequence's cubes and poses as the plain
//! files `semradiff preprocess` (and the C examples of `targets/capi`) take:
//!
//! ```text
//! OUT/NNNNNN.npy   frame i's cube, float32 little-endian ('<f4'), shape [R, E, A], C order:
//!                  exactly the values `semradiff run` pushes for frame i, bit for bit
//! OUT/poses.tum    `t tx ty tz qx qy qz qw` per frame (world_from_radar, seconds / metres),
//!                  the sequence's own numbers in shortest round-trip form
//! OUT/sensor.json  the sequence's pre-processing configuration (`preprocess --sensor FILE.json`)
//! OUT/export.json  what was exported: source, frames, cube dtype / shape / order
//! ```
//!
//! Every frame is read and checked as `semradiff run` reads it
//! ([`Sequence::frame_checked`] without the ground-truth checks); the poses
//! are the sequence's pose lines as written (not recomputed from the
//! rotation matrix), so `Pose::from_translation_quaternion` of an exported
//! line is the very pose `semradiff run` uses. Outputs are staged and
//! published only when every frame succeeded ([`crate::io::out_dir`]).

use super::Sequence;
use crate::io::npy;
use crate::io::out_dir::{OutDir, Staging};
use crate::io::tum;
use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;
use std::path::Path;

/// `format` value of `export.json`.
pub const FORMAT: &str = "semradiff-export";
/// Current `export.json` version.
pub const VERSION: u32 = 1;
/// The pose file written.
pub const POSES_FILE: &str = "poses.tum";
/// The configuration file written (`semradiff preprocess --sensor`).
pub const SENSOR_FILE: &str = "sensor.json";

/// The cube file of frame `i`: `NNNNNN.npy`.
pub fn cube_file(i: usize) -> String {
    format!("{i:06}.npy")
}

/// The exported cubes' description in `export.json`.
#[derive(Clone, Debug, Serialize)]
pub struct CubeInfo {
    /// Always `"<f4"` (float32, little endian).
    pub dtype: &'static str,
    /// `[R, E, A]`: range, elevation, azimuth bins.
    pub shape: [usize; 3],
    /// Always `"range,elevation,azimuth"` (C order: azimuth fastest).
    pub order: &'static str,
}

/// `export.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// [`FORMAT`].
    pub format: &'static str,
    /// [`VERSION`].
    pub version: u32,
    /// Tool and version that wrote it.
    pub generator: String,
    /// The sequence directory, as given.
    pub sequence: String,
    /// Frames exported (`NNNNNN.npy` for NNNNNN in `0..frames`).
    pub frames: usize,
    /// The cube files' element type, shape and axis order.
    pub cube: CubeInfo,
    /// [`POSES_FILE`].
    pub poses: &'static str,
    /// [`SENSOR_FILE`].
    pub sensor: &'static str,
}

/// Exports the first `frames` frames of the sequence at `seq_dir` (all of
/// them when `None` or more than it holds) to `out` (must not exist or be
/// empty unless `force`).
pub fn export(seq_dir: &Path, out: &Path, frames: Option<usize>, force: bool) -> Result<Summary> {
    let seq = Sequence::open_checked(seq_dir)?;
    let frames = frames.unwrap_or(seq.len()).min(seq.len());
    if frames == 0 {
        bail!("{}: no frames to export", seq_dir.display());
    }
    // The pose lines as written; parsed the way `Sequence::open` parses
    // them, so row i is the pose `semradiff run` uses for frame i.
    let pose_path = seq.dir.join(&seq.meta.poses);
    let rows = tum::read_rows_bounded(&pose_path, tum::max_bytes_for(seq.meta.frames))?;
    ensure!(rows.len() >= frames, "{}: {} poses for {frames} frames", pose_path.display(), rows.len());
    let out_dir = OutDir::check(out, force, &[seq_dir])?;
    let staging = Staging::create(&out_dir)?;
    let shape = seq.meta.preprocess().sensor.shape();
    for i in 0..frames {
        let frame = seq.frame_checked(i, false)?;
        npy::write(&staging.path.join(cube_file(i)), &shape, &frame.cube).with_context(|| format!("frame {i}"))?;
    }
    let text = tum::rows_to_string(&rows[..frames]);
    crate::io::out_dir::write_file_atomic(&staging.path.join(POSES_FILE), text.as_bytes())?;
    let sensor = serde_json::to_string_pretty(&seq.meta.config)?;
    crate::io::out_dir::write_file_atomic(&staging.path.join(SENSOR_FILE), (sensor + "\n").as_bytes())?;
    let summary = Summary {
        format: FORMAT,
        version: VERSION,
        generator: format!("semradiff dataset export {}", env!("CARGO_PKG_VERSION")),
        sequence: seq_dir.display().to_string(),
        frames,
        cube: CubeInfo { dtype: npy::Dtype::F32.descr(), shape, order: "range,elevation,azimuth" },
        poses: POSES_FILE,
        sensor: SENSOR_FILE,
    };
    let text = serde_json::to_string_pretty(&summary)?;
    crate::io::out_dir::write_file_atomic(&staging.path.join("export.json"), (text + "\n").as_bytes())?;
    staging.commit(&out_dir)?;
    Ok(summary)
}
