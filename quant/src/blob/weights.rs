//! The one blob -> weights adapter: [`BlobWeights`] is the runtime's
//! [`WeightSource`] over a validated [`Blob`] (zero copy, no_std, no
//! allocation), and [`precision_of`] is the rule that picks the precision a
//! blob runs in. The tools (`ModelFile`), the bare-metal firmware and its
//! build script all use these two, so they cannot disagree. With `std`,
//! [`OwnedBlob`] keeps a blob file in aligned memory and hands out the view.

use super::{Blob, DType, MAX_RANK};
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::{Error, Result};

/// Weight tensors per stored dtype, `[f32, f16, int8]` (other dtypes are not
/// weights and are not counted).
pub type DTypeCounts = [usize; 3];

/// The precision a blob runs in, from its [`DTypeCounts`]: any int8 tensor
/// makes it [`Precision::Int8`] (an `export --dtype int8` blob), else any f16
/// tensor [`Precision::F16`] (`--dtype f16`: the matrices stay packed halves
/// in the arena), else [`Precision::F32`].
pub const fn precision_of(counts: DTypeCounts) -> Precision {
    match counts {
        [_, _, i8] if i8 > 0 => Precision::Int8,
        [_, f16, _] if f16 > 0 => Precision::F16,
        _ => Precision::F32,
    }
}

/// The runtime's [`WeightSource`] over a validated blob; tensors are read
/// straight from the blob's bytes (flash / `.rodata` on a device):
///
/// - f32: as stored;
/// - f16: widened exactly (in [`Precision::F16`] the loader rounds them back
///   to the same halves and keeps them packed);
/// - int8 (symmetric, one scale per output channel): [`WeightSource::read_i8`]
///   hands the stored codes and scales to the loader as they are (the int8
///   kernels run them); [`WeightSource::read`] gives `q * scale[row]`, `row`
///   the index along `shape[0]`, for any other use.
///
/// Names are visited in table order; a lookup scans the table.
#[derive(Clone, Copy, Debug)]
pub struct BlobWeights<'a> {
    blob: Blob<'a>,
}

impl<'a> BlobWeights<'a> {
    /// Over a parsed blob.
    pub const fn new(blob: Blob<'a>) -> Self {
        BlobWeights { blob }
    }

    /// The blob.
    pub const fn blob(&self) -> &Blob<'a> {
        &self.blob
    }

    /// Tensors per stored dtype: `[f32, f16, int8]`.
    pub fn dtype_counts(&self) -> DTypeCounts {
        let mut c = [0; 3];
        for t in self.blob.tensors() {
            match t.dtype {
                DType::F32 => c[0] += 1,
                DType::F16 => c[1] += 1,
                DType::I8 => c[2] += 1,
                DType::I32 | DType::U8 => {}
            }
        }
        c
    }

    /// The precision this blob runs in ([`precision_of`] its dtypes).
    pub fn precision(&self) -> Precision {
        precision_of(self.dtype_counts())
    }
}

fn read_err(reason: &'static str) -> Error {
    Error::WeightRead { reason }
}

impl WeightSource for BlobWeights<'_> {
    fn dims(&self, name: &str) -> Option<Dims> {
        let t = self.blob.tensor(name)?;
        let mut d = [0usize; MAX_RANK];
        let shape = t.shape();
        for (o, &s) in d.iter_mut().zip(shape) {
            *o = s as usize;
        }
        Some(Dims::new(&d[..shape.len()]))
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<()> {
        let t = self.blob.tensor(name).ok_or(read_err("no such tensor"))?;
        let numel = t.numel();
        if out.len() != numel {
            return Err(read_err("element count differs from the request"));
        }
        match t.dtype {
            DType::F32 => {
                for (o, b) in out.iter_mut().zip(t.data.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            DType::F16 => {
                for (o, b) in out.iter_mut().zip(t.data.chunks_exact(2)) {
                    *o = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
            DType::I8 => {
                let scales = t.scales().ok_or(read_err("int8 tensor without scales"))?;
                let rows = t.shape().first().map_or(1, |&r| r as usize);
                if rows == 0 || scales.len() != rows || !numel.is_multiple_of(rows) {
                    return Err(read_err("int8 tensor without one scale per row"));
                }
                let per_row = numel / rows;
                if per_row > 0 {
                    for ((o, q), &s) in out.chunks_exact_mut(per_row).zip(t.data.chunks_exact(per_row)).zip(scales) {
                        for (o, &q) in o.iter_mut().zip(q) {
                            *o = f32::from(q as i8) * s;
                        }
                    }
                }
            }
            DType::I32 | DType::U8 => return Err(read_err("only f32, f16 and int8 weight tensors are supported")),
        }
        Ok(())
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        for t in self.blob.tensors() {
            f(t.name);
        }
    }

    /// int8 tensors as stored: the codes (row-major in the PyTorch / spconv 2
    /// shape) and one scale per `shape[0]` row.
    fn read_i8(&self, name: &str, q: &mut [i8], scales: &mut [f32]) -> Result<bool> {
        let t = self.blob.tensor(name).ok_or(read_err("no such tensor"))?;
        if t.dtype != DType::I8 {
            return Ok(false);
        }
        let stored = t.scales().ok_or(read_err("int8 tensor without scales"))?;
        if q.len() != t.numel() || t.data.len() != q.len() || stored.len() != scales.len() {
            return Err(read_err("int8 element or scale count differs from the request"));
        }
        for (o, &b) in q.iter_mut().zip(t.data) {
            *o = b as i8;
        }
        scales.copy_from_slice(stored);
        Ok(true)
    }
}

/// A blob file kept in 64-byte-aligned memory, validated once
/// ([`Blob::parse`]: CRC, table, scales) when made; [`OwnedBlob::weights`]
/// then hands out the [`BlobWeights`] view without validating again.
#[cfg(feature = "std")]
pub struct OwnedBlob {
    bytes: super::AlignedBytes,
    index: super::reader::BlobIndex,
}

#[cfg(feature = "std")]
impl OwnedBlob {
    /// Copies `bytes` (a whole `.srb` file) into aligned memory and validates it.
    pub fn new(bytes: &[u8]) -> core::result::Result<Self, super::BlobError> {
        Self::from_aligned(super::AlignedBytes::new(bytes))
    }

    /// Keeps `bytes` (a whole `.srb` file, already in aligned memory: read
    /// there directly, it is the only copy) and validates it.
    pub fn from_aligned(bytes: super::AlignedBytes) -> core::result::Result<Self, super::BlobError> {
        let index = Blob::parse(bytes.as_bytes())?.index();
        Ok(OwnedBlob { bytes, index })
    }

    /// The validated view (an empty blob if the index no longer fitted the
    /// bytes, which cannot happen: both are private and never change).
    pub fn blob(&self) -> Blob<'_> {
        self.index.view(self.bytes.as_bytes()).unwrap_or(Blob::EMPTY)
    }

    /// The blob as the runtime's weight source.
    pub fn weights(&self) -> BlobWeights<'_> {
        BlobWeights::new(self.blob())
    }
}

#[cfg(feature = "std")]
impl core::fmt::Debug for OwnedBlob {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "OwnedBlob({} bytes, {} tensors)", self.bytes.as_bytes().len(), self.blob().len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob::BlobWriter;
    use std::vec::Vec;

    fn blob_bytes(with_f16: bool, with_i8: bool) -> Vec<u8> {
        let mut w = BlobWriter::new(r#"{"preset":"tiny"}"#);
        w.add_f32("a.weight", &[2, 3], &[1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]).unwrap();
        if with_f16 {
            w.add_f16_bits("b.weight", &[4], &[0x3c00, 0xc000, 0x0001, 0x7bff]).unwrap();
        }
        if with_i8 {
            w.add_i8("c.weight", &[2, 2, 1], &[-127, 5, 0, 127], &[0.5, 0.25]).unwrap();
        }
        w.add_i32("d.index", &[3], &[-1, 0, 65536]).unwrap();
        w.finish()
    }

    #[test]
    fn reads_every_weight_dtype_exactly() {
        let owned = OwnedBlob::new(&blob_bytes(true, true)).unwrap();
        let w = owned.weights();
        let mut a = [0.0f32; 6];
        w.read("a.weight", &mut a).unwrap();
        assert_eq!(a, [1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]);
        let mut b = [0.0f32; 4];
        w.read("b.weight", &mut b).unwrap();
        // 1, -2, the smallest subnormal half (2^-24), the largest half: exact.
        assert_eq!(b.map(f32::to_bits), [1.0f32, -2.0, 2f32.powi(-24), 65504.0].map(f32::to_bits));
        let mut c = [0.0f32; 4];
        w.read("c.weight", &mut c).unwrap();
        assert_eq!(c, [-63.5, 2.5, 0.0, 31.75], "q * scale[row]");
        let (mut q, mut s) = ([0i8; 4], [0.0f32; 2]);
        assert!(w.read_i8("c.weight", &mut q, &mut s).unwrap());
        assert_eq!((q, s), ([-127, 5, 0, 127], [0.5, 0.25]));
        assert!(!w.read_i8("a.weight", &mut [0; 6], &mut [0.0; 2]).unwrap(), "f32 has no int8 form");
        assert_eq!(w.dims("c.weight").unwrap(), Dims::new(&[2, 2, 1]));
        assert!(w.dims("nope").is_none());
        let mut names = Vec::new();
        w.visit_names(&mut |n| names.push(n.to_string()));
        assert_eq!(names, ["a.weight", "b.weight", "c.weight", "d.index"]);
    }

    #[test]
    fn refuses_bad_requests_with_an_error() {
        let owned = OwnedBlob::new(&blob_bytes(true, true)).unwrap();
        let w = owned.weights();
        assert!(w.read("a.weight", &mut [0.0; 5]).is_err(), "wrong element count");
        assert!(w.read("nope", &mut [0.0; 1]).is_err(), "unknown tensor");
        assert!(w.read("d.index", &mut [0.0; 3]).is_err(), "i32 is not a weight");
        assert!(w.read_i8("c.weight", &mut [0; 3], &mut [0.0; 2]).is_err(), "wrong code count");
        assert!(w.read_i8("c.weight", &mut [0; 4], &mut [0.0; 1]).is_err(), "wrong scale count");
        assert!(OwnedBlob::new(&blob_bytes(false, false)[..100]).is_err(), "truncated file");
    }

    #[test]
    fn precision_is_int8_then_f16_then_f32() {
        let p = |f16, i8| OwnedBlob::new(&blob_bytes(f16, i8)).unwrap().weights().precision();
        assert_eq!(p(true, true), Precision::Int8);
        assert_eq!(p(false, true), Precision::Int8);
        assert_eq!(p(true, false), Precision::F16);
        assert_eq!(p(false, false), Precision::F32);
        let owned = OwnedBlob::new(&blob_bytes(true, true)).unwrap();
        assert_eq!(owned.weights().dtype_counts(), [1, 1, 1], "the i32 tensor is not counted");
        assert_eq!(precision_of([3, 0, 0]), Precision::F32);
    }

    #[test]
    fn the_owned_view_is_the_parsed_view() {
        let bytes = blob_bytes(true, true);
        let owned = OwnedBlob::new(&bytes).unwrap();
        let aligned = crate::blob::AlignedBytes::new(&bytes);
        let parsed = Blob::parse(aligned.as_bytes()).unwrap();
        let v = owned.blob();
        assert_eq!((v.config(), v.len()), (parsed.config(), parsed.len()));
        for (a, b) in v.tensors().zip(parsed.tensors()) {
            assert_eq!(
                (a.name, a.dtype, a.shape(), a.data, a.scales()),
                (b.name, b.dtype, b.shape(), b.data, b.scales())
            );
        }
        assert_eq!(Blob::EMPTY.tensors().count(), 0);
    }
}
