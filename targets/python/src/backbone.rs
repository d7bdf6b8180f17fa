//! `semradiff.backbone_run`: a user's PTv3 checkpoint on one point cloud,
//! every stage's output returned (what `semradiff backbone-run` writes).

use crate::arrays::{c_order, check_shape, i32_rows3, matrix, typed};
use crate::errors::{input, raise, Kind};
use crate::model::{path_arg, py_to_json, state_dict_image};
use crate::pipeline::precision_arg;
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use semradiff_runtime::ptv3::{LoadOptions, Precision};
use semradiff_runtime::sparse::subm_conv::ConvLayout;
use semradiff_tools::cmd::backbone_run::{check_backbone_weights, forward};
use semradiff_tools::ptv3_io::config_json;
use semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource;

/// backbone_run(config, weights, grid_coord, feat, precision="f32", prefix="", threads=1, conv_layout=None) -> dict
///
/// Runs a Point Transformer V3 checkpoint on one point cloud.
///
/// - ``config``: the Pointcept constructor kwargs (dict; docs/backbone-run.md).
/// - ``weights``: the state dict ``{name: ndarray}`` (float32 / float16,
///   torch tensors converted) or the path of a safetensors file.
/// - ``grid_coord``: ``[N, 3]`` voxel coordinates (any integer dtype, taken
///   as int32; distinct, >= 0). ``feat``: float32 ``[N, in_channels]``.
/// - ``prefix``: the backbone's key prefix in the state dict (``"backbone."``).
/// - ``conv_layout``: ``"spconv2"`` / ``"spconv1"`` when the shape cannot tell.
///
/// Returns ``{"feat": [N, C], "embedding.feat", "enc0.feat",
/// "enc0.grid_coord", ..., "dec0.feat", "dec0.grid_coord"}`` (float32 /
/// int32 ndarrays), the tensors of ``backbone-run``'s output file.
#[pyfunction]
#[pyo3(signature = (config, weights, grid_coord, feat, precision="f32", prefix="", threads=1, conv_layout=None))]
#[allow(clippy::too_many_arguments)]
pub fn backbone_run<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyDict>,
    weights: &Bound<'py, PyAny>,
    grid_coord: &Bound<'py, PyAny>,
    feat: &Bound<'py, PyAny>,
    precision: &str,
    prefix: &str,
    threads: usize,
    conv_layout: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let cfg = config_json::parse(&py_to_json(config.as_any())?)
        .map_err(|e| crate::errors::ModelError::new_err(format!("config: {e}")))?;
    let source = if let Ok(d) = weights.cast::<PyDict>() {
        SafetensorsSource::from_bytes(state_dict_image(d, None)?).map_err(input)?
    } else {
        let p = path_arg(weights, "weights")?;
        SafetensorsSource::open(&p).map_err(|e| raise(Kind::File, anyhow::anyhow!(e)))?
    };
    let conv_layout = match conv_layout {
        None => None,
        Some("spconv2") => Some(ConvLayout::Spconv2),
        Some("spconv1") => Some(ConvLayout::Spconv1),
        Some(o) => return Err(input(format!("conv_layout \"{o}\": expected \"spconv2\" or \"spconv1\""))),
    };
    let precision: Precision = precision_arg(Some(precision), Precision::F32)?;
    let coords = i32_rows3(grid_coord, "grid_coord")?;
    let f = typed::<f32>(feat, "feat", "float32")?;
    check_shape("feat", f.shape(), &[Some(coords.len()), Some(cfg.in_channels)])?;
    let shape = f.shape().to_vec();
    let values = c_order(&f);
    let values: &[f32] = &values;
    let opts = LoadOptions { prefix, conv_layout };
    // Weight problems are the model's; what remains is the input's.
    let out = py.detach(|| {
        check_backbone_weights(&cfg, &source, opts).map_err(|e| raise(Kind::Model, e))?;
        forward(&cfg, &source, opts, &coords, values, &shape, threads, precision).map_err(|e| raise(Kind::Input, e))
    })?;
    let d = PyDict::new(py);
    let n = coords.len();
    d.set_item("feat", matrix(py, out.feat, n, out.channels)?)?;
    for (key, s) in out.stages {
        d.set_item(format!("{key}.feat"), matrix(py, s.feat, s.rows, s.channels)?)?;
        if key != "embedding" {
            let g: Vec<i32> = s.grid_coord.into_iter().flatten().collect();
            d.set_item(format!("{key}.grid_coord"), matrix(py, g, s.rows, 3)?)?;
        }
    }
    Ok(d)
}
