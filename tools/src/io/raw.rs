//! Raw little-endian f32 arrays with a JSON sidecar.
//!
//! A raw cube is two files side by side: `NAME.bin`, exactly
//! `prod(shape) * 4` bytes of little-endian IEEE 754 f32 values in C
//! (row-major) order with no header, and `NAME.json`, its description:
//!
//! ```json
//! {"shape": [166, 94, 177], "dtype": "f32", "order": "C"}
//! ```
//!
//! All three keys are required and no others are allowed; `dtype` must be
//! `"f32"` and `order` `"C"`. For a spherical cube the shape is `[R, E, A]`
//! (index order `[range][elevation][azimuth]`), the same as a `.npy` cube.

use super::read_bounded::{open_regular, read_file_bounded, read_to_string_bounded, MAX_ARRAY_BYTES, MAX_JSON_BYTES};
use super::{element_count, Array};
use serde::{Deserialize, Serialize};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The JSON sidecar of a raw array.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    /// Extent of every axis, slowest first.
    pub shape: Vec<usize>,
    /// Element type; only `"f32"`.
    pub dtype: String,
    /// Memory order; only `"C"`.
    pub order: String,
}

/// What is wrong with a raw array or its sidecar.
#[derive(Debug, thiserror::Error)]
pub enum RawErrorKind {
    /// A file could not be opened, read or written.
    #[error("{0}")]
    Io(std::io::Error),
    /// The `.json` sidecar next to the `.bin` file does not exist.
    #[error("missing JSON sidecar {} (a raw cube NAME.bin needs NAME.json with shape, dtype and order)", .0.display())]
    MissingSidecar(PathBuf),
    /// The sidecar is not valid JSON of the expected form.
    #[error("bad sidecar: {0}")]
    Sidecar(serde_json::Error),
    /// A `dtype` other than `"f32"`.
    #[error("unsupported dtype \"{0}\" (only \"f32\")")]
    UnsupportedDtype(String),
    /// An `order` other than `"C"`.
    #[error("unsupported order \"{0}\" (only \"C\", row-major)")]
    UnsupportedOrder(String),
    /// The product of the shape overflows.
    #[error("shape {0:?} is too large")]
    ShapeOverflow(Vec<usize>),
    /// The `.bin` file's length does not match the sidecar's shape.
    #[error("shape {shape:?} needs {expected} bytes, the file holds {got}")]
    DataSize {
        /// The sidecar's shape.
        shape: Vec<usize>,
        /// `prod(shape) * 4`.
        expected: u64,
        /// File length.
        got: u64,
    },
    /// Writing: the data length does not match the shape.
    #[error("cannot write {got} elements as shape {shape:?}")]
    ShapeMismatch {
        /// The shape asked for.
        shape: Vec<usize>,
        /// Elements given.
        got: usize,
    },
}

/// A raw-array error naming its file (the `.bin` or the `.json`).
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct RawError {
    /// The file concerned.
    pub path: PathBuf,
    /// What is wrong.
    pub kind: RawErrorKind,
}

fn err(path: &Path, kind: RawErrorKind) -> RawError {
    RawError { path: path.to_path_buf(), kind }
}

/// The sidecar of `bin`: the same path with the extension `.json`.
pub fn sidecar_path(bin: &Path) -> PathBuf {
    bin.with_extension("json")
}

/// Parses and checks sidecar text.
pub fn parse_sidecar(text: &str) -> Result<Sidecar, RawErrorKind> {
    let s: Sidecar = serde_json::from_str(text).map_err(RawErrorKind::Sidecar)?;
    if s.dtype != "f32" {
        return Err(RawErrorKind::UnsupportedDtype(s.dtype));
    }
    if s.order != "C" {
        return Err(RawErrorKind::UnsupportedOrder(s.order));
    }
    if element_count(&s.shape).and_then(|n| n.checked_mul(4)).is_none() {
        return Err(RawErrorKind::ShapeOverflow(s.shape));
    }
    Ok(s)
}

/// Reads and checks the sidecar of `bin` and checks the length of `bin`
/// against it, without reading the data. Returns the shape.
pub fn read_header(bin: &Path) -> Result<Vec<usize>, RawError> {
    let json = sidecar_path(bin);
    let text = read_to_string_bounded(&json, "a raw cube's JSON sidecar", MAX_JSON_BYTES).map_err(|e| {
        let e = e.into_io();
        match e.kind() {
            std::io::ErrorKind::NotFound => err(bin, RawErrorKind::MissingSidecar(json.clone())),
            _ => err(&json, RawErrorKind::Io(e)),
        }
    })?;
    let sidecar = parse_sidecar(&text).map_err(|k| err(&json, k))?;
    // Only a regular file's length is looked at (a FIFO is refused here, not read).
    let (_, got) =
        open_regular(bin, "a raw f32 array", MAX_ARRAY_BYTES).map_err(|e| err(bin, RawErrorKind::Io(e.into_io())))?;
    check_len(bin, &sidecar.shape, got)?;
    Ok(sidecar.shape)
}

fn check_len(bin: &Path, shape: &[usize], got: u64) -> Result<(), RawError> {
    // parse_sidecar checked that this does not overflow.
    let expected = element_count(shape).unwrap_or(usize::MAX) as u64 * 4;
    if got != expected {
        return Err(err(bin, RawErrorKind::DataSize { shape: shape.to_vec(), expected, got }));
    }
    Ok(())
}

/// Reads the raw f32 array `bin` described by its sidecar.
pub fn read_f32(bin: &Path) -> Result<Array<f32>, RawError> {
    let shape = read_header(bin)?;
    // Exactly the bytes the sidecar implies (checked against the length above).
    let expected = element_count(&shape).unwrap_or(usize::MAX) as u64 * 4;
    let bytes = read_file_bounded(bin, "a raw f32 array of its sidecar's shape", expected)
        .map_err(|e| err(bin, RawErrorKind::Io(e.into_io())))?;
    // The file may have changed since its length was checked.
    check_len(bin, &shape, bytes.len() as u64)?;
    let data = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(Array { shape, data })
}

/// Writes `data` as `bin` plus its sidecar (both created or truncated).
pub fn write_f32(bin: &Path, shape: &[usize], data: &[f32]) -> Result<(), RawError> {
    if element_count(shape) != Some(data.len()) {
        return Err(err(bin, RawErrorKind::ShapeMismatch { shape: shape.to_vec(), got: data.len() }));
    }
    let sidecar = Sidecar { shape: shape.to_vec(), dtype: "f32".into(), order: "C".into() };
    let json = sidecar_path(bin);
    let text = serde_json::to_string(&sidecar).map_err(|e| err(&json, RawErrorKind::Sidecar(e)))?;
    std::fs::write(&json, text + "\n").map_err(|e| err(&json, RawErrorKind::Io(e)))?;
    let file = std::fs::File::create(bin).map_err(|e| err(bin, RawErrorKind::Io(e)))?;
    let mut w = BufWriter::new(file);
    data.iter()
        .try_for_each(|v| w.write_all(&v.to_le_bytes()))
        .and_then(|_| w.flush())
        .map_err(|e| err(bin, RawErrorKind::Io(e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("cube.bin");
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        write_f32(&bin, &[2, 3, 4], &data).unwrap();
        let text = std::fs::read_to_string(dir.path().join("cube.json")).unwrap();
        assert_eq!(text.trim(), r#"{"shape":[2,3,4],"dtype":"f32","order":"C"}"#);
        assert_eq!(std::fs::metadata(&bin).unwrap().len(), 96);
        assert_eq!(read_header(&bin).unwrap(), vec![2, 3, 4]);
        let a = read_f32(&bin).unwrap();
        assert_eq!((a.shape, a.data), (vec![2, 3, 4], data));
        assert!(matches!(write_f32(&bin, &[5], &[1.0]).unwrap_err().kind, RawErrorKind::ShapeMismatch { .. }));
    }

    #[test]
    fn bad_sidecars_and_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("c.bin");
        std::fs::write(&bin, [0u8; 8]).unwrap();
        let e = read_f32(&bin).unwrap_err();
        assert!(matches!(e.kind, RawErrorKind::MissingSidecar(_)));
        assert!(e.to_string().contains("c.bin") && e.to_string().contains("c.json"), "{e}");

        let json = dir.path().join("c.json");
        let case = |text: &str| {
            std::fs::write(&json, text).unwrap();
            read_header(&bin).unwrap_err()
        };
        let e = case(r#"{"shape":[3],"dtype":"f32","order":"C"}"#);
        assert!(matches!(e.kind, RawErrorKind::DataSize { expected: 12, got: 8, .. }));
        assert!(e.to_string().contains("c.bin"));
        let e = case(r#"{"shape":[2],"dtype":"f64","order":"C"}"#);
        assert!(matches!(e.kind, RawErrorKind::UnsupportedDtype(_)) && e.to_string().contains("c.json"));
        assert!(matches!(case(r#"{"shape":[2],"dtype":"f32","order":"F"}"#).kind, RawErrorKind::UnsupportedOrder(_)));
        assert!(matches!(case(r#"{"shape":[2],"dtype":"f32"}"#).kind, RawErrorKind::Sidecar(_)));
        assert!(matches!(case(r#"{"shape":[2],"dtype":"f32","order":"C","x":1}"#).kind, RawErrorKind::Sidecar(_)));
        assert!(matches!(case(r#"{"shape":[-2],"dtype":"f32","order":"C"}"#).kind, RawErrorKind::Sidecar(_)));
        assert!(matches!(case("not json").kind, RawErrorKind::Sidecar(_)));
        let huge = format!(r#"{{"shape":[{},4],"dtype":"f32","order":"C"}}"#, usize::MAX / 2);
        assert!(matches!(case(&huge).kind, RawErrorKind::ShapeOverflow(_)));
        std::fs::write(&json, r#"{"shape":[2],"dtype":"f32","order":"C"}"#).unwrap();
        assert_eq!(read_f32(&bin).unwrap().data, [0.0, 0.0]);
        std::fs::remove_file(&bin).unwrap();
        assert!(matches!(read_f32(&bin).unwrap_err().kind, RawErrorKind::Io(_)));
    }
}
