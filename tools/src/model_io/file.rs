//! Model files: an f32 safetensors file (init-model, the trainer) or a blob
//! (the exporter), told apart by their first bytes; both give the
//! configuration and a `WeightSource` (docs/model-format.md).

use super::config::{self, ParsedConfig, METADATA_KEY};
use crate::io::read_bounded::{read_file_bounded_into, MAX_MODEL_BYTES};
use crate::ptv3_io::safetensors_source::SafetensorsSource;
use anyhow::{anyhow, bail, Context, Result};
use semradiff_quant::blob::{AlignedBytes, OwnedBlob, MAGIC};
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::{ModelConfig, STAGE1_PREFIX, STAGE2_PREFIX, TEACHER_PREFIX};
use semradiff_runtime::Error;
use std::path::Path;

/// The blob magic (docs/blob-format.md).
pub const BLOB_MAGIC: &[u8; 8] = &MAGIC;

/// Which container a model file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    /// safetensors with the configuration in `__metadata__`.
    Safetensors,
    /// `.srb` blob.
    Blob,
}

/// An opened model: configuration and weights.
pub struct ModelFile {
    /// Container kind.
    pub kind: ModelKind,
    /// Configuration (validated) and preset name.
    pub parsed: ParsedConfig,
    source: Source,
}

/// A model file as read: a blob in aligned memory, anything else as is.
enum FileImage {
    Blob(AlignedBytes),
    Other(Vec<u8>),
}

impl AsMut<[u8]> for FileImage {
    fn as_mut(&mut self) -> &mut [u8] {
        match self {
            FileImage::Blob(b) => b.as_bytes_mut(),
            FileImage::Other(v) => v,
        }
    }
}

enum Source {
    Safetensors(SafetensorsSource),
    Blob(OwnedBlob),
}

impl std::fmt::Debug for ModelFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ModelFile({:?}, preset {})", self.kind, self.parsed.preset)
    }
}

impl ModelFile {
    /// Opens `path`, detecting the container, and checks the configuration
    /// and that every tensor belongs to `stage1.`, `stage2.` or `teacher.`
    /// (all the teacher's tensors exactly when the configuration records
    /// one: [`check_teacher`]). Only a
    /// regular file of at most [`MAX_MODEL_BYTES`] is read (a FIFO or device
    /// is refused without blocking).
    /// A blob is read straight into the aligned memory it is used from
    /// (the file is held once).
    pub fn open(path: &Path) -> Result<Self> {
        let image = read_file_bounded_into(path, "a model file", MAX_MODEL_BYTES, |len, head| {
            if head == BLOB_MAGIC {
                FileImage::Blob(AlignedBytes::zeroed(len))
            } else {
                FileImage::Other(vec![0; len])
            }
        })?;
        let file = match image {
            FileImage::Blob(bytes) => Self::from_blob(bytes),
            FileImage::Other(bytes) => Self::from_bytes(bytes),
        };
        file.with_context(|| format!("model {}", path.display()))
    }

    /// [`ModelFile::open`] on a file image.
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self> {
        if bytes.starts_with(BLOB_MAGIC) {
            return Self::from_blob(AlignedBytes::new(&bytes));
        }
        let file = {
            let st =
                SafetensorsSource::from_bytes(bytes).map_err(|e| anyhow!("not a safetensors file or blob: {e}"))?;
            let text = st.meta(METADATA_KEY).ok_or_else(|| {
                anyhow!("no `{METADATA_KEY}` configuration in the safetensors metadata (write one with init-model)")
            })?;
            let parsed = config::parse(text).map_err(|e| anyhow!("configuration: {e}"))?;
            ModelFile { kind: ModelKind::Safetensors, parsed, source: Source::Safetensors(st) }
        };
        Self::checked(file)
    }

    /// [`ModelFile::open`] on a blob file image in aligned memory (kept,
    /// not copied).
    fn from_blob(bytes: AlignedBytes) -> Result<Self> {
        let source = OwnedBlob::from_aligned(bytes).map_err(|e| anyhow!("invalid blob: {e}"))?;
        let parsed = config::parse(source.blob().config()).map_err(|e| anyhow!("blob configuration: {e}"))?;
        Self::checked(ModelFile { kind: ModelKind::Blob, parsed, source: Source::Blob(source) })
    }

    /// `file` after the tensor and teacher checks.
    fn checked(file: Self) -> Result<Self> {
        check_tensors(&file)?;
        check_teacher(file.config(), &file)?;
        Ok(file)
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.parsed.config
    }

    /// The blob's dtypes count (f32, f16, i8 tensors), or `None` for safetensors.
    pub fn blob_dtypes(&self) -> Option<[usize; 3]> {
        match &self.source {
            Source::Blob(b) => Some(b.weights().dtype_counts()),
            Source::Safetensors(_) => None,
        }
    }

    /// The precision this file runs in by default: a blob's
    /// ([`semradiff_quant::blob::precision_of`] its dtypes, the rule the
    /// firmware uses too), f32 for safetensors.
    pub fn precision(&self) -> Precision {
        match &self.source {
            Source::Blob(b) => b.weights().precision(),
            Source::Safetensors(_) => Precision::F32,
        }
    }

    /// [`ModelFile::precision`], or [`Precision::Int8Attention`] when
    /// `int8_attention` (the `--int8-attention` flag; an int8 blob only).
    pub fn precision_with(&self, int8_attention: bool) -> anyhow::Result<Precision> {
        match (self.precision(), int8_attention) {
            (p, false) => Ok(p),
            (Precision::Int8, true) => Ok(Precision::Int8Attention),
            (p, true) => {
                anyhow::bail!(
                    "--int8-attention needs an int8 blob (semradiff export --dtype int8), not a {} model",
                    p.name()
                )
            }
        }
    }
}

/// The tensor checks every model file passes ([`ModelFile::from_bytes`],
/// and the C ABI's zero-copy blob reader): every tensor belongs to
/// `stage1.`, `stage2.` or `teacher.`, and no weight is NaN or infinite
/// (the runtime would refuse it at load without naming the tensor).
pub fn check_tensors(src: &dyn WeightSource) -> Result<()> {
    let mut stray = Vec::new();
    src.visit_names(&mut |n| {
        if ![STAGE1_PREFIX, STAGE2_PREFIX, TEACHER_PREFIX].iter().any(|p| n.starts_with(p)) {
            stray.push(n.to_string());
        }
    });
    if !stray.is_empty() {
        bail!("{} unknown tensor(s) outside `stage1.` / `stage2.` / `teacher.`: {}", stray.len(), stray.join(", "));
    }
    // Values the runtime would refuse at load, named here (its error
    // names no tensor): non-finite weights (the blob reader already
    // refuses int8 scales that are not finite and positive).
    if let Some(bad) = crate::ptv3_io::first_non_finite(src) {
        bail!("{bad}");
    }
    Ok(())
}

/// The teacher's tensors against the configuration: with a
/// `stage2_networks.teacher` entry, every key of Stage II's set with
/// `stage2.` replaced by `teacher.` (the first missing one is named);
/// without, none at all (version-1 files are student-only). Shapes are
/// checked at load like Stage II's.
pub fn check_teacher(cfg: &ModelConfig, src: &dyn WeightSource) -> Result<()> {
    let mut present = Vec::new();
    src.visit_names(&mut |n| {
        if n.starts_with(TEACHER_PREFIX) {
            present.push(n.to_string());
        }
    });
    if cfg.networks.teacher.is_none() {
        if let Some(first) = present.first() {
            bail!(
                "{} `teacher.` tensor(s) (first `{first}`) but the configuration records no teacher \
                 (`stage2_networks.teacher`; a version-1 configuration is student-only)",
                present.len()
            );
        }
        return Ok(());
    }
    // The runtime's check knows both BatchNorm forms (PyTorch's four
    // tensors, the exporter's folded pair), so a blob is checked alike.
    use semradiff_runtime::ptv3::weights::IssueKind;
    use semradiff_runtime::ptv3::{check_weights, LoadOptions};
    let mut missing = None;
    let opts = LoadOptions { prefix: TEACHER_PREFIX, conv_layout: None };
    check_weights(&cfg.stage2, src, opts, None, &mut |i| {
        if i.kind == IssueKind::Missing && missing.is_none() {
            missing = Some(i.name.to_string());
        }
    })?;
    if let Some(key) = missing {
        bail!(
            "the teacher's tensor set is partial: `{key}` is missing ({} `teacher.` tensor(s) present; a model \
             holds all of Stage II's keys under `teacher.` or none)",
            present.len()
        );
    }
    Ok(())
}

impl WeightSource for ModelFile {
    fn dims(&self, name: &str) -> Option<Dims> {
        match &self.source {
            Source::Safetensors(s) => s.dims(name),
            Source::Blob(b) => b.weights().dims(name),
        }
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        match &self.source {
            Source::Safetensors(s) => s.read(name, out),
            Source::Blob(b) => b.weights().read(name, out),
        }
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        match &self.source {
            Source::Safetensors(s) => s.visit_names(f),
            Source::Blob(b) => b.weights().visit_names(f),
        }
    }

    fn read_i8(&self, name: &str, q: &mut [i8], scales: &mut [f32]) -> Result<bool, Error> {
        match &self.source {
            Source::Safetensors(_) => Ok(false),
            Source::Blob(b) => b.weights().read_i8(name, q, scales),
        }
    }
}

/// Writes an f32 safetensors model file: `tensors` (name, shape, values)
/// and the configuration in `__metadata__`. Written to a temporary file
/// next to `path` and renamed, so a failure leaves nothing half-written.
pub fn write_safetensors(
    path: &Path,
    cfg: &ModelConfig,
    preset: &str,
    extra_metadata: &[(&str, String)],
    tensors: &[(String, Vec<usize>, Vec<f32>)],
) -> Result<u64> {
    let data = safetensors_bytes(cfg, preset, extra_metadata, tensors)?;
    crate::io::out_dir::write_file_atomic(path, &data)?;
    Ok(data.len() as u64)
}

/// The bytes [`write_safetensors`] writes (an in-memory model file).
pub fn safetensors_bytes(
    cfg: &ModelConfig,
    preset: &str,
    extra_metadata: &[(&str, String)],
    tensors: &[(String, Vec<usize>, Vec<f32>)],
) -> Result<Vec<u8>> {
    use safetensors::tensor::{Dtype, TensorView};
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.iter().map(|(n, s, v)| (n.clone(), s.clone(), bytemuck_f32(v))).collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (n, s, b) in &bytes {
        views.push((n.as_str(), TensorView::new(Dtype::F32, s.clone(), b).map_err(|e| anyhow!("tensor {n}: {e}"))?));
    }
    let mut meta = std::collections::HashMap::new();
    meta.insert(METADATA_KEY.to_string(), config::to_json(cfg, preset));
    for (k, v) in extra_metadata {
        meta.insert(k.to_string(), v.clone());
    }
    safetensors::serialize(views, Some(meta)).map_err(|e| anyhow!("serializing: {e}"))
}

fn bytemuck_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// `e` as a command-line error; a name / shape mismatch gets the weight
/// report of each stage appended (which tensors are missing, unexpected or
/// mis-shaped, with their shapes), since the runtime's error only counts
/// them.
pub fn explain_load_error(e: Error, cfg: &ModelConfig, src: &dyn WeightSource) -> anyhow::Error {
    use semradiff_runtime::ptv3::{LoadOptions, WeightReport};
    if let Error::BadValue { what, .. } = e {
        // The runtime names no tensor: find it.
        let f16_max = half::f16::MAX.to_f32();
        let found = if what.contains("f16 range") {
            crate::ptv3_io::first_value(src, &|v| v.is_nan() || v.abs() > f16_max)
        } else if what.starts_with("weight") {
            crate::ptv3_io::first_value(src, &|v| !v.is_finite())
        } else {
            None
        };
        return match found {
            Some((tensor, index, value)) => anyhow!("{e}: tensor `{tensor}` holds {value} at flat index {index}"),
            None => e.into(),
        };
    }
    if !matches!(e, Error::WeightMismatch { .. }) {
        return e.into();
    }
    let mut text = format!("{e}");
    let teacher = cfg.networks.teacher.map(|_| (TEACHER_PREFIX, &cfg.stage2));
    for (prefix, stage) in [(STAGE1_PREFIX, &cfg.stage1), (STAGE2_PREFIX, &cfg.stage2)].into_iter().chain(teacher) {
        match WeightReport::check(stage, src, LoadOptions { prefix, conv_layout: None }) {
            Ok(r) if r.counts.total() > 0 => text += &format!("\n{prefix}*: {r}"),
            Ok(_) => {}
            Err(e) => text += &format!("\n{prefix}*: the check failed: {e}"),
        }
    }
    anyhow!(text.trim_end().to_string())
}
