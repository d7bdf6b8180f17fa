//! File formats, one module per format.
//!
//! | module | format |
//! |---|---|
//! | [`npy`] | NumPy `.npy` v1.0 / v2.0 (`<f4`, `<i4`, `|u1`, C order) |
//! | [`raw`] | raw little-endian f32 cube `NAME.bin` + JSON sidecar `NAME.json` |
//! | [`cube`] | a directory of spherical cubes (`*.npy` and/or `*.bin`) |
//! | [`tum`] | TUM trajectory text (`t tx ty tz qx qy qz qw`) |
//! | [`ply`] | PLY point clouds (ASCII and binary little endian), column based |
//! | [`sensor_json`] | JSON mirror of the runtime's `PreprocessConfig` |
//! | [`out_dir`] | output directories written atomically (staging + rename) |
//!
//! Every error type names the file it is about.

pub mod cube;
pub mod npy;
pub mod out_dir;
pub mod ply;
pub mod raw;
pub mod sensor_json;
pub mod tum;

/// A dense array in C (row-major) order: `data.len()` is the product of `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    /// Extent of every axis, slowest first.
    pub shape: Vec<usize>,
    /// The elements, row-major.
    pub data: Vec<T>,
}

/// Product of `shape`, or `None` on overflow (the empty shape is a scalar: 1).
pub fn element_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}
