//! The `.srb` weight blob: versioned, checksummed, zero-copy.
//!
//! Layout (all integers little-endian; the full specification, enough to
//! write a reader in C or Python, is `docs/blob-format.md`):
//!
//! ```text
//! 0    fixed header, 64 bytes   magic, version, endianness mark, sizes, CRC-32
//! 64   model configuration      UTF-8 JSON, `config_bytes` long, zero padded to 8
//! ..   tensor table             `tensor_count` entries: 64 fixed bytes + name, padded to 8
//! P    payload                  starts at `payload_offset` (multiple of 64);
//!                               every tensor's data and scales 64-byte aligned
//! ```
//!
//! The reader ([`Blob::parse`]) validates everything before handing out a
//! single view: the CRC-32 over the whole file (the CRC field itself counted
//! as zero), every offset, size, dtype, rank and name, that scales of int8
//! tensors match their output channels, and that no two tensors share
//! payload bytes.

mod preset;
mod reader;
mod weights;
#[cfg(feature = "std")]
mod writer;

pub use preset::{preset_config_of, preset_of, preset_of_config, PRESETS};
pub use reader::{Blob, Tensor, Tensors};
#[cfg(feature = "std")]
pub use weights::OwnedBlob;
pub use weights::{precision_of, BlobWeights, DTypeCounts};
#[cfg(feature = "std")]
pub use writer::{AlignedBytes, BlobWriter};

use core::fmt;

/// First 8 bytes of every blob.
pub const MAGIC: [u8; 8] = *b"SRDBLOB\0";
/// Format version this crate reads and writes.
pub const VERSION: u32 = 1;
/// Written as a little-endian u32; reads back as this value only on a
/// little-endian reader.
pub const ENDIAN_MARK: u32 = 0x0102_0304;
/// Size of the fixed header.
pub const HEADER_BYTES: usize = 64;
/// Size of a tensor table entry before its name.
pub const ENTRY_BYTES: usize = 64;
/// Alignment of the payload and of every tensor in it.
pub const PAYLOAD_ALIGN: usize = 64;
/// Largest tensor rank.
pub const MAX_RANK: usize = 6;
/// Most tensors in one blob (both `ours-l` stages hold 1 418): bounds the
/// reader's allocation-free duplicate-name check, which is quadratic.
pub const MAX_TENSORS: u32 = 4096;
/// Byte offset of the CRC-32 field in the header.
pub const CRC_OFFSET: usize = 48;

/// Element type of a stored tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// IEEE f32.
    F32 = 0,
    /// IEEE f16 (binary16), computed in f32.
    F16 = 1,
    /// Symmetric int8 with one f32 scale per output channel (dim 0).
    I8 = 2,
    /// i32.
    I32 = 3,
    /// u8.
    U8 = 4,
}

impl DType {
    /// From the stored code.
    pub fn from_code(code: u8) -> Option<DType> {
        Some(match code {
            0 => DType::F32,
            1 => DType::F16,
            2 => DType::I8,
            3 => DType::I32,
            4 => DType::U8,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F16 => 2,
            DType::I8 | DType::U8 => 1,
        }
    }

    /// Short lowercase name (`f32`, `f16`, `i8`, `i32`, `u8`).
    pub const fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::I8 => "i8",
            DType::I32 => "i32",
            DType::U8 => "u8",
        }
    }
}

/// Why a blob was refused. Offsets are byte offsets in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlobError {
    /// Shorter than a field it must hold.
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Bytes needed.
        needed: u64,
        /// Bytes present.
        len: u64,
    },
    /// Not a blob (magic mismatch).
    BadMagic,
    /// A format version this reader does not know.
    UnsupportedVersion {
        /// Version found.
        found: u32,
    },
    /// Written with another byte order (or corrupt).
    WrongEndianness,
    /// CRC-32 mismatch: the file is corrupt.
    Corrupt {
        /// CRC stored in the header.
        stored: u32,
        /// CRC computed over the file.
        computed: u32,
    },
    /// A header or table field is inconsistent.
    BadField {
        /// Which field.
        field: &'static str,
        /// Tensor index, when in the table.
        tensor: Option<u32>,
    },
    /// The payload is not aligned in memory (load into a 64-byte-aligned buffer).
    Misaligned,
    /// Two tensors share a name.
    DuplicateName {
        /// Index of the second one.
        tensor: u32,
    },
    /// Two tensors' payload ranges (data or int8 scales) share bytes, so one
    /// would silently alias the other; `other == tensor` when a tensor's own
    /// data and scales overlap.
    Overlap {
        /// Index of the later tensor.
        tensor: u32,
        /// Index of the earlier tensor it overlaps.
        other: u32,
    },
    /// The blob's model configuration does not match what the caller expects.
    WrongConfig,
}

impl fmt::Display for BlobError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            BlobError::Truncated { what, needed, len } => {
                write!(f, "blob truncated: {what} needs {needed} bytes, file has {len}")
            }
            BlobError::BadMagic => write!(f, "not a semradiff blob (bad magic)"),
            BlobError::UnsupportedVersion { found } => {
                write!(f, "blob format version {found} is not supported (this reader knows {VERSION})")
            }
            BlobError::WrongEndianness => {
                write!(f, "blob byte order mark is wrong (big-endian writer or corrupt file)")
            }
            BlobError::Corrupt { stored, computed } => {
                write!(f, "blob is corrupt: CRC-32 {computed:#010x} does not match the stored {stored:#010x}")
            }
            BlobError::BadField { field, tensor: Some(t) } => write!(f, "blob tensor #{t}: invalid `{field}`"),
            BlobError::BadField { field, tensor: None } => write!(f, "blob header: invalid `{field}`"),
            BlobError::Misaligned => write!(f, "blob payload is not 64-byte aligned in memory"),
            BlobError::DuplicateName { tensor } => write!(f, "blob tensor #{tensor} repeats an earlier name"),
            BlobError::Overlap { tensor, other } if tensor == other => {
                write!(f, "blob tensor #{tensor}: its data and scales overlap in the payload")
            }
            BlobError::Overlap { tensor, other } => {
                write!(f, "blob tensor #{tensor} overlaps tensor #{other} in the payload (data or scales)")
            }
            BlobError::WrongConfig => write!(f, "blob model configuration does not match"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for BlobError {}

#[cfg(test)]
mod tests;
