//! TUM RGB-D trajectory text: one pose per line,
//! `timestamp tx ty tz qx qy qz qw` (seconds, metres, unit quaternion with the
//! scalar last), `world_from_radar`.
//!
//! Fields are separated by spaces or tabs. Blank lines and lines whose first
//! non-blank character is `#` are ignored; text after a `#` on a data line is
//! a comment too. CRLF line ends and a UTF-8 byte order mark are accepted.
//! Quaternions are checked by [`Pose::from_translation_quaternion`]: a norm
//! off 1 by more than [`semradiff_runtime::radar::pose::QUATERNION_NORM_TOLERANCE`]
//! is an error, smaller deviations are renormalised. Every error names the
//! file and the 1-based line.

use super::read_bounded::{read_file_bounded, MAX_TUM_BYTES, MAX_TUM_LINE_BYTES, TUM_SLACK_BYTES};
use semradiff_runtime::radar::Pose;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A timestamp (seconds) and its pose.
pub type Stamped = (f64, Pose);

const FIELDS: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];

/// What is wrong with a trajectory line (or file).
#[derive(Debug, thiserror::Error)]
pub enum TumErrorKind {
    /// The file could not be read or written.
    #[error("{0}")]
    Io(std::io::Error),
    /// The line is not UTF-8 text.
    #[error("not UTF-8 text")]
    NotUtf8,
    /// Not exactly 8 fields.
    #[error("expected 8 fields `timestamp tx ty tz qx qy qz qw`, found {0}")]
    FieldCount(usize),
    /// A field is not a number.
    #[error("field `{field}` is not a number: {text:?}")]
    Number {
        /// Field name (`tx`, `qw`, ...).
        field: &'static str,
        /// The text found.
        text: String,
    },
    /// A NaN or infinite timestamp.
    #[error("timestamp is not finite")]
    Timestamp,
    /// The runtime rejected the pose (non-finite, non-unit quaternion...).
    #[error("{0}")]
    Pose(semradiff_runtime::Error),
}

/// A parse error at a 1-based line of a text.
#[derive(Debug, thiserror::Error)]
#[error("line {line}: {kind}")]
pub struct ParseError {
    /// 1-based line number.
    pub line: usize,
    /// What is wrong.
    pub kind: TumErrorKind,
}

/// A trajectory error naming its file (and line, where there is one).
#[derive(Debug, thiserror::Error)]
#[error("{}{}: {kind}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct TumError {
    /// The file concerned.
    pub path: PathBuf,
    /// 1-based line, `None` for I/O errors.
    pub line: Option<usize>,
    /// What is wrong.
    pub kind: TumErrorKind,
}

/// One data line's eight numbers as written, `[t, tx, ty, tz, qx, qy, qz,
/// qw]` (seconds, metres, unit quaternion scalar last): what
/// [`rows_to_string`] writes back bit for bit.
pub type Row = [f64; 8];

/// Parses one data line's numbers (comments already removed, at least one
/// field): exactly 8 numbers, a finite timestamp.
fn parse_row(text: &str) -> Result<Row, TumErrorKind> {
    let fields: Vec<&str> = text.split_ascii_whitespace().collect();
    if fields.len() != FIELDS.len() {
        return Err(TumErrorKind::FieldCount(fields.len()));
    }
    let mut v = [0.0f64; 8];
    for (i, f) in fields.iter().enumerate() {
        v[i] = f.parse().map_err(|_| TumErrorKind::Number { field: FIELDS[i], text: (*f).to_string() })?;
    }
    if !v[0].is_finite() {
        return Err(TumErrorKind::Timestamp);
    }
    Ok(v)
}

/// The pose of a row, checked by the runtime.
fn pose_of(v: &Row) -> Result<Pose, TumErrorKind> {
    Pose::from_translation_quaternion([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]]).map_err(TumErrorKind::Pose)
}

/// Parses one data line (comments already removed, at least one field).
fn parse_line(text: &str) -> Result<Stamped, TumErrorKind> {
    let v = parse_row(text)?;
    Ok((v[0], pose_of(&v)?))
}

/// Applies `line_fn` to every data line of trajectory text given as bytes
/// (each line must be UTF-8), stopping at the first error.
fn parse_with<T>(bytes: &[u8], line_fn: impl Fn(&str) -> Result<T, TumErrorKind>) -> Result<Vec<T>, ParseError> {
    let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
    let mut out = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = i + 1;
        let text = std::str::from_utf8(raw).map_err(|_| ParseError { line, kind: TumErrorKind::NotUtf8 })?;
        let text = text.split('#').next().unwrap_or_default().trim();
        if text.is_empty() {
            continue;
        }
        out.push(line_fn(text).map_err(|kind| ParseError { line, kind })?);
    }
    Ok(out)
}

/// Parses trajectory text given as bytes (each line must be UTF-8).
pub fn parse(bytes: &[u8]) -> Result<Vec<Stamped>, ParseError> {
    parse_with(bytes, parse_line)
}

/// [`parse`], keeping each line's numbers as written (every row is checked
/// to be a valid pose all the same).
pub fn parse_rows(bytes: &[u8]) -> Result<Vec<Row>, ParseError> {
    parse_with(bytes, |text| {
        let v = parse_row(text)?;
        pose_of(&v)?;
        Ok(v)
    })
}

/// Reads the trajectory file at `path` (a regular file of at most
/// [`MAX_TUM_BYTES`] bytes).
pub fn read(path: &Path) -> Result<Vec<Stamped>, TumError> {
    read_bounded(path, MAX_TUM_BYTES)
}

/// The most bytes a trajectory of `frames` poses may take:
/// [`MAX_TUM_LINE_BYTES`] per pose plus [`TUM_SLACK_BYTES`] for comments,
/// never more than [`MAX_TUM_BYTES`].
pub fn max_bytes_for(frames: usize) -> u64 {
    (frames as u64).saturating_mul(MAX_TUM_LINE_BYTES).saturating_add(TUM_SLACK_BYTES).min(MAX_TUM_BYTES)
}

/// [`read`] of a regular file of at most `max_bytes` bytes (see [`max_bytes_for`]).
pub fn read_bounded(path: &Path, max_bytes: u64) -> Result<Vec<Stamped>, TumError> {
    read_with(path, max_bytes, parse)
}

/// [`read_bounded`], keeping each line's numbers as written ([`parse_rows`]).
pub fn read_rows_bounded(path: &Path, max_bytes: u64) -> Result<Vec<Row>, TumError> {
    read_with(path, max_bytes, parse_rows)
}

fn read_with<T>(
    path: &Path,
    max_bytes: u64,
    parse_fn: fn(&[u8]) -> Result<Vec<T>, ParseError>,
) -> Result<Vec<T>, TumError> {
    let bytes = read_file_bounded(path, "a TUM trajectory", max_bytes).map_err(|e| TumError {
        path: path.to_path_buf(),
        line: None,
        kind: TumErrorKind::Io(e.into_io()),
    })?;
    parse_fn(&bytes).map_err(|e| TumError { path: path.to_path_buf(), line: Some(e.line), kind: e.kind })
}

/// The unit quaternion `[qx, qy, qz, qw]` (with `qw >= 0`) of a pose's rotation.
pub fn quaternion(pose: &Pose) -> [f64; 4] {
    let r = &pose.rotation;
    let trace = r[0][0] + r[1][1] + r[2][2];
    // Shepperd's method: divide by the largest of the four candidates.
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [(r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s, s / 4.0]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [s / 4.0, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s, (r[2][1] - r[1][2]) / s]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [(r[0][1] + r[1][0]) / s, s / 4.0, (r[1][2] + r[2][1]) / s, (r[0][2] - r[2][0]) / s]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [(r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, s / 4.0, (r[1][0] - r[0][1]) / s]
    };
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[3] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / norm)
}

/// Formats poses as TUM text, with a `#` header line. Numbers are written
/// in Rust's shortest round-trip form, so translations and timestamps read
/// back bit for bit.
pub fn to_string(poses: &[Stamped]) -> String {
    let mut out = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (t, pose) in poses {
        let [x, y, z] = pose.translation;
        let [qx, qy, qz, qw] = quaternion(pose);
        // Writing to a String cannot fail.
        let _ = writeln!(out, "{t} {x} {y} {z} {qx} {qy} {qz} {qw}");
    }
    out
}

/// Formats rows as TUM text, with a `#` header line. Every number is
/// written in Rust's shortest round-trip form (`{:?}`: `0.2`, `1e-7`), so
/// any reader with a correctly rounded decimal conversion (Rust's `parse`,
/// C's `strtod`) gets the same f64 bits back.
pub fn rows_to_string(rows: &[Row]) -> String {
    let mut out = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for [t, x, y, z, qx, qy, qz, qw] in rows {
        // Writing to a String cannot fail.
        let _ = writeln!(out, "{t:?} {x:?} {y:?} {z:?} {qx:?} {qy:?} {qz:?} {qw:?}");
    }
    out
}

/// Writes poses to `path` as TUM text (created or truncated).
pub fn write(path: &Path, poses: &[Stamped]) -> Result<(), TumError> {
    std::fs::write(path, to_string(poses)).map_err(|e| TumError {
        path: path.to_path_buf(),
        line: None,
        kind: TumErrorKind::Io(e),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: &Pose, b: &Pose) -> bool {
        let r = a.rotation.iter().flatten().zip(b.rotation.iter().flatten()).all(|(x, y)| (x - y).abs() < 1e-12);
        r && a.translation == b.translation
    }

    #[test]
    fn parses_comments_blank_lines_and_tabs() {
        let text = "\u{feff}# header\n\n1.5 1 2 3 0 0 0 1\r\n  # indented comment\n2.0\t4 5 6 0 0 0.7071067811865476 0.7071067811865476 # yaw 90\n";
        let poses = parse(text.as_bytes()).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[0].0, 1.5);
        assert_eq!(poses[0].1, Pose::from_translation([1.0, 2.0, 3.0]));
        let r = poses[1].1.rotation;
        assert!((r[1][0] - 1.0).abs() < 1e-12 && r[0][0].abs() < 1e-12);
        assert!(parse(b"").unwrap().is_empty());
    }

    #[test]
    fn errors_name_the_line() {
        let case = |text: &str| parse(text.as_bytes()).unwrap_err();
        let e = case("# c\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n");
        assert_eq!(e.line, 3);
        assert!(matches!(e.kind, TumErrorKind::FieldCount(7)));
        let e = case("0 0 0 0 0 0 0 1 9\n");
        assert!(matches!(e.kind, TumErrorKind::FieldCount(9)));
        let e = case("\n0 0 x 0 0 0 0 1\n");
        assert_eq!(e.line, 2);
        assert!(matches!(e.kind, TumErrorKind::Number { field: "ty", .. }));
        assert!(e.to_string().contains("line 2") && e.to_string().contains("`ty`"), "{e}");
        assert!(matches!(case("nan 0 0 0 0 0 0 1").kind, TumErrorKind::Timestamp));
        assert!(matches!(case("0 inf 0 0 0 0 0 1").kind, TumErrorKind::Pose(_)));
        let e = case("0 0 0 0 0 0 0 1.01\n");
        assert!(matches!(e.kind, TumErrorKind::Pose(semradiff_runtime::Error::BadPose { .. })));
        assert!(e.to_string().contains("quaternion"), "{e}");
        // Within tolerance: renormalised.
        assert!(parse(b"0 0 0 0 0 0 0 1.0005").is_ok());
        assert!(matches!(
            parse(b"0 0 0 0 0 0 0 1\n\xff\xfe\n").unwrap_err(),
            ParseError { line: 2, kind: TumErrorKind::NotUtf8 }
        ));
    }

    #[test]
    fn file_errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.tum");
        std::fs::write(&path, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n").unwrap();
        let e = read(&path).unwrap_err();
        assert_eq!(e.line, Some(2));
        assert!(e.to_string().starts_with(&format!("{}:2: ", path.display())), "{e}");
        let e = read(&dir.path().join("missing.tum")).unwrap_err();
        assert!(e.line.is_none() && e.to_string().contains("missing.tum"), "{e}");
        // A file longer than its frame count allows is refused unread.
        std::fs::write(&path, "0 0 0 0 0 0 0 1\n").unwrap();
        assert_eq!(read_bounded(&path, max_bytes_for(1)).unwrap().len(), 1);
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(max_bytes_for(3) + 1).unwrap();
        let e = read_bounded(&path, max_bytes_for(3)).unwrap_err();
        assert!(e.line.is_none() && e.to_string().contains("poses.tum"), "{e}");
        assert!(e.to_string().contains(&format!("over the limit of {} bytes", max_bytes_for(3))), "{e}");
        assert_eq!(max_bytes_for(usize::MAX), MAX_TUM_BYTES);
    }

    #[test]
    fn write_read_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.tum");
        let h = |deg: f64| (deg.to_radians() / 2.0).sin_cos();
        let mut poses = Vec::new();
        for (i, q) in [
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, h(90.0).0, h(90.0).1],
            [h(179.9).0, 0.0, 0.0, h(179.9).1],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.5, -0.5, 0.5, -0.5],
            [0.1, 0.2, 0.3, (1.0f64 - 0.14).sqrt()],
        ]
        .iter()
        .enumerate()
        {
            let t = [i as f64 * 0.1, -1.0 / 3.0, 1e-9];
            poses.push((1e9 + i as f64 * 0.2, Pose::from_translation_quaternion(t, *q).unwrap()));
        }
        write(&path, &poses).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.len(), poses.len());
        for ((t0, p0), (t1, p1)) in poses.iter().zip(&back) {
            assert_eq!(t0, t1);
            assert!(close(p0, p1), "{p0:?} vs {p1:?}");
            let q = quaternion(p1);
            assert!(q[3] >= 0.0 && (q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn rows_keep_the_numbers_as_written_and_round_trip_bit_for_bit() {
        // Quaternions that are not exactly unit: the pose renormalises them,
        // the rows keep them, so a second parse gives the same pose bits.
        let h = 0.5f64.sqrt();
        let rows: Vec<Row> = vec![
            [0.0, 1.0 / 3.0, -2e-9, 1e300, 0.0, 0.0, h, h],
            [0.2, -0.0, 5e-324, 7.25, 0.1, 0.2, 0.3, 0.9273618495495703],
            [1.7e9, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0004],
        ];
        let text = rows_to_string(&rows);
        let back = parse_rows(text.as_bytes()).unwrap();
        assert_eq!(back.len(), rows.len());
        for (a, b) in rows.iter().zip(&back) {
            assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits), "{text}");
        }
        let poses = parse(text.as_bytes()).unwrap();
        for (row, (t, pose)) in rows.iter().zip(&poses) {
            assert_eq!(t.to_bits(), row[0].to_bits());
            assert_eq!(*pose, pose_of(row).unwrap());
        }
        // Every line stays far below the line limit (no 300-digit numbers).
        assert!(text.lines().all(|l| l.len() < 200), "{text}");
        // Rows are checked as poses too, with the line of the bad one.
        let e = parse_rows(b"0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(matches!(e.kind, TumErrorKind::Pose(_)), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = parse(&bytes);
        }

        #[test]
        fn random_text_never_panics(text in "[0-9eE.+\\-naifNI #\t\r\n]{0,200}") {
            let _ = parse(text.as_bytes());
        }
    }
}
