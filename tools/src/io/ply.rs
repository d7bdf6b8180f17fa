//! PLY point clouds, column based: a [`PlyWriter`] holds one `vertex`
//! element with any number of named scalar properties, each given as a whole
//! column, and writes it as ASCII or binary little endian.
//!
//! ```no_run
//! # use semradiff_tools::io::ply::{Column, PlyFormat, PlyWriter};
//! let xyz = [[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]];
//! let mut ply = PlyWriter::from_points(&xyz);
//! ply.add("intensity", Column::F32(vec![0.5, 1.0]))?;
//! ply.add("label", Column::U8(vec![1, 3]))?;
//! ply.add_rgb(&[[255, 0, 0], [0, 255, 0]])?;
//! ply.write_file("cloud.ply".as_ref(), PlyFormat::BinaryLittleEndian)?;
//! # Ok::<(), semradiff_tools::io::ply::PlyError>(())
//! ```
//!
//! Property types are written with the classic names (`float`, `int`,
//! `uint`, `uchar`) that every viewer reads. [`read`] reads back the subset
//! this writer produces (one `vertex` element of scalar properties), for
//! tests and tools.

use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// On-disk encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyFormat {
    /// `format ascii 1.0`: one vertex per line.
    Ascii,
    /// `format binary_little_endian 1.0`: packed records.
    BinaryLittleEndian,
}

/// One property's values for every vertex.
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    /// `float` (f32).
    F32(Vec<f32>),
    /// `int` (i32).
    I32(Vec<i32>),
    /// `uint` (u32).
    U32(Vec<u32>),
    /// `uchar` (u8): labels, colours.
    U8(Vec<u8>),
}

impl Column {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Column::F32(v) => v.len(),
            Column::I32(v) => v.len(),
            Column::U32(v) => v.len(),
            Column::U8(v) => v.len(),
        }
    }

    /// True when the column holds no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The PLY type name.
    pub fn type_name(&self) -> &'static str {
        match self {
            Column::F32(_) => "float",
            Column::I32(_) => "int",
            Column::U32(_) => "uint",
            Column::U8(_) => "uchar",
        }
    }

    /// Value `i` as f64 (exact for every variant).
    pub fn get_f64(&self, i: usize) -> Option<f64> {
        match self {
            Column::F32(v) => v.get(i).map(|&x| x as f64),
            Column::I32(v) => v.get(i).map(|&x| x as f64),
            Column::U32(v) => v.get(i).map(|&x| x as f64),
            Column::U8(v) => v.get(i).map(|&x| x as f64),
        }
    }

    fn write_ascii(&self, i: usize, out: &mut String) {
        // Writing to a String cannot fail.
        let _ = match self {
            Column::F32(v) => write!(out, "{}", v[i]),
            Column::I32(v) => write!(out, "{}", v[i]),
            Column::U32(v) => write!(out, "{}", v[i]),
            Column::U8(v) => write!(out, "{}", v[i]),
        };
    }

    fn write_le(&self, i: usize, out: &mut Vec<u8>) {
        match self {
            Column::F32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
            Column::I32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
            Column::U32(v) => out.extend_from_slice(&v[i].to_le_bytes()),
            Column::U8(v) => out.push(v[i]),
        }
    }
}

/// What is wrong with a PLY column set or file.
#[derive(Debug, thiserror::Error)]
pub enum PlyErrorKind {
    /// A file could not be read or written.
    #[error("{0}")]
    Io(std::io::Error),
    /// A column's length differs from the vertex count.
    #[error("property `{name}` has {got} values, expected {expected}")]
    Length {
        /// Property name.
        name: String,
        /// Vertex count.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A property name that is empty, not ASCII, or holds white space.
    #[error("invalid property name {0:?}")]
    BadName(String),
    /// Two properties with the same name.
    #[error("property `{0}` is given twice")]
    Duplicate(String),
    /// Reading: the file is not a PLY file this module reads.
    #[error("malformed PLY: {0}")]
    Malformed(String),
}

/// A PLY error, naming the file where there is one.
#[derive(Debug, thiserror::Error)]
#[error("{}{kind}", path.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default())]
pub struct PlyError {
    /// The file concerned (`None` while building columns).
    pub path: Option<PathBuf>,
    /// What is wrong.
    pub kind: PlyErrorKind,
}

impl From<PlyErrorKind> for PlyError {
    fn from(kind: PlyErrorKind) -> Self {
        PlyError { path: None, kind }
    }
}

fn at(path: &Path) -> impl Fn(PlyErrorKind) -> PlyError + '_ {
    move |kind| PlyError { path: Some(path.to_path_buf()), kind }
}

/// A `vertex` element built column by column.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlyWriter {
    len: usize,
    comments: Vec<String>,
    columns: Vec<(String, Column)>,
}

impl PlyWriter {
    /// An element of `len` vertices with no properties yet.
    pub fn new(len: usize) -> Self {
        PlyWriter { len, ..PlyWriter::default() }
    }

    /// `x`, `y`, `z` (float) columns from points.
    pub fn from_points(xyz: &[[f32; 3]]) -> Self {
        let mut w = PlyWriter::new(xyz.len());
        for (axis, name) in ["x", "y", "z"].iter().enumerate() {
            let col = Column::F32(xyz.iter().map(|p| p[axis]).collect());
            w.columns.push(((*name).to_string(), col));
        }
        w
    }

    /// Vertex count.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when there are no vertices.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds a `comment` header line (line breaks become spaces).
    pub fn comment(&mut self, text: &str) -> &mut Self {
        self.comments.push(text.replace(['\n', '\r'], " "));
        self
    }

    /// Adds a property column; its length must be the vertex count and its
    /// name new, ASCII and free of white space.
    pub fn add(&mut self, name: &str, column: Column) -> Result<&mut Self, PlyError> {
        if name.is_empty() || !name.is_ascii() || name.bytes().any(|b| b.is_ascii_whitespace() || b.is_ascii_control())
        {
            return Err(PlyErrorKind::BadName(name.to_string()).into());
        }
        if self.columns.iter().any(|(n, _)| n == name) {
            return Err(PlyErrorKind::Duplicate(name.to_string()).into());
        }
        if column.len() != self.len {
            return Err(PlyErrorKind::Length { name: name.to_string(), expected: self.len, got: column.len() }.into());
        }
        self.columns.push((name.to_string(), column));
        Ok(self)
    }

    /// Adds `red`, `green`, `blue` (uchar) columns.
    pub fn add_rgb(&mut self, rgb: &[[u8; 3]]) -> Result<&mut Self, PlyError> {
        for (i, name) in ["red", "green", "blue"].iter().enumerate() {
            self.add(name, Column::U8(rgb.iter().map(|c| c[i]).collect()))?;
        }
        Ok(self)
    }

    /// The columns, in order.
    pub fn columns(&self) -> &[(String, Column)] {
        &self.columns
    }

    fn header(&self, format: PlyFormat) -> String {
        let mut h = String::from("ply\n");
        let f = match format {
            PlyFormat::Ascii => "ascii",
            PlyFormat::BinaryLittleEndian => "binary_little_endian",
        };
        let _ = writeln!(h, "format {f} 1.0");
        for c in &self.comments {
            let _ = writeln!(h, "comment {c}");
        }
        let _ = writeln!(h, "element vertex {}", self.len);
        for (name, col) in &self.columns {
            let _ = writeln!(h, "property {} {name}", col.type_name());
        }
        h.push_str("end_header\n");
        h
    }

    /// Writes the whole file to `w`.
    pub fn write_to<W: Write>(&self, mut w: W, format: PlyFormat) -> std::io::Result<()> {
        w.write_all(self.header(format).as_bytes())?;
        match format {
            PlyFormat::Ascii => {
                let mut line = String::new();
                for i in 0..self.len {
                    line.clear();
                    for (j, (_, col)) in self.columns.iter().enumerate() {
                        if j > 0 {
                            line.push(' ');
                        }
                        col.write_ascii(i, &mut line);
                    }
                    line.push('\n');
                    w.write_all(line.as_bytes())?;
                }
            }
            PlyFormat::BinaryLittleEndian => {
                let mut record = Vec::new();
                for i in 0..self.len {
                    record.clear();
                    for (_, col) in &self.columns {
                        col.write_le(i, &mut record);
                    }
                    w.write_all(&record)?;
                }
            }
        }
        w.flush()
    }

    /// Writes the file `path` (created or truncated).
    pub fn write_file(&self, path: &Path, format: PlyFormat) -> Result<(), PlyError> {
        let file = std::fs::File::create(path).map_err(|e| at(path)(PlyErrorKind::Io(e)))?;
        self.write_to(BufWriter::new(file), format).map_err(|e| at(path)(PlyErrorKind::Io(e)))
    }
}

/// Reads the one-`vertex`-element PLY files [`PlyWriter`] writes (ASCII or
/// binary little endian; `float`/`int`/`uint`/`uchar` and their
/// `float32`/`int32`/`uint32`/`uint8` spellings).
pub fn read(path: &Path) -> Result<(PlyFormat, PlyWriter), PlyError> {
    let bytes = super::read_bounded::read_file_bounded(path, "a PLY file", super::read_bounded::MAX_PLY_BYTES)
        .map_err(|e| at(path)(PlyErrorKind::Io(e.into_io())))?;
    parse(&bytes).map_err(at(path))
}

/// [`read`] on bytes.
pub fn parse(bytes: &[u8]) -> Result<(PlyFormat, PlyWriter), PlyErrorKind> {
    let bad = |s: &str| PlyErrorKind::Malformed(s.to_string());
    let end = b"end_header\n";
    let header_end =
        bytes.windows(end.len()).position(|w| w == end).ok_or_else(|| bad("no end_header line"))? + end.len();
    let header = std::str::from_utf8(&bytes[..header_end]).map_err(|_| bad("header is not text"))?;
    let mut lines = header.lines();
    if lines.next() != Some("ply") {
        return Err(bad("missing `ply` magic line"));
    }
    let format = match lines.next() {
        Some("format ascii 1.0") => PlyFormat::Ascii,
        Some("format binary_little_endian 1.0") => PlyFormat::BinaryLittleEndian,
        _ => return Err(bad("unsupported format line")),
    };
    let mut len = None;
    let mut props: Vec<(String, Column)> = Vec::new();
    let mut comments = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["comment", ..] => comments.push(line.strip_prefix("comment ").unwrap_or_default().to_string()),
            ["element", "vertex", n] if len.is_none() => {
                len = Some(n.parse::<usize>().map_err(|_| bad("bad vertex count"))?);
            }
            ["property", ty, name] if len.is_some() => {
                let col = match *ty {
                    "float" | "float32" => Column::F32(Vec::new()),
                    "int" | "int32" => Column::I32(Vec::new()),
                    "uint" | "uint32" => Column::U32(Vec::new()),
                    "uchar" | "uint8" => Column::U8(Vec::new()),
                    _ => return Err(bad("unsupported property type")),
                };
                props.push(((*name).to_string(), col));
            }
            ["end_header"] => break,
            _ => return Err(PlyErrorKind::Malformed(format!("unsupported header line {line:?}"))),
        }
    }
    let len = len.ok_or_else(|| bad("no vertex element"))?;
    let body = &bytes[header_end..];
    match format {
        PlyFormat::Ascii => {
            let text = std::str::from_utf8(body).map_err(|_| bad("body is not text"))?;
            let mut words = text.split_ascii_whitespace();
            for _ in 0..len {
                for (_, col) in props.iter_mut() {
                    let w = words.next().ok_or_else(|| bad("too few values"))?;
                    let e = || bad("bad value");
                    match col {
                        Column::F32(v) => v.push(w.parse().map_err(|_| e())?),
                        Column::I32(v) => v.push(w.parse().map_err(|_| e())?),
                        Column::U32(v) => v.push(w.parse().map_err(|_| e())?),
                        Column::U8(v) => v.push(w.parse().map_err(|_| e())?),
                    }
                }
            }
            if words.next().is_some() {
                return Err(bad("trailing values"));
            }
        }
        PlyFormat::BinaryLittleEndian => {
            let record: usize = props.iter().map(|(_, c)| if matches!(c, Column::U8(_)) { 1 } else { 4 }).sum();
            if Some(body.len()) != record.checked_mul(len) {
                return Err(bad("body length does not match the header"));
            }
            let mut pos = 0;
            for _ in 0..len {
                for (_, col) in props.iter_mut() {
                    let four = |p: usize| [body[p], body[p + 1], body[p + 2], body[p + 3]];
                    match col {
                        Column::F32(v) => v.push(f32::from_le_bytes(four(pos))),
                        Column::I32(v) => v.push(i32::from_le_bytes(four(pos))),
                        Column::U32(v) => v.push(u32::from_le_bytes(four(pos))),
                        Column::U8(v) => v.push(body[pos]),
                    }
                    pos += if matches!(col, Column::U8(_)) { 1 } else { 4 };
                }
            }
        }
    }
    let mut w = PlyWriter::new(len);
    w.comments = comments;
    for (name, col) in props {
        w.add(&name, col).map_err(|e| e.kind)?;
    }
    Ok((format, w))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PlyWriter {
        let mut w = PlyWriter::from_points(&[[1.0, 2.0, 3.0], [-0.5, 1e-7, 40.0], [0.0, 0.0, 0.0]]);
        w.comment("made by a test\nwith two lines");
        w.add("intensity", Column::F32(vec![0.25, 1.0, 0.0])).unwrap();
        w.add("label", Column::U8(vec![0, 4, 255])).unwrap();
        w.add("id", Column::I32(vec![-1, 0, i32::MAX])).unwrap();
        w.add("key", Column::U32(vec![u32::MAX, 1, 2])).unwrap();
        w.add_rgb(&[[255, 0, 0], [0, 255, 0], [0, 0, 255]]).unwrap();
        w
    }

    #[test]
    fn ascii_and_binary_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let w = sample();
        for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
            let path = dir.path().join("c.ply");
            w.write_file(&path, format).unwrap();
            let (f, back) = read(&path).unwrap();
            assert_eq!(f, format);
            assert_eq!(back, PlyWriter { comments: vec!["made by a test with two lines".into()], ..w.clone() });
        }
        let mut ascii = Vec::new();
        w.write_to(&mut ascii, PlyFormat::Ascii).unwrap();
        let text = String::from_utf8(ascii).unwrap();
        assert!(text.starts_with(
            "ply\nformat ascii 1.0\ncomment made by a test with two lines\nelement vertex 3\nproperty float x\n"
        ));
        assert!(text.contains("property uchar label\n") && text.ends_with("end_header\n1 2 3 0.25 0 -1 4294967295 255 0 0\n-0.5 0.0000001 40 1 4 0 1 0 255 0\n0 0 0 0 255 2147483647 2 0 0 255\n"), "{text}");
        let mut bin = Vec::new();
        w.write_to(&mut bin, PlyFormat::BinaryLittleEndian).unwrap();
        let header_len = bin.windows(11).position(|x| x == b"end_header\n").unwrap() + 11;
        assert_eq!(bin.len() - header_len, 3 * (3 * 4 + 4 + 1 + 4 + 4 + 3));
    }

    #[test]
    fn empty_clouds_are_valid() {
        let w = PlyWriter::from_points(&[]);
        let mut out = Vec::new();
        w.write_to(&mut out, PlyFormat::BinaryLittleEndian).unwrap();
        let (_, back) = parse(&out).unwrap();
        assert_eq!((back.len(), back.columns().len()), (0, 3));
    }

    #[test]
    fn bad_columns_are_errors() {
        let mut w = PlyWriter::from_points(&[[0.0; 3]; 2]);
        assert!(matches!(
            w.add("a", Column::F32(vec![1.0])).unwrap_err().kind,
            PlyErrorKind::Length { expected: 2, got: 1, .. }
        ));
        assert!(matches!(w.add("x", Column::U8(vec![1, 2])).unwrap_err().kind, PlyErrorKind::Duplicate(_)));
        for name in ["", "two words", "tab\t", "caf\u{e9}"] {
            assert!(matches!(w.add(name, Column::U8(vec![1, 2])).unwrap_err().kind, PlyErrorKind::BadName(_)));
        }
        assert_eq!(w.columns().len(), 3);
    }

    #[test]
    fn malformed_files_are_errors() {
        let mut good = Vec::new();
        sample().write_to(&mut good, PlyFormat::BinaryLittleEndian).unwrap();
        assert!(parse(&good[..good.len() - 1]).is_err());
        assert!(parse(b"ply\nformat binary_big_endian 1.0\nend_header\n").is_err());
        assert!(parse(b"not a ply").is_err());
        assert!(parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n").is_err());
        assert!(parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty double x\nend_header\n1\n").is_err());
        let e = read(Path::new("definitely/missing.ply")).unwrap_err();
        assert!(e.to_string().contains("missing.ply"));
    }
}
