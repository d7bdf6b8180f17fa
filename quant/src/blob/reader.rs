//! Zero-copy, validating blob reader (no_std, no allocation).

use super::{
    BlobError, DType, CRC_OFFSET, ENDIAN_MARK, ENTRY_BYTES, HEADER_BYTES, MAGIC, MAX_RANK, MAX_TENSORS, PAYLOAD_ALIGN,
    VERSION,
};
use crate::crc32::Crc32;

type R<T> = Result<T, BlobError>;

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut w = [0u8; 4];
    w.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(w)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut w = [0u8; 8];
    w.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(w)
}

const fn pad8(n: usize) -> usize {
    (n + 7) & !7
}

/// True when two byte ranges of the payload share a byte (empty ranges
/// share none). Compares addresses only: both are slices of one payload.
fn overlap(a: &[u8], b: &[u8]) -> bool {
    let (a0, b0) = (a.as_ptr() as usize, b.as_ptr() as usize);
    !a.is_empty() && !b.is_empty() && a0 < b0 + b.len() && b0 < a0 + a.len()
}

/// One tensor of a blob, borrowing the blob's bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tensor<'a> {
    /// Full name (e.g. `stage1.backbone.embedding.stem.conv.weight`).
    pub name: &'a str,
    /// Element type.
    pub dtype: DType,
    rank: u8,
    dims: [u32; MAX_RANK],
    /// Raw little-endian element bytes (64-byte aligned within the file).
    pub data: &'a [u8],
    scales: &'a [u8],
}

impl<'a> Tensor<'a> {
    /// The shape (rank <= 6).
    pub fn shape(&self) -> &[u32] {
        &self.dims[..self.rank as usize]
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape().iter().map(|&d| d as usize).product()
    }

    /// The data as f32 (dtype F32 and the blob 4-byte aligned in memory).
    pub fn as_f32(&self) -> Option<&'a [f32]> {
        (self.dtype == DType::F32).then(|| bytemuck::try_cast_slice(self.data).ok()).flatten()
    }

    /// The data as raw f16 bits (dtype F16).
    pub fn as_f16_bits(&self) -> Option<&'a [u16]> {
        (self.dtype == DType::F16).then(|| bytemuck::try_cast_slice(self.data).ok()).flatten()
    }

    /// The data as i8 (dtype I8).
    pub fn as_i8(&self) -> Option<&'a [i8]> {
        (self.dtype == DType::I8).then(|| bytemuck::cast_slice(self.data))
    }

    /// The data as i32 (dtype I32).
    pub fn as_i32(&self) -> Option<&'a [i32]> {
        (self.dtype == DType::I32).then(|| bytemuck::try_cast_slice(self.data).ok()).flatten()
    }

    /// Per-output-channel scales of an int8 tensor (`shape[0]` values).
    pub fn scales(&self) -> Option<&'a [f32]> {
        (self.dtype == DType::I8).then(|| bytemuck::try_cast_slice(self.scales).ok()).flatten()
    }
}

/// A validated blob.
#[derive(Clone, Copy, Debug)]
pub struct Blob<'a> {
    bytes: &'a [u8],
    config: &'a str,
    tensor_count: u32,
    table: usize,
    payload: &'a [u8],
}

impl<'a> Blob<'a> {
    /// A blob without configuration or tensors.
    pub const EMPTY: Blob<'static> = Blob { bytes: &[], config: "", tensor_count: 0, table: 0, payload: &[] };

    /// Validates `bytes` completely and returns a view; no allocation.
    /// Memory alignment of the payload is checked too: load the file into a
    /// 64-byte-aligned buffer (any `include_bytes!` wrapped in an aligned
    /// struct, an mmap, or `AlignedBytes` in std).
    pub fn parse(bytes: &'a [u8]) -> R<Blob<'a>> {
        let len = bytes.len() as u64;
        if bytes.len() < HEADER_BYTES {
            return Err(BlobError::Truncated { what: "header", needed: HEADER_BYTES as u64, len });
        }
        if bytes[..8] != MAGIC {
            return Err(BlobError::BadMagic);
        }
        let version = u32_at(bytes, 8);
        if version != VERSION {
            return Err(BlobError::UnsupportedVersion { found: version });
        }
        if u32_at(bytes, 12) != ENDIAN_MARK {
            return Err(BlobError::WrongEndianness);
        }
        let header_bytes = u32_at(bytes, 16) as u64;
        let tensor_count = u32_at(bytes, 20);
        let payload_offset = u64_at(bytes, 24);
        let payload_bytes = u64_at(bytes, 32);
        let config_bytes = u32_at(bytes, 40) as u64;
        let bad = |field| BlobError::BadField { field, tensor: None };
        if tensor_count > MAX_TENSORS {
            return Err(bad("tensor_count"));
        }
        if u32_at(bytes, 44) != 0 || bytes[52..64].iter().any(|&b| b != 0) {
            return Err(bad("reserved"));
        }
        let end = payload_offset.checked_add(payload_bytes).ok_or(bad("payload_bytes"))?;
        if end > len {
            return Err(BlobError::Truncated { what: "payload", needed: end, len });
        }
        if end != len {
            return Err(bad("payload_bytes"));
        }
        if header_bytes < HEADER_BYTES as u64 || header_bytes > payload_offset {
            return Err(bad("header_bytes"));
        }
        if !payload_offset.is_multiple_of(PAYLOAD_ALIGN as u64) {
            return Err(bad("payload_offset"));
        }
        // Checksum before interpreting anything variable-length.
        let mut crc = Crc32::new();
        crc.update(&bytes[..CRC_OFFSET]);
        crc.update(&[0; 4]);
        crc.update(&bytes[CRC_OFFSET + 4..]);
        let (stored, computed) = (u32_at(bytes, CRC_OFFSET), crc.finish());
        if stored != computed {
            return Err(BlobError::Corrupt { stored, computed });
        }
        let header_end = header_bytes as usize;
        let config_end = HEADER_BYTES as u64 + config_bytes;
        if config_end > header_bytes {
            return Err(bad("config_bytes"));
        }
        let config = core::str::from_utf8(&bytes[HEADER_BYTES..config_end as usize]).map_err(|_| bad("config"))?;
        // All padding is zero (docs/blob-format.md): after the configuration
        // and between the table and the payload.
        let zero = |r: core::ops::Range<usize>| bytes.get(r).is_some_and(|p| p.iter().all(|&x| x == 0));
        if pad8(config_end as usize) > header_end
            || !zero(config_end as usize..pad8(config_end as usize))
            || !zero(header_end..payload_offset as usize)
        {
            return Err(bad("padding"));
        }
        let payload = &bytes[payload_offset as usize..];
        if !(payload.as_ptr() as usize).is_multiple_of(PAYLOAD_ALIGN) {
            return Err(BlobError::Misaligned);
        }
        let blob =
            Blob { bytes: &bytes[..header_end], config, tensor_count, table: pad8(config_end as usize), payload };
        // Walk the table once to validate every entry; the walk must end at header_bytes.
        let mut at = blob.table;
        for index in 0..tensor_count {
            let (t, next) = blob.entry(at, index)?;
            // Names are unique and no two tensors share payload bytes (data
            // or scales): O(n^2) without allocation, at most MAX_TENSORS entries.
            let mut other = blob.table;
            for j in 0..index {
                let (u, n) = blob.entry(other, j)?;
                if u.name == t.name {
                    return Err(BlobError::DuplicateName { tensor: index });
                }
                let shared = [(t.data, u.data), (t.data, u.scales), (t.scales, u.data), (t.scales, u.scales)];
                if shared.iter().any(|&(a, b)| overlap(a, b)) {
                    return Err(BlobError::Overlap { tensor: index, other: j });
                }
                other = n;
            }
            at = next;
        }
        if at != header_end {
            return Err(bad("header_bytes"));
        }
        Ok(blob)
    }

    /// Where this view lies in the bytes it was parsed from (no lifetime), so
    /// that an owner of those bytes can hand out the view again without
    /// re-validating them ([`BlobIndex::view`]; `OwnedBlob`, std).
    #[cfg(feature = "std")]
    pub(crate) fn index(&self) -> BlobIndex {
        let base = self.bytes.as_ptr() as usize;
        BlobIndex {
            header_end: self.bytes.len(),
            config: (self.config.as_ptr() as usize - base, self.config.len()),
            tensor_count: self.tensor_count,
            table: self.table,
            payload: self.payload.as_ptr() as usize - base,
        }
    }

    /// Reads entry `index` at table offset `at`; returns it and the next offset.
    fn entry(&self, at: usize, index: u32) -> R<(Tensor<'a>, usize)> {
        let b = self.bytes;
        let bad = |field| BlobError::BadField { field, tensor: Some(index) };
        if at + ENTRY_BYTES > b.len() {
            return Err(bad("table"));
        }
        let name_len = u32::from(u16::from_le_bytes([b[at], b[at + 1]])) as usize;
        let dtype = DType::from_code(b[at + 2]).ok_or(bad("dtype"))?;
        let rank = b[at + 3];
        let qscheme = b[at + 4];
        if b[at + 5..at + 8].iter().any(|&x| x != 0) || u32_at(b, at + 36) != 0 {
            return Err(bad("reserved"));
        }
        let data_offset = u64_at(b, at + 8);
        let data_bytes = u64_at(b, at + 16);
        let scale_offset = u64_at(b, at + 24);
        let scale_count = u32_at(b, at + 32) as u64;
        if rank as usize > MAX_RANK {
            return Err(bad("rank"));
        }
        let mut dims = [0u32; MAX_RANK];
        for (i, d) in dims.iter_mut().enumerate() {
            *d = u32_at(b, at + 40 + 4 * i);
            if i >= rank as usize && *d != 0 {
                return Err(bad("shape"));
            }
        }
        let numel =
            dims[..rank as usize].iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64)).ok_or(bad("shape"))?;
        if numel.checked_mul(dtype.size() as u64) != Some(data_bytes) {
            return Err(bad("data_bytes"));
        }
        let name_end = at + ENTRY_BYTES + name_len;
        if name_len == 0 || name_end > b.len() {
            return Err(bad("name"));
        }
        let name = core::str::from_utf8(&b[at + ENTRY_BYTES..name_end]).map_err(|_| bad("name"))?;
        if b.get(name_end..pad8(name_end)).is_none_or(|pad| pad.iter().any(|&x| x != 0)) {
            return Err(bad("padding"));
        }
        let data = self.payload_range(data_offset, data_bytes).ok_or(bad("data_offset"))?;
        let scales = match (dtype, qscheme) {
            (DType::I8, 1) => {
                if rank == 0 || scale_count != dims[0] as u64 {
                    return Err(bad("scale_count"));
                }
                let s = self.payload_range(scale_offset, scale_count * 4).ok_or(bad("scale_offset"))?;
                let finite = s.chunks_exact(4).all(|c| {
                    let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    v.is_finite() && v > 0.0
                });
                if !finite {
                    return Err(bad("scales"));
                }
                if overlap(data, s) {
                    return Err(BlobError::Overlap { tensor: index, other: index });
                }
                s
            }
            (DType::I8, _) => return Err(bad("qscheme")),
            (_, 0) if scale_offset == 0 && scale_count == 0 => &[][..],
            _ => return Err(bad("qscheme")),
        };
        let t = Tensor { name, dtype, rank, dims, data, scales };
        Ok((t, pad8(name_end)))
    }

    fn payload_range(&self, offset: u64, bytes: u64) -> Option<&'a [u8]> {
        let end = offset.checked_add(bytes)?;
        if !offset.is_multiple_of(PAYLOAD_ALIGN as u64) || end > self.payload.len() as u64 {
            return None;
        }
        Some(&self.payload[offset as usize..end as usize])
    }

    /// The model configuration (UTF-8 JSON) stored in the header.
    pub fn config(&self) -> &'a str {
        self.config
    }

    /// Checks the stored configuration against the one the caller expects.
    pub fn expect_config(&self, expected: &str) -> R<()> {
        if self.config == expected {
            Ok(())
        } else {
            Err(BlobError::WrongConfig)
        }
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensor_count as usize
    }

    /// True when the blob holds no tensor.
    pub fn is_empty(&self) -> bool {
        self.tensor_count == 0
    }

    /// Every tensor, in table order.
    pub fn tensors(&self) -> Tensors<'a> {
        Tensors { blob: *self, at: self.table, index: 0 }
    }

    /// The tensor called `name` (linear scan of the table).
    pub fn tensor(&self, name: &str) -> Option<Tensor<'a>> {
        self.tensors().find(|t| t.name == name)
    }
}

/// A validated blob's layout as byte offsets ([`Blob::index`]).
#[cfg(feature = "std")]
#[derive(Clone, Copy, Debug)]
pub(crate) struct BlobIndex {
    header_end: usize,
    config: (usize, usize),
    tensor_count: u32,
    table: usize,
    payload: usize,
}

#[cfg(feature = "std")]
impl BlobIndex {
    /// The view over `bytes`, which must be the bytes [`Blob::parse`]
    /// validated when this index was taken (an owner that never changes
    /// them keeps that promise); `None` if they plainly are not.
    pub(crate) fn view<'a>(&self, bytes: &'a [u8]) -> Option<Blob<'a>> {
        let (c0, clen) = self.config;
        let config = core::str::from_utf8(bytes.get(c0..c0.checked_add(clen)?)?).ok()?;
        Some(Blob {
            bytes: bytes.get(..self.header_end)?,
            config,
            tensor_count: self.tensor_count,
            table: self.table,
            payload: bytes.get(self.payload..)?,
        })
    }
}

/// Iterator over a validated blob's tensors.
#[derive(Clone, Debug)]
pub struct Tensors<'a> {
    blob: Blob<'a>,
    at: usize,
    index: u32,
}

impl<'a> Iterator for Tensors<'a> {
    type Item = Tensor<'a>;

    fn next(&mut self) -> Option<Tensor<'a>> {
        if self.index >= self.blob.tensor_count {
            return None;
        }
        // Validated by `parse`, so this cannot fail; stop quietly if it did.
        let (t, next) = self.blob.entry(self.at, self.index).ok()?;
        self.at = next;
        self.index += 1;
        Some(t)
    }
}
