//! Blob writer (std): collects tensors, lays them out, checksums the file.

use super::{
    BlobError, DType, CRC_OFFSET, ENDIAN_MARK, ENTRY_BYTES, HEADER_BYTES, MAGIC, MAX_RANK, MAX_TENSORS, PAYLOAD_ALIGN,
    VERSION,
};
use crate::crc32::crc32;
use std::string::String;
use std::vec::Vec;

struct Entry {
    name: String,
    dtype: DType,
    shape: Vec<u32>,
    data: Vec<u8>,
    scales: Vec<f32>,
}

/// Builds a blob in memory: add tensors, then [`BlobWriter::finish`].
pub struct BlobWriter {
    config: String,
    entries: Vec<Entry>,
}

fn align(n: usize, to: usize) -> usize {
    n.div_ceil(to) * to
}

impl BlobWriter {
    /// A writer whose header carries `config_json` (the model configuration).
    pub fn new(config_json: &str) -> Self {
        BlobWriter { config: config_json.into(), entries: Vec::new() }
    }

    fn push(
        &mut self,
        name: &str,
        dtype: DType,
        shape: &[usize],
        data: Vec<u8>,
        scales: Vec<f32>,
    ) -> Result<(), BlobError> {
        let bad = |field| BlobError::BadField { field, tensor: Some(self.entries.len() as u32) };
        if name.is_empty() || name.len() > u16::MAX as usize {
            return Err(bad("name"));
        }
        if shape.len() > MAX_RANK || shape.iter().any(|&d| d > u32::MAX as usize) {
            return Err(bad("shape"));
        }
        if shape.iter().product::<usize>() * dtype.size() != data.len() {
            return Err(bad("data_bytes"));
        }
        if self.entries.len() >= MAX_TENSORS as usize {
            return Err(bad("tensor_count"));
        }
        if self.entries.iter().any(|e| e.name == name) {
            return Err(BlobError::DuplicateName { tensor: self.entries.len() as u32 });
        }
        let shape = shape.iter().map(|&d| d as u32).collect();
        self.entries.push(Entry { name: name.into(), dtype, shape, data, scales });
        Ok(())
    }

    /// Adds an f32 tensor.
    pub fn add_f32(&mut self, name: &str, shape: &[usize], data: &[f32]) -> Result<(), BlobError> {
        self.push(name, DType::F32, shape, data.iter().flat_map(|v| v.to_le_bytes()).collect(), Vec::new())
    }

    /// Adds an f16 tensor given as IEEE binary16 bit patterns.
    pub fn add_f16_bits(&mut self, name: &str, shape: &[usize], bits: &[u16]) -> Result<(), BlobError> {
        self.push(name, DType::F16, shape, bits.iter().flat_map(|v| v.to_le_bytes()).collect(), Vec::new())
    }

    /// Adds an i32 tensor.
    pub fn add_i32(&mut self, name: &str, shape: &[usize], data: &[i32]) -> Result<(), BlobError> {
        self.push(name, DType::I32, shape, data.iter().flat_map(|v| v.to_le_bytes()).collect(), Vec::new())
    }

    /// Adds a symmetric int8 tensor with one positive finite scale per output
    /// channel (`scales.len() == shape[0]`): value = `q * scales[row]`.
    pub fn add_i8(&mut self, name: &str, shape: &[usize], data: &[i8], scales: &[f32]) -> Result<(), BlobError> {
        let bad = BlobError::BadField { field: "scales", tensor: Some(self.entries.len() as u32) };
        if shape.is_empty() || scales.len() != shape[0] || !scales.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(bad);
        }
        self.push(name, DType::I8, shape, bytemuck::cast_slice(data).to_vec(), scales.to_vec())
    }

    /// Lays out and checksums the blob.
    pub fn finish(&self) -> Vec<u8> {
        let config_end = HEADER_BYTES + self.config.len();
        let mut table_len = 0;
        for e in &self.entries {
            table_len += align(ENTRY_BYTES + e.name.len(), 8);
        }
        let header_bytes = align(config_end, 8) + table_len;
        let payload_offset = align(header_bytes, PAYLOAD_ALIGN);
        // Payload layout: each tensor's data then its scales, each 64-aligned.
        let mut offsets = Vec::with_capacity(self.entries.len());
        let mut p = 0usize;
        for e in &self.entries {
            let data_at = p;
            p = align(p + e.data.len(), PAYLOAD_ALIGN);
            let scale_at = if e.scales.is_empty() { 0 } else { p };
            p = align(p + e.scales.len() * 4, PAYLOAD_ALIGN);
            offsets.push((data_at, scale_at));
        }
        let mut out = vec![0u8; payload_offset + p];
        out[..8].copy_from_slice(&MAGIC);
        out[8..12].copy_from_slice(&VERSION.to_le_bytes());
        out[12..16].copy_from_slice(&ENDIAN_MARK.to_le_bytes());
        out[16..20].copy_from_slice(&(header_bytes as u32).to_le_bytes());
        out[20..24].copy_from_slice(&(self.entries.len() as u32).to_le_bytes());
        out[24..32].copy_from_slice(&(payload_offset as u64).to_le_bytes());
        out[32..40].copy_from_slice(&(p as u64).to_le_bytes());
        out[40..44].copy_from_slice(&(self.config.len() as u32).to_le_bytes());
        out[HEADER_BYTES..config_end].copy_from_slice(self.config.as_bytes());
        let mut at = align(config_end, 8);
        for (e, &(data_at, scale_at)) in self.entries.iter().zip(&offsets) {
            let entry = &mut out[at..at + ENTRY_BYTES];
            entry[0..2].copy_from_slice(&(e.name.len() as u16).to_le_bytes());
            entry[2] = e.dtype as u8;
            entry[3] = e.shape.len() as u8;
            entry[4] = u8::from(e.dtype == DType::I8);
            entry[8..16].copy_from_slice(&(data_at as u64).to_le_bytes());
            entry[16..24].copy_from_slice(&(e.data.len() as u64).to_le_bytes());
            entry[24..32].copy_from_slice(&(scale_at as u64).to_le_bytes());
            entry[32..36].copy_from_slice(&(e.scales.len() as u32).to_le_bytes());
            for (i, d) in e.shape.iter().enumerate() {
                entry[40 + 4 * i..44 + 4 * i].copy_from_slice(&d.to_le_bytes());
            }
            out[at + ENTRY_BYTES..at + ENTRY_BYTES + e.name.len()].copy_from_slice(e.name.as_bytes());
            at += align(ENTRY_BYTES + e.name.len(), 8);
            let d = payload_offset + data_at;
            out[d..d + e.data.len()].copy_from_slice(&e.data);
            let s = payload_offset + scale_at;
            for (i, v) in e.scales.iter().enumerate() {
                out[s + 4 * i..s + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
        let crc = crc32(&out);
        out[CRC_OFFSET..CRC_OFFSET + 4].copy_from_slice(&crc.to_le_bytes());
        out
    }
}

/// A 64-byte-aligned copy of a blob file, for [`super::Blob::parse`].
pub struct AlignedBytes {
    lines: Vec<Line>,
    len: usize,
}

#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Line([u8; 64]);

impl AlignedBytes {
    /// Copies `bytes` into aligned storage.
    pub fn new(bytes: &[u8]) -> Self {
        let mut aligned = Self::zeroed(bytes.len());
        aligned.as_bytes_mut().copy_from_slice(bytes);
        aligned
    }

    /// `len` zero bytes in aligned storage (to read a file into, with no
    /// second copy: [`AlignedBytes::as_bytes_mut`]).
    pub fn zeroed(len: usize) -> Self {
        AlignedBytes { lines: vec![Line([0; 64]); len.div_ceil(64)], len }
    }

    /// The bytes, writable (start 64-byte aligned).
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<Line, u8>(&mut self.lines)[..self.len]
    }

    /// The bytes (start 64-byte aligned).
    pub fn as_bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<Line, u8>(&self.lines)[..self.len]
    }
}
