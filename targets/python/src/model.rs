//! `semradiff.Model`: a model file (f32 safetensors or blob) or a state
//! dict, with its configuration.

use crate::arrays::{c_order, typed};
use crate::errors::{input, raise, Kind};
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use semradiff_tools::model_io::config;
use semradiff_tools::model_io::{ModelFile, ModelKind};
use semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource;
use std::path::PathBuf;
use std::sync::Arc;

/// A Sem-RaDiff model (both stages and the pre-processing configuration).
///
/// Open a file with ``Model.open(path)`` (f32 safetensors from
/// ``semradiff init-model`` / the trainer, or a blob from ``export``), or
/// build one from a PyTorch state dict with ``Model.from_state_dict``.
/// A model is immutable; any number of ``Pipeline`` objects may be made
/// from it (the weights are copied into each pipeline's arena).
#[pyclass(module = "semradiff", frozen)]
#[derive(Clone)]
pub struct Model {
    pub(crate) file: Arc<ModelFile>,
    /// The safetensors image (what `export` reads), `None` for a blob.
    pub(crate) safetensors: Option<Arc<Vec<u8>>>,
    /// Where it came from (`path`, or `<state dict>`), for messages.
    pub(crate) origin: String,
}

impl Model {
    /// Reads and opens the model file at `p` (FileError / ModelError).
    pub(crate) fn open_path(p: &std::path::Path) -> PyResult<Model> {
        let bytes = semradiff_tools::io::read_bounded::read_file_bounded(
            p,
            "a model file",
            semradiff_tools::io::read_bounded::MAX_MODEL_BYTES,
        )
        .map_err(|e| raise(Kind::File, e.into()))?;
        Model::from_image(bytes, p.display().to_string())
    }

    fn from_image(bytes: Vec<u8>, origin: String) -> PyResult<Model> {
        let st = (!bytes.starts_with(semradiff_tools::model_io::file::BLOB_MAGIC)).then(|| Arc::new(bytes.clone()));
        let file = ModelFile::from_bytes(bytes).map_err(|e| raise(Kind::Model, e.context(origin.clone())))?;
        Ok(Model { file: Arc::new(file), safetensors: st, origin })
    }

    /// The safetensors source of this model (for `export`), or a ModelError for a blob.
    pub(crate) fn safetensors_source(&self) -> PyResult<SafetensorsSource> {
        let bytes = self.safetensors.as_ref().ok_or_else(|| {
            crate::errors::ModelError::new_err(format!(
                "{} is a blob: export reads f32 safetensors models (its own source)",
                self.origin
            ))
        })?;
        SafetensorsSource::from_bytes(bytes.as_ref().clone()).map_err(crate::errors::ModelError::new_err)
    }
}

/// A JSON text as a Python object (`json.loads`).
pub(crate) fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// A Python object as JSON text (`json.dumps`).
pub(crate) fn py_to_json(obj: &Bound<'_, PyAny>) -> PyResult<String> {
    obj.py().import("json")?.call_method1("dumps", (obj,))?.extract()
}

/// An `os.PathLike` or `str` argument as a path.
pub(crate) fn path_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<PathBuf> {
    let fs = obj.py().import("os")?.call_method1("fspath", (obj,)).map_err(|_| {
        input(format!(
            "`{what}` must be a path (str or os.PathLike), got {}",
            obj.get_type().name().map_or("?".into(), |n| n.to_string())
        ))
    })?;
    Ok(PathBuf::from(fs.extract::<String>()?))
}

/// The safetensors image of a `{name: ndarray}` dict (float32 or float16
/// arrays, any memory order; `num_batches_tracked` counters dropped) with
/// `metadata`. Shared by `Model.from_state_dict` and `backbone_run`.
pub(crate) fn state_dict_image(tensors: &Bound<'_, PyDict>, metadata: Option<(&str, String)>) -> PyResult<Vec<u8>> {
    use safetensors::tensor::{Dtype, TensorView};
    let mut owned: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (k, v) in tensors.iter() {
        let name: String = k.extract().map_err(|_| input(format!("state dict key {k} is not a str")))?;
        // PyTorch's BatchNorm step counter: bookkeeping, not a weight.
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        let what = name.clone();
        let v = match v.getattr("numpy") {
            // A torch.Tensor passed as it is: `.detach().cpu().numpy()`.
            Ok(_) if !v.hasattr("__array_interface__")? => {
                v.call_method0("detach")?.call_method0("cpu")?.call_method0("numpy")?
            }
            _ => v,
        };
        let is_f16 = v.getattr("dtype").map(|d| d.to_string() == "float16").unwrap_or(false);
        if is_f16 {
            let a = typed::<half::f16>(&v, &what, "float16")?;
            let bytes = c_order(&a).iter().flat_map(|x| x.to_le_bytes()).collect();
            owned.push((name, a.shape().to_vec(), Dtype::F16, bytes));
        } else {
            let a = typed::<f32>(&v, &what, "float32")?;
            let bytes = c_order(&a).iter().flat_map(|x| x.to_le_bytes()).collect();
            owned.push((name, a.shape().to_vec(), Dtype::F32, bytes));
        }
    }
    let mut views = Vec::with_capacity(owned.len());
    for (n, s, d, b) in &owned {
        let view = TensorView::new(*d, s.clone(), b).map_err(|e| input(format!("tensor `{n}`: {e}")))?;
        views.push((n.as_str(), view));
    }
    let meta = metadata.map(|(k, v)| std::collections::HashMap::from([(k.to_string(), v)]));
    safetensors::serialize(views, meta).map_err(|e| input(format!("serializing the state dict: {e}")))
}

#[pymethods]
impl Model {
    /// Model.open(path) -> Model
    ///
    /// Opens an f32 safetensors model (configuration in its metadata) or a
    /// weight blob (``semradiff export``), told apart by the first bytes,
    /// with the checks of ``semradiff run`` (configuration, tensor names,
    /// finite weights). Raises FileError (missing / unreadable file) or
    /// ModelError.
    #[staticmethod]
    fn open(py: Python<'_>, path: &Bound<'_, PyAny>) -> PyResult<Model> {
        let p = path_arg(path, "path")?;
        py.detach(|| Model::open_path(&p))
    }

    /// Model.from_state_dict(config, state_dict) -> Model
    ///
    /// A model from its configuration (a dict as ``Model.config`` returns,
    /// i.e. the ``semradiff.model`` metadata of docs/model-format.md) and a
    /// state dict ``{name: ndarray}`` with ``stage1.`` / ``stage2.`` names
    /// (``{k: v.numpy() for k, v in model.state_dict().items()}``; torch
    /// tensors are converted too). Arrays: float32 or float16, any memory
    /// order (copied); ``num_batches_tracked`` entries are dropped. No file
    /// is written. Raises InputError (an array) or ModelError.
    #[staticmethod]
    fn from_state_dict(config: &Bound<'_, PyDict>, state_dict: &Bound<'_, PyDict>) -> PyResult<Model> {
        let text = py_to_json(config.as_any())?;
        let parsed = config::parse(&text).map_err(|e| crate::errors::ModelError::new_err(format!("config: {e}")))?;
        let meta = (config::METADATA_KEY, config::to_json(&parsed.config, &parsed.preset));
        let image = state_dict_image(state_dict, Some(meta))?;
        Model::from_image(image, "<state dict>".into())
    }

    /// The configuration as a dict (preset, pre-processing, both stages,
    /// sigma, sampler): the ``semradiff.model`` metadata.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &config::to_json(self.file.config(), &self.file.parsed.preset))
    }

    /// The preset name the configuration carries (``tiny``, ``ours-m``, ...).
    #[getter]
    fn preset(&self) -> String {
        self.file.parsed.preset.clone()
    }

    /// ``"safetensors"`` or ``"blob"``.
    #[getter]
    fn kind(&self) -> &'static str {
        match self.file.kind {
            ModelKind::Safetensors => "safetensors",
            ModelKind::Blob => "blob",
        }
    }

    /// The precision the model runs in by default: ``"f32"`` for safetensors,
    /// a blob's own (``"f16"``, ``"int8"``).
    #[getter]
    fn precision(&self) -> &'static str {
        self.file.precision().name()
    }

    /// The cube shape a frame must have: ``(R, E, A)`` range, elevation, azimuth bins.
    #[getter]
    fn cube_shape(&self) -> (usize, usize, usize) {
        let s = &self.file.config().preprocess.sensor;
        (s.range.bins, s.elevation.bins, s.azimuth.bins)
    }

    /// M: the most Stage I voxels per inference (the default ``max_voxels``).
    #[getter]
    fn max_voxels(&self) -> usize {
        self.file.config().max_voxels()
    }

    fn __repr__(&self) -> String {
        format!("Model({}, {}, preset {}, {})", self.origin, self.kind(), self.preset(), self.precision())
    }
}
