//! CDR, the wire encoding of ROS 2 messages: OMG XCDR1, little endian (the
//! ROS 2 default on every DDS implementation), as carried by DDS samples and
//! by MCAP bags with message encoding `cdr`.
//!
//! A serialized message is a 4-byte encapsulation header (`00 01 00 00`:
//! CDR little endian, options 0) followed by the body. In the body every
//! primitive of size 2, 4 or 8 bytes starts at a multiple of its size,
//! counted from the start of the body (zero padding before it); a string is
//! a `u32` length that counts its NUL terminator, the UTF-8 bytes and the
//! NUL; a sequence `T[]` is a `u32` element count followed by the elements;
//! a fixed array `T[N]` is just the N elements.
//!
//! [`CdrReader`] never panics and never allocates more than the message's
//! own length implies: a sequence's count is checked against the bytes left
//! before anything is reserved.

/// The encapsulation header written before every body: CDR little endian,
/// options 0.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Most bytes of padding a writer may leave after the body (DDS
/// implementations round a sample up to a multiple of 4 bytes).
pub const MAX_TRAILING_PADDING: usize = 3;

/// What is wrong with a serialized message. `what` names the field being
/// read (`"PointCloud2.data"`), `at` its byte offset in the body.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// Fewer than 4 bytes: no encapsulation header.
    #[error("{len} byte(s): too short for the 4-byte CDR encapsulation header")]
    NoHeader {
        /// Bytes given.
        len: usize,
    },
    /// Another encapsulation than CDR little endian.
    #[error("encapsulation {found:02x?}: only CDR little endian (00 01) is read")]
    Encapsulation {
        /// The first two header bytes.
        found: [u8; 2],
    },
    /// The body ends before a field does.
    #[error("{what}: needs {need} byte(s) at body offset {at}, but the body has {len}")]
    Truncated {
        /// Field.
        what: &'static str,
        /// Body offset of the field (after padding).
        at: usize,
        /// Bytes the field needs.
        need: usize,
        /// Body length.
        len: usize,
    },
    /// A sequence or string whose length cannot fit in the bytes left.
    #[error(
        "{what}: {count} element(s) of at least {min_bytes} byte(s) at body offset {at}, only {left} byte(s) left"
    )]
    LengthTooLarge {
        /// Field.
        what: &'static str,
        /// Body offset of the length.
        at: usize,
        /// The element count read.
        count: u32,
        /// Smallest size of one element, bytes.
        min_bytes: usize,
        /// Bytes left after the length.
        left: usize,
    },
    /// A string whose length is 0 or whose last byte is not NUL.
    #[error("{what}: string at body offset {at} is not NUL-terminated")]
    StringTerminator {
        /// Field.
        what: &'static str,
        /// Body offset of the string's length.
        at: usize,
    },
    /// A string that is not UTF-8.
    #[error("{what}: string at body offset {at} is not UTF-8")]
    StringUtf8 {
        /// Field.
        what: &'static str,
        /// Body offset of the string's length.
        at: usize,
    },
    /// A `bool` byte other than 0 or 1.
    #[error("{what}: bool byte {value} at body offset {at} is neither 0 nor 1")]
    Bool {
        /// Field.
        what: &'static str,
        /// Body offset.
        at: usize,
        /// The byte.
        value: u8,
    },
    /// More bytes after the message than DDS padding explains.
    #[error(
        "{extra} byte(s) after the end of the message at body offset {at} (at most {MAX_TRAILING_PADDING} of padding)"
    )]
    TrailingBytes {
        /// Body offset where the message ended.
        at: usize,
        /// Bytes after it.
        extra: usize,
    },
    /// Well-formed CDR whose content breaks the message's own rules (a
    /// cloud's field outside its point, a cube whose shape does not match
    /// its power).
    #[error("{what}: {reason}")]
    Invalid {
        /// Field.
        what: &'static str,
        /// The rule broken.
        reason: String,
    },
}

/// Builds a serialized message: header, then fields in declaration order.
#[derive(Debug)]
pub struct CdrWriter {
    bytes: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// An empty message (just the encapsulation header).
    pub fn new() -> Self {
        CdrWriter { bytes: CDR_LE_HEADER.to_vec() }
    }

    /// Zero padding up to a multiple of `n` bytes from the body's start.
    fn align(&mut self, n: usize) {
        let body = self.bytes.len() - CDR_LE_HEADER.len();
        self.bytes.resize(self.bytes.len() + (n - body % n) % n, 0);
    }

    /// One byte (`uint8`, `byte`, `char`).
    pub fn u8(&mut self, v: u8) {
        self.bytes.push(v);
    }

    /// `bool`: 0 or 1.
    pub fn bool(&mut self, v: bool) {
        self.bytes.push(v as u8);
    }

    /// `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// `float32`.
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// A sequence's element count (`T[]`). Panics never: a count above
    /// `u32::MAX` is saturated, which a caller avoids by construction (a
    /// message that large cannot be sent anyway).
    pub fn len(&mut self, n: usize) {
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }

    /// `string`.
    pub fn string(&mut self, s: &str) {
        self.len(s.len() + 1);
        self.bytes.extend_from_slice(s.as_bytes());
        self.bytes.push(0);
    }

    /// `uint8[]`.
    pub fn bytes(&mut self, v: &[u8]) {
        self.len(v.len());
        self.bytes.extend_from_slice(v);
    }

    /// A fixed array of 1-byte elements (`char[N]`, `uint8[N]`): the bytes
    /// alone, no count, no padding.
    pub fn octets(&mut self, v: &[u8]) {
        self.bytes.extend_from_slice(v);
    }

    /// `float32[]`.
    pub fn f32s(&mut self, v: &[f32]) {
        self.len(v.len());
        self.bytes.reserve(v.len() * 4);
        for x in v {
            self.bytes.extend_from_slice(&x.to_le_bytes());
        }
    }

    /// The serialized message (header and body).
    pub fn finish(self) -> Vec<u8> {
        self.bytes
    }
}

/// Reads a serialized message field by field.
#[derive(Debug)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    at: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header of `message` and starts at its body.
    pub fn new(message: &'a [u8]) -> Result<Self, CdrError> {
        let Some((header, body)) = message.split_first_chunk::<4>() else {
            return Err(CdrError::NoHeader { len: message.len() });
        };
        if header[..2] != CDR_LE_HEADER[..2] {
            return Err(CdrError::Encapsulation { found: [header[0], header[1]] });
        }
        Ok(CdrReader { body, at: 0 })
    }

    /// Body bytes not read yet.
    pub fn left(&self) -> usize {
        self.body.len() - self.at
    }

    /// The next `n` bytes after padding to a multiple of `align`.
    fn take(&mut self, what: &'static str, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let start = self.at + (align - self.at % align) % align;
        let end = start.checked_add(n).filter(|&e| e <= self.body.len());
        let Some(end) = end else {
            return Err(CdrError::Truncated { what, at: start, need: n, len: self.body.len() });
        };
        self.at = end;
        Ok(&self.body[start..end])
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        let b = self.take(what, N, N)?;
        let mut out = [0; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    /// One byte.
    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(what, 1, 1)?[0])
    }

    /// `bool` (0 or 1; anything else is an error).
    pub fn bool(&mut self, what: &'static str) -> Result<bool, CdrError> {
        let at = self.at;
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(CdrError::Bool { what, at, value }),
        }
    }

    /// `uint32`.
    pub fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    /// `int32`.
    pub fn i32(&mut self, what: &'static str) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    /// `float32`.
    pub fn f32(&mut self, what: &'static str) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }

    /// `float64`.
    pub fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// A sequence's element count, checked against the bytes left for
    /// elements of at least `min_bytes` each (1 for any element type).
    pub fn len(&mut self, what: &'static str, min_bytes: usize) -> Result<usize, CdrError> {
        let count = self.u32(what)?;
        let at = self.at - 4;
        let fits = (count as usize).checked_mul(min_bytes.max(1)).is_some_and(|n| n <= self.left());
        if !fits {
            return Err(CdrError::LengthTooLarge { what, at, count, min_bytes: min_bytes.max(1), left: self.left() });
        }
        Ok(count as usize)
    }

    /// `string` (NUL-terminated UTF-8).
    pub fn string(&mut self, what: &'static str) -> Result<String, CdrError> {
        let n = self.len(what, 1)?;
        let at = self.at - 4;
        let b = self.take(what, 1, n)?;
        let Some((0, text)) = b.split_last() else {
            return Err(CdrError::StringTerminator { what, at });
        };
        let text = std::str::from_utf8(text).map_err(|_| CdrError::StringUtf8 { what, at })?;
        Ok(text.to_owned())
    }

    /// `uint8[]`.
    pub fn bytes(&mut self, what: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.len(what, 1)?;
        self.take(what, 1, n)
    }

    /// A fixed array of `N` 1-byte elements (`char[N]`, `uint8[N]`).
    pub fn octets<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        let b = self.take(what, 1, N)?;
        let mut out = [0; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    /// `float32[]`.
    pub fn f32s(&mut self, what: &'static str) -> Result<Vec<f32>, CdrError> {
        let n = self.len(what, 4)?;
        let b = self.take(what, 4, n * 4)?;
        Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    /// Ends the message: at most [`MAX_TRAILING_PADDING`] bytes may follow.
    pub fn finish(self) -> Result<(), CdrError> {
        match self.left() {
            extra if extra > MAX_TRAILING_PADDING => Err(CdrError::TrailingBytes { at: self.at, extra }),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_aligned_from_the_body_start() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.u32(0x0102_0304);
        w.u8(1);
        w.f64(2.5);
        w.string("ab");
        let bytes = w.finish();
        #[rustfmt::skip]
        let want: Vec<u8> = [
            &CDR_LE_HEADER[..],
            &[7, 0, 0, 0], &[4, 3, 2, 1],
            &[1, 0, 0, 0, 0, 0, 0, 0], &2.5f64.to_le_bytes(),
            &[3, 0, 0, 0], b"ab\0",
        ].concat();
        assert_eq!(bytes, want);
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.u32("b").unwrap(), 0x0102_0304);
        assert!(r.bool("c").unwrap());
        assert_eq!(r.f64("d").unwrap(), 2.5);
        assert_eq!(r.string("e").unwrap(), "ab");
        r.finish().unwrap();
    }

    #[test]
    fn malformed_bodies_are_typed_errors() {
        assert_eq!(CdrReader::new(&[0, 1]).unwrap_err(), CdrError::NoHeader { len: 2 });
        assert_eq!(CdrReader::new(&[0, 0, 0, 0]).unwrap_err(), CdrError::Encapsulation { found: [0, 0] });
        let msg = |body: &[u8]| [&CDR_LE_HEADER[..], body].concat();
        let m = msg(&[1, 2]);
        let err = CdrReader::new(&m).unwrap().u32("x").unwrap_err();
        assert_eq!(err, CdrError::Truncated { what: "x", at: 0, need: 4, len: 2 });
        // A count far beyond the bytes left is refused before any allocation.
        let m = msg(&[0xff, 0xff, 0xff, 0x7f, 0, 0]);
        let err = CdrReader::new(&m).unwrap().f32s("p").unwrap_err();
        assert!(matches!(err, CdrError::LengthTooLarge { count: 0x7fff_ffff, min_bytes: 4, left: 2, .. }), "{err}");
        let m = msg(&[2, 0, 0, 0, b'a', b'b']);
        assert!(matches!(CdrReader::new(&m).unwrap().string("s"), Err(CdrError::StringTerminator { .. })));
        let m = msg(&[0, 0, 0, 0]);
        assert!(matches!(CdrReader::new(&m).unwrap().string("s"), Err(CdrError::StringTerminator { .. })));
        let m = msg(&[2, 0, 0, 0, 0xff, 0]);
        assert!(matches!(CdrReader::new(&m).unwrap().string("s"), Err(CdrError::StringUtf8 { .. })));
        let m = msg(&[2]);
        assert_eq!(CdrReader::new(&m).unwrap().bool("b").unwrap_err(), CdrError::Bool { what: "b", at: 0, value: 2 });
        let m = msg(&[1, 0, 0, 0, 9, 9, 9, 9]);
        let mut r = CdrReader::new(&m).unwrap();
        r.u32("n").unwrap();
        assert_eq!(r.finish().unwrap_err(), CdrError::TrailingBytes { at: 4, extra: 4 });
        let m = msg(&[1, 0, 0, 0, 0, 0, 0]);
        let mut r = CdrReader::new(&m).unwrap();
        r.u32("n").unwrap();
        r.finish().unwrap();
    }
}
