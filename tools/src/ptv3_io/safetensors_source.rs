//! A safetensors file as the runtime's `WeightSource` (F32, F16 and BF16
//! tensors, converted to f32), plus typed reads of I32 / F32 tensors and
//! string metadata (PyTorch checkpoints, golden files, backbone-run inputs).

use safetensors::{Dtype, SafeTensors};
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::Error;
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

/// One tensor's place in the file.
#[derive(Clone, Debug)]
pub struct Entry {
    /// Element type.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Byte range of the data in the file.
    pub bytes: Range<usize>,
}

/// A whole safetensors file in memory.
#[derive(Clone, Debug)]
pub struct SafetensorsSource {
    bytes: Vec<u8>,
    entries: BTreeMap<String, Entry>,
    metadata: HashMap<String, String>,
}

impl SafetensorsSource {
    /// Reads and indexes `path`: a regular file of at most
    /// [`MAX_MODEL_BYTES`](crate::io::read_bounded::MAX_MODEL_BYTES).
    pub fn open(path: &std::path::Path) -> Result<Self, String> {
        use crate::io::read_bounded::{read_file_bounded, MAX_MODEL_BYTES};
        let bytes = read_file_bounded(path, "a safetensors file", MAX_MODEL_BYTES).map_err(|e| e.to_string())?;
        Self::from_bytes(bytes).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Indexes a file image.
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, String> {
        if bytes.starts_with(&semradiff_quant::blob::MAGIC) {
            return Err("a semradiff weight blob (`export` output), not a safetensors file".into());
        }
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| e.to_string())?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(&bytes).map_err(|e| e.to_string())?;
        let base = bytes.as_ptr() as usize;
        let mut entries = BTreeMap::new();
        for (name, view) in st.tensors() {
            let start = view.data().as_ptr() as usize - base;
            let e =
                Entry { dtype: view.dtype(), shape: view.shape().to_vec(), bytes: start..start + view.data().len() };
            entries.insert(name, e);
        }
        Ok(SafetensorsSource { bytes, entries, metadata })
    }

    /// Metadata value.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(|s| s.as_str())
    }

    /// The index entry of `name`.
    pub fn entry(&self, name: &str) -> Option<&Entry> {
        self.entries.get(name)
    }

    /// Tensor names in sorted order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(|s| s.as_str())
    }

    /// An F32 tensor's values and shape.
    pub fn f32s(&self, name: &str) -> Result<(Vec<f32>, Vec<usize>), String> {
        let e = self.entries.get(name).ok_or_else(|| format!("no tensor {name}"))?;
        if e.dtype != Dtype::F32 {
            return Err(format!("{name} is {:?}, not F32", e.dtype));
        }
        let v =
            self.bytes[e.bytes.clone()].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok((v, e.shape.clone()))
    }

    /// An I32 `[N, 3]` tensor as rows.
    pub fn i32_rows3(&self, name: &str) -> Result<Vec<[i32; 3]>, String> {
        let e = self.entries.get(name).ok_or_else(|| format!("no tensor {name}"))?;
        if e.dtype != Dtype::I32 || e.shape.len() != 2 || e.shape[1] != 3 {
            return Err(format!("{name} is {:?} {:?}, not I32 [N, 3]", e.dtype, e.shape));
        }
        let v: Vec<i32> =
            self.bytes[e.bytes.clone()].chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    }
}

impl WeightSource for SafetensorsSource {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.entries.get(name).map(|e| Dims::new(&e.shape))
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        let e = self.entries.get(name).ok_or(Error::WeightRead { reason: "no such tensor" })?;
        let data = &self.bytes[e.bytes.clone()];
        let width = match e.dtype {
            Dtype::F32 => 4,
            Dtype::F16 | Dtype::BF16 => 2,
            _ => return Err(Error::WeightRead { reason: "only F32, F16 and BF16 tensors are supported" }),
        };
        if data.len() != out.len() * width {
            return Err(Error::WeightRead { reason: "element count differs from the request" });
        }
        match e.dtype {
            Dtype::F32 => {
                for (o, b) in out.iter_mut().zip(data.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            Dtype::F16 => {
                for (o, b) in out.iter_mut().zip(data.chunks_exact(2)) {
                    *o = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
            _ => {
                for (o, b) in out.iter_mut().zip(data.chunks_exact(2)) {
                    *o = half::bf16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
        }
        Ok(())
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        for n in self.entries.keys() {
            f(n);
        }
    }
}
