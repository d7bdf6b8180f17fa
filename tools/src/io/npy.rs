//! NumPy `.npy` files, format versions 1.0 and 2.0 (3.0 is read too).
//!
//! Supported element types: `f32` (`'<f4'`), `i32` (`'<i4'`) and `u8`
//! (`'|u1'`; `'<u1'`, `'>u1'`, `'=u1'` and `'u1'` are read as the same), C
//! order only. Layout: the magic `\x93NUMPY`, major and minor version bytes,
//! the header length (u16 LE for 1.0, u32 LE for 2.0), then an ASCII Python
//! dict literal `{'descr': '<f4', 'fortran_order': False, 'shape': (R, E, A), }`
//! padded with spaces and a newline so that the data starts on a 64-byte
//! boundary, then exactly `prod(shape) * itemsize` bytes of data.
//!
//! Reading is strict: bad magic, an unknown version, a truncated or malformed
//! header, a missing/unknown/duplicate key, an unsupported dtype,
//! `fortran_order: True`, and a data length that differs from the shape's are
//! all typed errors ([`NpyErrorKind`]) — never panics. [`read_header`] checks a
//! file's header and size without reading its data. The writer emits version
//! 1.0 unless the header needs more than 65535 bytes, then 2.0.

use super::{element_count, Array};
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The first six bytes of every `.npy` file.
pub const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Largest header this reader accepts (numpy's own default limit is 10 000).
pub const MAX_HEADER_LEN: usize = 1 << 20;

/// Element types this module reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// Little-endian IEEE 754 single precision, `'<f4'`.
    F32,
    /// Little-endian two's complement 32-bit integer, `'<i4'`.
    I32,
    /// Unsigned byte, `'|u1'`.
    U8,
}

impl Dtype {
    /// The `descr` string written for this type.
    pub const fn descr(self) -> &'static str {
        match self {
            Dtype::F32 => "<f4",
            Dtype::I32 => "<i4",
            Dtype::U8 => "|u1",
        }
    }

    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::U8 => 1,
        }
    }

    fn from_descr(descr: &str) -> Option<Dtype> {
        match descr {
            "<f4" => Some(Dtype::F32),
            "<i4" => Some(Dtype::I32),
            "|u1" | "<u1" | ">u1" | "=u1" | "u1" => Some(Dtype::U8),
            _ => None,
        }
    }
}

/// What is wrong with an `.npy` file (or byte buffer).
#[derive(Debug, thiserror::Error)]
pub enum NpyErrorKind {
    /// The file could not be opened, read or written.
    #[error("{0}")]
    Io(std::io::Error),
    /// Zero bytes.
    #[error("file is empty (not an .npy file)")]
    Empty,
    /// The first six bytes are not `\x93NUMPY`.
    #[error("bad magic: not an .npy file")]
    BadMagic,
    /// A format version other than 1.0, 2.0 or 3.0.
    #[error("unsupported .npy format version {0}.{1} (supported: 1.0, 2.0, 3.0)")]
    UnsupportedVersion(u8, u8),
    /// The file ends inside its preamble or header.
    #[error("truncated: the file ends inside its {0}")]
    Truncated(&'static str),
    /// The header length field is implausibly large.
    #[error("header length {0} exceeds the limit of {MAX_HEADER_LEN} bytes")]
    HeaderTooLarge(usize),
    /// The header holds non-ASCII bytes.
    #[error("header is not ASCII text")]
    HeaderNotAscii,
    /// The header is not a Python dict literal of the expected form.
    #[error("malformed header: {0}")]
    MalformedHeader(String),
    /// A required key is absent.
    #[error("header lacks the key '{0}'")]
    MissingKey(&'static str),
    /// A key other than `descr`, `fortran_order`, `shape`.
    #[error("header has the unknown key '{0}'")]
    UnknownKey(String),
    /// A key appears twice.
    #[error("header repeats the key '{0}'")]
    DuplicateKey(String),
    /// A `descr` this module does not handle (big endian, f64, structured...).
    #[error("unsupported dtype '{0}' (supported: '<f4', '<i4', '|u1')")]
    UnsupportedDtype(String),
    /// The file holds another element type than the caller asked for.
    #[error("dtype is '{found}', expected '{expected}'")]
    WrongDtype {
        /// The type asked for.
        expected: &'static str,
        /// The type in the file.
        found: &'static str,
    },
    /// `fortran_order: True`.
    #[error("Fortran (column-major) order is not supported; save the array in C order")]
    FortranOrder,
    /// The product of the shape overflows.
    #[error("shape {0:?} is too large")]
    ShapeOverflow(Vec<usize>),
    /// The data length does not match the shape.
    #[error("shape {shape:?} needs {expected} data bytes, the file holds {got}")]
    DataSize {
        /// The header's shape.
        shape: Vec<usize>,
        /// `prod(shape) * itemsize`.
        expected: u64,
        /// Bytes after the header.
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

/// An `.npy` error naming its file.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct NpyError {
    /// The file concerned.
    pub path: PathBuf,
    /// What is wrong.
    pub kind: NpyErrorKind,
}

impl NpyError {
    fn new(path: &Path, kind: NpyErrorKind) -> Self {
        NpyError { path: path.to_path_buf(), kind }
    }
}

/// A parsed `.npy` header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version `(major, minor)`.
    pub version: (u8, u8),
    /// Element type.
    pub dtype: Dtype,
    /// Extent of every axis (C order).
    pub shape: Vec<usize>,
    /// `prod(shape)`.
    pub count: usize,
    /// Byte offset of the data (length of magic + version + length + header).
    pub data_offset: usize,
}

impl Header {
    /// Bytes of data the shape needs.
    pub fn data_bytes(&self) -> u64 {
        self.count as u64 * self.dtype.size() as u64
    }
}

/// Element types of [`read`] and [`write`]: `f32`, `i32`, `u8`.
pub trait Element: Copy + sealed::Sealed {
    /// The matching dtype.
    const DTYPE: Dtype;
    /// Decodes one little-endian element (`bytes.len() == DTYPE.size()`).
    fn from_le(bytes: &[u8]) -> Self;
    /// Appends the little-endian bytes of `self`.
    fn put_le(self, out: &mut Vec<u8>);
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for i32 {}
    impl Sealed for u8 {}
}

fn four(bytes: &[u8]) -> [u8; 4] {
    let mut b = [0u8; 4];
    b.copy_from_slice(&bytes[..4]);
    b
}

impl Element for f32 {
    const DTYPE: Dtype = Dtype::F32;
    fn from_le(bytes: &[u8]) -> Self {
        f32::from_le_bytes(four(bytes))
    }
    fn put_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl Element for i32 {
    const DTYPE: Dtype = Dtype::I32;
    fn from_le(bytes: &[u8]) -> Self {
        i32::from_le_bytes(four(bytes))
    }
    fn put_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl Element for u8 {
    const DTYPE: Dtype = Dtype::U8;
    fn from_le(bytes: &[u8]) -> Self {
        bytes[0]
    }
    fn put_le(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

/// Parses the magic, version and header length: `(version, header_len, prefix_len)`.
fn parse_preamble(bytes: &[u8]) -> Result<((u8, u8), usize, usize), NpyErrorKind> {
    if bytes.is_empty() {
        return Err(NpyErrorKind::Empty);
    }
    let n = bytes.len().min(MAGIC.len());
    if bytes[..n] != MAGIC[..n] {
        return Err(NpyErrorKind::BadMagic);
    }
    if bytes.len() < 8 {
        return Err(NpyErrorKind::Truncated("preamble"));
    }
    let version = (bytes[6], bytes[7]);
    let (header_len, prefix) = match version {
        (1, 0) => {
            let b = bytes.get(8..10).ok_or(NpyErrorKind::Truncated("preamble"))?;
            (u16::from_le_bytes([b[0], b[1]]) as usize, 10)
        }
        (2, 0) | (3, 0) => {
            let b = bytes.get(8..12).ok_or(NpyErrorKind::Truncated("preamble"))?;
            (u32::from_le_bytes(four(b)) as usize, 12)
        }
        (major, minor) => return Err(NpyErrorKind::UnsupportedVersion(major, minor)),
    };
    if header_len > MAX_HEADER_LEN {
        return Err(NpyErrorKind::HeaderTooLarge(header_len));
    }
    Ok((version, header_len, prefix))
}

/// Parses the header at the start of `bytes` (which must hold at least the
/// whole header; the data may follow or not).
pub fn parse_header(bytes: &[u8]) -> Result<Header, NpyErrorKind> {
    let (version, header_len, prefix) = parse_preamble(bytes)?;
    let text = bytes.get(prefix..prefix + header_len).ok_or(NpyErrorKind::Truncated("header"))?;
    if !text.is_ascii() {
        return Err(NpyErrorKind::HeaderNotAscii);
    }
    // ASCII is valid UTF-8.
    let text = std::str::from_utf8(text).map_err(|_| NpyErrorKind::HeaderNotAscii)?;
    let dict = dict::parse(text).map_err(NpyErrorKind::MalformedHeader)?;
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    for (key, value) in dict {
        let slot_taken = match key.as_str() {
            "descr" => descr.replace(value).is_some(),
            "fortran_order" => fortran.replace(value).is_some(),
            "shape" => shape.replace(value).is_some(),
            _ => return Err(NpyErrorKind::UnknownKey(key)),
        };
        if slot_taken {
            return Err(NpyErrorKind::DuplicateKey(key));
        }
    }
    let dtype = match descr.ok_or(NpyErrorKind::MissingKey("descr"))? {
        dict::Value::Str(s) => Dtype::from_descr(&s).ok_or(NpyErrorKind::UnsupportedDtype(s))?,
        other => return Err(NpyErrorKind::UnsupportedDtype(other.to_string())),
    };
    match fortran.ok_or(NpyErrorKind::MissingKey("fortran_order"))? {
        dict::Value::Bool(false) => {}
        dict::Value::Bool(true) => return Err(NpyErrorKind::FortranOrder),
        other => {
            return Err(NpyErrorKind::MalformedHeader(format!("'fortran_order' must be True or False, not {other}")))
        }
    }
    let shape = match shape.ok_or(NpyErrorKind::MissingKey("shape"))? {
        dict::Value::Tuple(dims) => dims,
        other => {
            return Err(NpyErrorKind::MalformedHeader(format!("'shape' must be a tuple of integers, not {other}")))
        }
    };
    let count = element_count(&shape)
        .filter(|n| n.checked_mul(dtype.size()).is_some())
        .ok_or_else(|| NpyErrorKind::ShapeOverflow(shape.clone()))?;
    Ok(Header { version, dtype, shape, count, data_offset: prefix + header_len })
}

/// Parses a whole `.npy` image: the header and exactly its data bytes.
pub fn parse(bytes: &[u8]) -> Result<(Header, &[u8]), NpyErrorKind> {
    let header = parse_header(bytes)?;
    let data = &bytes[header.data_offset..];
    if data.len() as u64 != header.data_bytes() {
        return Err(NpyErrorKind::DataSize {
            expected: header.data_bytes(),
            got: data.len() as u64,
            shape: header.shape,
        });
    }
    Ok((header, data))
}

/// Decodes a whole `.npy` image holding elements of type `T`.
pub fn decode<T: Element>(bytes: &[u8]) -> Result<Array<T>, NpyErrorKind> {
    let (header, data) = parse(bytes)?;
    if header.dtype != T::DTYPE {
        return Err(NpyErrorKind::WrongDtype { expected: T::DTYPE.descr(), found: header.dtype.descr() });
    }
    let data = data.chunks_exact(T::DTYPE.size()).map(T::from_le).collect();
    Ok(Array { shape: header.shape, data })
}

/// Encodes `data` with `shape` as an `.npy` image.
pub fn encode<T: Element>(shape: &[usize], data: &[T]) -> Result<Vec<u8>, NpyErrorKind> {
    if element_count(shape) != Some(data.len()) {
        return Err(NpyErrorKind::ShapeMismatch { shape: shape.to_vec(), got: data.len() });
    }
    let dims = match shape {
        [] => String::new(),
        [d] => format!("{d},"),
        _ => shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "),
    };
    let dict = format!("{{'descr': '{}', 'fortran_order': False, 'shape': ({dims}), }}", T::DTYPE.descr());
    // Pad with spaces and end with '\n' so the data starts on a 64-byte boundary.
    let padded = |prefix: usize| {
        let len = prefix + dict.len() + 1;
        dict.len() + 1 + (64 - len % 64) % 64
    };
    let (version, prefix) = if padded(10) <= u16::MAX as usize { (1u8, 10) } else { (2u8, 12) };
    let header_len = padded(prefix);
    let mut out = Vec::with_capacity(prefix + header_len + data.len() * T::DTYPE.size());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[version, 0]);
    if version == 1 {
        out.extend_from_slice(&(header_len as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(header_len as u32).to_le_bytes());
    }
    out.extend_from_slice(dict.as_bytes());
    out.resize(prefix + header_len - 1, b' ');
    out.push(b'\n');
    for &v in data {
        v.put_le(&mut out);
    }
    Ok(out)
}

/// Reads and checks the header of the file at `path`, and checks that the
/// file's length matches the shape, without reading the data. Only a
/// regular file is opened (a FIFO or device is refused without blocking),
/// and only its header is read.
pub fn read_header(path: &Path) -> Result<Header, NpyError> {
    read_header_bounded(path, super::read_bounded::MAX_ARRAY_BYTES)
}

/// [`read_header`] for a file of at most `max_bytes` bytes.
fn read_header_bounded(path: &Path, max_bytes: u64) -> Result<Header, NpyError> {
    let err = |kind| NpyError::new(path, kind);
    let (file, file_len) = super::read_bounded::open_regular(path, "an .npy file", max_bytes)
        .map_err(|e| err(NpyErrorKind::Io(e.into_io())))?;
    let mut prefix = Vec::with_capacity(12);
    let mut reader = std::io::BufReader::new(file);
    (&mut reader).take(12).read_to_end(&mut prefix).map_err(|e| err(NpyErrorKind::Io(e)))?;
    let (_, header_len, prefix_len) = parse_preamble(&prefix).map_err(err)?;
    // Only the 1.0 preamble is shorter than 12 bytes: put its surplus back.
    let mut bytes = prefix;
    (&mut reader)
        .take((prefix_len + header_len).saturating_sub(bytes.len()) as u64)
        .read_to_end(&mut bytes)
        .map_err(|e| err(NpyErrorKind::Io(e)))?;
    bytes.truncate(prefix_len + header_len);
    let header = parse_header(&bytes).map_err(err)?;
    let got = file_len.saturating_sub(header.data_offset as u64);
    if got != header.data_bytes() {
        return Err(err(NpyErrorKind::DataSize { expected: header.data_bytes(), got, shape: header.shape }));
    }
    Ok(header)
}

/// Reads the file at `path` as an array of `T`. The header is checked
/// first; then exactly the bytes it implies are read (at most
/// [`MAX_ARRAY_BYTES`](super::read_bounded::MAX_ARRAY_BYTES)), so neither a
/// FIFO nor an endless or growing file can exhaust memory.
pub fn read<T: Element>(path: &Path) -> Result<Array<T>, NpyError> {
    let max = super::read_bounded::MAX_ARRAY_BYTES;
    let header = read_header_bounded(path, max)?;
    // The file's length was checked against the header: read exactly it.
    let expected = (header.data_offset as u64).saturating_add(header.data_bytes());
    let bytes = super::read_bounded::read_file_bounded(path, "an .npy file of the shape its header states", expected)
        .map_err(|e| NpyError::new(path, NpyErrorKind::Io(e.into_io())))?;
    decode(&bytes).map_err(|kind| NpyError::new(path, kind))
}

/// Writes `data` with `shape` to `path` (created or truncated).
pub fn write<T: Element>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), NpyError> {
    let err = |kind| NpyError::new(path, kind);
    let bytes = encode(shape, data).map_err(err)?;
    let file = File::create(path).map_err(|e| err(NpyErrorKind::Io(e)))?;
    let mut w = BufWriter::new(file);
    w.write_all(&bytes).and_then(|_| w.flush()).map_err(|e| err(NpyErrorKind::Io(e)))
}

/// A parser for the Python dict literal of an `.npy` header.
mod dict {
    use std::fmt;

    /// The value kinds an `.npy` header uses.
    #[derive(Clone, Debug, PartialEq, Eq)]
    pub enum Value {
        Str(String),
        Bool(bool),
        Tuple(Vec<usize>),
    }

    impl fmt::Display for Value {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            match self {
                Value::Str(s) => write!(f, "'{s}'"),
                Value::Bool(true) => write!(f, "True"),
                Value::Bool(false) => write!(f, "False"),
                Value::Tuple(d) => write!(f, "a tuple {d:?}"),
            }
        }
    }

    struct Cursor<'a> {
        s: &'a [u8],
        i: usize,
    }

    impl Cursor<'_> {
        fn skip_ws(&mut self) {
            while self.s.get(self.i).is_some_and(|c| c.is_ascii_whitespace()) {
                self.i += 1;
            }
        }
        fn peek(&mut self) -> Option<u8> {
            self.skip_ws();
            self.s.get(self.i).copied()
        }
        fn fail<T>(&self, what: &str) -> Result<T, String> {
            match self.s.get(self.i) {
                Some(&c) => Err(format!("expected {what} at byte {}, found '{}'", self.i, c as char)),
                None => Err(format!("expected {what} at byte {}, found the end", self.i)),
            }
        }
        fn expect(&mut self, c: u8) -> Result<(), String> {
            if self.peek() == Some(c) {
                self.i += 1;
                Ok(())
            } else {
                self.fail(&format!("'{}'", c as char))
            }
        }
        fn string(&mut self) -> Result<String, String> {
            let quote = match self.peek() {
                Some(q @ (b'\'' | b'"')) => q,
                _ => return self.fail("a quoted string"),
            };
            let start = self.i + 1;
            let len = self.s[start..]
                .iter()
                .position(|&c| c == quote || c == b'\\' || c == b'\n')
                .filter(|&n| self.s[start + n] == quote);
            match len {
                Some(n) => {
                    self.i = start + n + 1;
                    Ok(String::from_utf8_lossy(&self.s[start..start + n]).into_owned())
                }
                None => Err(format!("unterminated or escaped string at byte {}", self.i)),
            }
        }
        fn integer(&mut self) -> Result<usize, String> {
            self.skip_ws();
            let start = self.i;
            let mut v: usize = 0;
            while let Some(&c) = self.s.get(self.i).filter(|c| c.is_ascii_digit()) {
                v = v
                    .checked_mul(10)
                    .and_then(|v| v.checked_add((c - b'0') as usize))
                    .ok_or_else(|| format!("integer too large at byte {start}"))?;
                self.i += 1;
            }
            if self.i == start {
                return self.fail("a non-negative integer");
            }
            // Python 2 long suffix, as written by old numpy.
            if self.s.get(self.i) == Some(&b'L') {
                self.i += 1;
            }
            Ok(v)
        }
        fn value(&mut self) -> Result<Value, String> {
            match self.peek() {
                Some(b'\'' | b'"') => self.string().map(Value::Str),
                Some(b'(') => {
                    self.i += 1;
                    let mut dims = Vec::new();
                    let mut trailing_comma = false;
                    while self.peek() != Some(b')') {
                        dims.push(self.integer()?);
                        trailing_comma = false;
                        if self.peek() == Some(b',') {
                            self.i += 1;
                            trailing_comma = true;
                        } else if self.peek() != Some(b')') {
                            return self.fail("',' or ')'");
                        }
                    }
                    self.i += 1;
                    if dims.len() == 1 && !trailing_comma {
                        return Err("a one-element shape needs a trailing comma: (n,)".into());
                    }
                    Ok(Value::Tuple(dims))
                }
                _ => {
                    let rest = &self.s[self.i..];
                    for (word, v) in [("True", true), ("False", false)] {
                        if rest.starts_with(word.as_bytes()) {
                            self.i += word.len();
                            return Ok(Value::Bool(v));
                        }
                    }
                    self.fail("a string, a tuple, True or False")
                }
            }
        }
    }

    /// `{'key': value, ...}` followed by whitespace only.
    pub fn parse(text: &str) -> Result<Vec<(String, Value)>, String> {
        let mut c = Cursor { s: text.as_bytes(), i: 0 };
        c.expect(b'{')?;
        let mut items = Vec::new();
        while c.peek() != Some(b'}') {
            let key = c.string()?;
            c.expect(b':')?;
            items.push((key, c.value()?));
            if c.peek() == Some(b',') {
                c.i += 1;
            } else if c.peek() != Some(b'}') {
                return c.fail("',' or '}'");
            }
        }
        c.i += 1;
        if c.peek().is_some() {
            return c.fail("the end of the header");
        }
        Ok(items)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn image(dict: &str, data: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        out.extend_from_slice(dict.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn round_trips_every_dtype() {
        let f = [1.5f32, -0.0, f32::MAX, 3.25, 0.0, 7.0];
        let bytes = encode(&[2, 3], &f).unwrap();
        assert_eq!(bytes.len() % 64, 24, "header padded to 64 bytes, then 24 data bytes");
        let a = decode::<f32>(&bytes).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), f.map(f32::to_bits).to_vec());
        let i = [i32::MIN, -1, 0, 1, i32::MAX];
        assert_eq!(decode::<i32>(&encode(&[5], &i).unwrap()).unwrap().data, i);
        let u = [0u8, 255, 7];
        assert_eq!(decode::<u8>(&encode(&[3, 1], &u).unwrap()).unwrap().shape, vec![3, 1]);
        // Scalars and empty arrays.
        assert_eq!(decode::<f32>(&encode(&[], &[2.0f32]).unwrap()).unwrap().data, [2.0]);
        let empty = decode::<i32>(&encode::<i32>(&[0, 3], &[]).unwrap()).unwrap();
        assert_eq!((empty.shape, empty.data.len()), (vec![0, 3], 0));
    }

    #[test]
    fn data_starts_on_a_64_byte_boundary() {
        for shape in [vec![], vec![1], vec![16, 94, 177], vec![1usize << 40, 0]] {
            let bytes = encode(&shape, &vec![0u8; element_count(&shape).unwrap()]).unwrap();
            let h = parse_header(&bytes).unwrap();
            assert_eq!(h.data_offset % 64, 0, "{shape:?}");
            assert_eq!(bytes[h.data_offset - 1], b'\n');
            assert_eq!(h.version, (1, 0));
        }
    }

    #[test]
    fn writes_version_2_for_huge_headers() {
        let shape = vec![1usize; 30_000];
        let bytes = encode(&shape, &[9u8]).unwrap();
        assert_eq!(&bytes[6..8], &[2, 0]);
        let a = decode::<u8>(&bytes).unwrap();
        assert_eq!((a.shape.len(), a.data.as_slice()), (30_000, &[9u8][..]));
    }

    #[test]
    fn reads_what_numpy_writes() {
        // Byte for byte what numpy 1.x writes for np.arange(3, dtype='<i4').
        let dict = "{'descr': '<i4', 'fortran_order': False, 'shape': (3,), }";
        let mut padded = dict.to_string();
        while !(10 + padded.len() + 1).is_multiple_of(64) {
            padded.push(' ');
        }
        padded.push('\n');
        let data: Vec<u8> = [0i32, 1, 2].iter().flat_map(|v| v.to_le_bytes()).collect();
        let bytes = image(&padded, &data);
        assert_eq!(bytes, encode(&[3], &[0i32, 1, 2]).unwrap());
        // Other spellings numpy accepts: double quotes, key order, no trailing comma, 'L'.
        let other = image("{\"shape\": (2L, 1L), \"fortran_order\": False, \"descr\": \"|u1\"}\n", &[4, 5]);
        assert_eq!(decode::<u8>(&other).unwrap().data, [4, 5]);
    }

    #[test]
    fn malformed_inputs_are_typed_errors() {
        let good = encode(&[2], &[1.0f32, 2.0]).unwrap();
        let kind = |b: &[u8]| decode::<f32>(b).unwrap_err();
        assert!(matches!(kind(&[]), NpyErrorKind::Empty));
        assert!(matches!(kind(b"PK\x03\x04 not npy"), NpyErrorKind::BadMagic));
        assert!(matches!(kind(&good[..4]), NpyErrorKind::Truncated("preamble")));
        assert!(matches!(kind(&good[..9]), NpyErrorKind::Truncated("preamble")));
        assert!(matches!(kind(&good[..30]), NpyErrorKind::Truncated("header")));
        assert!(matches!(kind(&good[..good.len() - 1]), NpyErrorKind::DataSize { expected: 8, got: 7, .. }));
        let mut long = good.clone();
        long.push(0);
        assert!(matches!(kind(&long), NpyErrorKind::DataSize { expected: 8, got: 9, .. }));
        let mut v9 = good.clone();
        v9[6] = 9;
        assert!(matches!(kind(&v9), NpyErrorKind::UnsupportedVersion(9, 0)));
        let mut huge = good.clone();
        huge[6] = 2;
        huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(kind(&huge), NpyErrorKind::HeaderTooLarge(_)));
        assert!(matches!(
            decode::<i32>(&good).unwrap_err(),
            NpyErrorKind::WrongDtype { expected: "<i4", found: "<f4" }
        ));

        let h = |dict: &str| decode::<f32>(&image(dict, &[0; 8])).unwrap_err();
        assert!(matches!(h("{'descr': '<f4', 'fortran_order': True, 'shape': (2,), }"), NpyErrorKind::FortranOrder));
        assert!(matches!(
            h("{'descr': '>f4', 'fortran_order': False, 'shape': (2,), }"),
            NpyErrorKind::UnsupportedDtype(_)
        ));
        assert!(matches!(
            h("{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }"),
            NpyErrorKind::UnsupportedDtype(_)
        ));
        assert!(matches!(
            h("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (2,), }"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(h("{'descr': '<f4', 'shape': (2,), }"), NpyErrorKind::MissingKey("fortran_order")));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (2,), 'x': True}"),
            NpyErrorKind::UnknownKey(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'descr': '<f4', 'fortran_order': False, 'shape': (2,)}"),
            NpyErrorKind::DuplicateKey(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (2), }"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (-2,), }"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (2,), } junk"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (2,)"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4\\', 'fortran_order': False, 'shape': (2,)}"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(h("{'descr': '<f4', 'fortran_order': 0, 'shape': (2,)}"), NpyErrorKind::MalformedHeader(_)));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': '2'}"),
            NpyErrorKind::MalformedHeader(_)
        ));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999999,)}"),
            NpyErrorKind::MalformedHeader(_)
        ));
        let overflow = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}", usize::MAX / 2, 3);
        assert!(matches!(h(&overflow), NpyErrorKind::ShapeOverflow(_)));
        assert!(matches!(
            h("{'descr': '<f4', 'fortran_order': False, 'shape': (\u{e9},)}"),
            NpyErrorKind::HeaderNotAscii
        ));
        // A shape whose product is 2 but data for 3 elements.
        assert!(matches!(
            decode::<f32>(&image("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 1)}", &[0; 12])).unwrap_err(),
            NpyErrorKind::DataSize { .. }
        ));
    }

    #[test]
    fn write_checks_the_shape() {
        assert!(matches!(encode(&[2, 2], &[1.0f32; 3]), Err(NpyErrorKind::ShapeMismatch { got: 3, .. })));
    }

    #[test]
    fn files_round_trip_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.npy");
        write(&path, &[2, 2], &[1i32, 2, 3, 4]).unwrap();
        let h = read_header(&path).unwrap();
        assert_eq!((h.dtype, h.shape.as_slice(), h.count), (Dtype::I32, &[2usize, 2][..], 4));
        assert_eq!(read::<i32>(&path).unwrap().data, [1, 2, 3, 4]);
        let e = read::<f32>(&path).unwrap_err();
        assert!(e.to_string().contains("a.npy") && e.to_string().contains("'<i4'"), "{e}");

        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 2]).unwrap();
        let e = read_header(&path).unwrap_err();
        assert!(matches!(e.kind, NpyErrorKind::DataSize { expected: 16, got: 14, .. }), "{e}");
        std::fs::write(&path, &bytes[..5]).unwrap();
        assert!(matches!(read_header(&path).unwrap_err().kind, NpyErrorKind::Truncated(_)));
        std::fs::write(&path, b"").unwrap();
        assert!(matches!(read_header(&path).unwrap_err().kind, NpyErrorKind::Empty));
        let missing = dir.path().join("missing.npy");
        let e = read::<f32>(&missing).unwrap_err();
        assert!(matches!(e.kind, NpyErrorKind::Io(_)) && e.to_string().contains("missing.npy"));
        assert!(matches!(read_header(&missing).unwrap_err().kind, NpyErrorKind::Io(_)));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode::<f32>(&bytes);
            let _ = decode::<u8>(&bytes);
        }

        #[test]
        fn random_headers_never_panic(body in "[{}()',:LTrueFalsdcpioth<>|f4u1 0-9\"]{0,80}", data in proptest::collection::vec(any::<u8>(), 0..16)) {
            let _ = decode::<f32>(&image(&body, &data));
            let _ = parse_header(&image(&body, &data));
        }

        #[test]
        fn corrupted_files_never_panic(pos in 0usize..200, byte in any::<u8>(), cut in 0usize..200) {
            let mut bytes = encode(&[3, 4], &[1.0f32; 12]).unwrap();
            let n = bytes.len();
            bytes[pos % n] = byte;
            bytes.truncate(n - cut % n);
            let _ = decode::<f32>(&bytes);
        }

        #[test]
        fn arbitrary_arrays_round_trip(shape in proptest::collection::vec(0usize..4, 0..4), seed in any::<i32>()) {
            let n: usize = shape.iter().product();
            let data: Vec<i32> = (0..n as i32).map(|i| i.wrapping_mul(seed)).collect();
            let a = decode::<i32>(&encode(&shape, &data).unwrap()).unwrap();
            prop_assert_eq!(a, Array { shape, data });
        }
    }
}
