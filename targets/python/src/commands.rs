//! The command line's other tools as functions: `export`, `quant_check`,
//! `eval`, `simulate`, `mem`. Each calls the `semradiff-tools` library
//! function behind the command and returns its report as Python data.

use crate::errors::{input, raise, Kind};
use crate::model::{json_to_py, path_arg, Model};
use pyo3::prelude::*;
use semradiff_tools::cmd::{eval as eval_cmd, mem as mem_cmd, quant_check as qc, simulate as simulate_cmd};
use semradiff_tools::model_io::export::{export as export_blob, ExportDtype, ExportOptions};
use semradiff_tools::model_io::ModelFile;
use std::path::PathBuf;
use std::sync::Arc;

/// A model argument: a `Model` or a path (opened as `semradiff run` does),
/// with the name the reports give it.
fn model_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Arc<ModelFile>, String)> {
    if let Ok(m) = obj.cast::<Model>() {
        let m = m.get();
        return Ok((m.file.clone(), m.origin.clone()));
    }
    let p = path_arg(obj, what)?;
    let f = ModelFile::open(&p).map_err(|e| raise(Kind::Model, e))?;
    Ok((Arc::new(f), p.display().to_string()))
}

/// export(weights, dtype, out, fold_batch_norm=True, force=False) -> dict
///
/// An f32 safetensors model (a ``Model`` from a safetensors file or a state
/// dict, or a path) -> a weight blob at ``out`` (``dtype``: ``"f32"``,
/// ``"f16"`` or ``"int8"``; BatchNorm folded where exact unless
/// ``fold_batch_norm=False``), as ``semradiff export``. Written atomically;
/// an existing ``out`` is an error unless ``force``. Returns ``{"tensors":
/// [{"name", "shape", "dtype", "bytes", "max_abs_error"}], "folded":
/// [full, partial], "unfolded_channels", "blob_bytes", "out"}``.
#[pyfunction]
#[pyo3(signature = (weights, dtype, out, fold_batch_norm=true, force=false))]
pub fn export<'py>(
    py: Python<'py>,
    weights: &Bound<'py, PyAny>,
    dtype: &str,
    out: &Bound<'py, PyAny>,
    fold_batch_norm: bool,
    force: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let dtype = match dtype {
        "f32" => ExportDtype::F32,
        "f16" => ExportDtype::F16,
        "int8" => ExportDtype::Int8,
        o => return Err(input(format!("dtype \"{o}\": expected \"f32\", \"f16\" or \"int8\""))),
    };
    let model = match weights.cast::<Model>() {
        Ok(m) => m.get().clone(),
        Err(_) => Model::open_path(&path_arg(weights, "weights")?)?,
    };
    let src = model.safetensors_source()?;
    let out: PathBuf = path_arg(out, "out")?;
    semradiff_tools::io::out_dir::check_file_out(&out).map_err(|e| raise(Kind::File, e.context("out")))?;
    if out.exists() && !force {
        return Err(crate::errors::FileError::new_err(format!("{} exists (force=True replaces it)", out.display())));
    }
    let opts = ExportOptions {
        dtype,
        fold_batch_norm,
        stage1_prefix: "stage1.".into(),
        stage2_prefix: "stage2.".into(),
        teacher_prefix: "teacher.".into(),
        preset: model.file.parsed.preset.clone(),
    };
    let report = py.detach(|| {
        let r = export_blob(&src, model.file.config(), &opts).map_err(|e| raise(Kind::Model, e))?;
        semradiff_tools::io::out_dir::write_file_atomic(&out, &r.blob).map_err(|e| raise(Kind::File, e))?;
        Ok::<_, PyErr>(r)
    })?;
    let tensors: Vec<serde_json::Value> = report
        .tensors
        .iter()
        .map(|t| {
            serde_json::json!({"name": t.name, "shape": t.shape, "dtype": t.dtype, "bytes": t.bytes,
                               "max_abs_error": t.max_abs_error})
        })
        .collect();
    let v = serde_json::json!({
        "tensors": tensors,
        "folded": report.folded,
        "unfolded_channels": report.unfolded_channels,
        "blob_bytes": report.blob.len(),
        "out": out.display().to_string(),
    });
    json_to_py(py, &v.to_string())
}

/// quant_check(weights, blob, data, frames=None, sampler=None, seed=0, threads=1, int8_attention=False, max_miou_drop=None, min_label_agreement=None) -> dict
///
/// The reference model ``weights`` and the exported ``blob`` (each a
/// ``Model`` or a path) side by side on the sequence directory ``data``:
/// the content of ``semradiff quant-check --json`` (``layers`` with
/// ``sqnr_db`` / ``cosine`` per stage, Stage I and final label agreement,
/// ``metrics`` by threshold: reference, checked, delta; ``violations`` of
/// the given thresholds, empty when they pass: a failed gate is reported
/// there, not raised).
#[pyfunction]
#[pyo3(signature = (weights, blob, data, frames=None, sampler=None, seed=0, threads=1, int8_attention=false,
                    max_miou_drop=None, min_label_agreement=None, edm_on_student=false))]
#[allow(clippy::too_many_arguments)]
pub fn quant_check<'py>(
    py: Python<'py>,
    weights: &Bound<'py, PyAny>,
    blob: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    frames: Option<usize>,
    sampler: Option<String>,
    seed: u64,
    threads: usize,
    int8_attention: bool,
    max_miou_drop: Option<f64>,
    min_label_agreement: Option<f64>,
    edm_on_student: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let (reference, rname) = model_arg(weights, "weights")?;
    let (checked, bname) = model_arg(blob, "blob")?;
    let data = path_arg(data, "data")?;
    if !(1..=semradiff_tools::cmd::MAX_THREADS).contains(&threads) {
        return Err(input(format!("threads is {threads}, must be 1..={}", semradiff_tools::cmd::MAX_THREADS)));
    }
    for (what, v) in [("max_miou_drop", max_miou_drop), ("min_label_agreement", min_label_agreement)] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(input(format!("{what} must be finite")));
        }
    }
    let opts = qc::CompareOptions {
        frames,
        sampler,
        seed,
        threads,
        int8_attention,
        edm_on_student,
        max_miou_drop,
        min_label_agreement,
    };
    let report = py
        .detach(|| qc::compare((&reference, &rname), (&checked, &bname), &data, &opts))
        .map_err(|e| raise(Kind::Input, e))?;
    json_to_py(py, &serde_json::to_string(&report).map_err(|e| input(e.to_string()))?)
}

/// eval(model, data, int8=None, edm_steps=None, frames=None, score_warmup=False, seed=0, threads=1, edm_on_student=False) -> list
///
/// The paper's metric table (``semradiff eval``) on the sequence directory
/// ``data``: CFAR, Stage I, Sem-RaDiff one-step, the ``int8`` blob if
/// given, and EDM-``edm_steps`` on the model's EDM teacher (``None``: 40
/// with a teacher, no row without; 0: no EDM row; ``edm_on_student``: on
/// the student with EDM preconditioning instead). ``model`` and ``int8``
/// are paths. Returns the rows of ``eval --json`` (``method`` and ``at``:
/// per threshold CD, IoU, precision, recall, per-class IoU, mIoU).
#[pyfunction]
#[pyo3(signature = (model, data, int8=None, edm_steps=None, frames=None, score_warmup=false, seed=0, threads=1,
                    edm_on_student=false))]
#[allow(clippy::too_many_arguments)]
pub fn eval<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    int8: Option<&Bound<'py, PyAny>>,
    edm_steps: Option<usize>,
    frames: Option<usize>,
    score_warmup: bool,
    seed: u64,
    threads: usize,
    edm_on_student: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let args = eval_cmd::EvalArgs {
        model: path_arg(model, "model")?,
        int8: int8.map(|p| path_arg(p, "int8")).transpose()?,
        int8_attention: false,
        data: vec![path_arg(data, "data")?],
        edm_steps,
        edm_on_student,
        frames,
        score_warmup,
        seed,
        threads,
        json: None,
        markdown: None,
    };
    let rows = py.detach(|| eval_cmd::evaluate_rows(&args)).map_err(|e| raise(Kind::Input, e))?;
    json_to_py(py, &serde_json::to_string(&rows).map_err(|e| input(e.to_string()))?)
}

/// simulate(out, preset="tiny", frames=20, seed=1, force=False) -> str
///
/// A synthetic agricultural radar sequence (``semradiff simulate``):
/// cubes, poses, CFAR and LiDAR-like ground truth in the dataset format
/// (docs/dataset.md), written to the directory ``out`` (staged, renamed
/// at the end). The same seed gives the same bytes. Returns ``out``.
#[pyfunction]
#[pyo3(signature = (out, preset="tiny", frames=20, seed=1, force=false))]
pub fn simulate(
    py: Python<'_>,
    out: &Bound<'_, PyAny>,
    preset: &str,
    frames: usize,
    seed: u64,
    force: bool,
) -> PyResult<String> {
    if preset != "tiny" && preset != "paper" {
        return Err(input(format!("preset \"{preset}\": expected \"tiny\" or \"paper\"")));
    }
    let out = path_arg(out, "out")?;
    let args = simulate_cmd::SimulateArgs {
        preset: preset.into(),
        frames,
        seed,
        out: out.clone(),
        dtype: semradiff_tools::dataset::CubeDtype::F32,
        pose_noise: false,
        threads: None,
        force,
        snr_ref_db: None,
        no_noise: false,
        no_multipath: false,
        array: None,
        shown_as: None,
    };
    py.detach(|| simulate_cmd::run(&args)).map_err(|e| raise(Kind::Input, e))?;
    Ok(out.display().to_string())
}

/// mem(model=None, preset=None, sensor=None, threads=1, precision=None, max_edm_steps=40, measure=False) -> dict
///
/// The arena plan by phase in bytes (``semradiff mem --json``) for a model
/// file (path) or a preset (``"tiny"``, ``"ours-m"``, ``"ours-l"``), on
/// its own sensor or ``sensor`` (``"paper"``, ``"tiny"`` or a sensor JSON
/// path), for ``threads`` workers and ``precision`` (``None``: the
/// model's own). ``measure=True`` also runs one synthetic frame and
/// reports the measured high-water mark.
#[pyfunction]
#[pyo3(signature = (model=None, preset=None, sensor=None, threads=1, precision=None, max_edm_steps=40, measure=false))]
#[allow(clippy::too_many_arguments)]
pub fn mem<'py>(
    py: Python<'py>,
    model: Option<&Bound<'py, PyAny>>,
    preset: Option<String>,
    sensor: Option<String>,
    threads: usize,
    precision: Option<String>,
    max_edm_steps: usize,
    measure: bool,
) -> PyResult<Bound<'py, PyAny>> {
    if let Some(p) = precision.as_deref() {
        crate::pipeline::precision_arg(Some(p), semradiff_runtime::ptv3::Precision::F32)?;
    }
    if !(1..=semradiff_tools::cmd::MAX_THREADS).contains(&threads) {
        return Err(input(format!("threads is {threads}, must be 1..={}", semradiff_tools::cmd::MAX_THREADS)));
    }
    let args = mem_cmd::MemArgs {
        model: model.map(|m| path_arg(m, "model")).transpose()?,
        preset,
        sensor,
        threads,
        precision,
        max_edm_steps,
        measure,
        json: true,
    };
    if args.model.is_none() && args.preset.is_none() {
        return Err(input("give model or preset"));
    }
    let r = py.detach(|| mem_cmd::plan_memory(&args)).map_err(|e| raise(Kind::Model, e))?;
    json_to_py(py, &mem_cmd::to_json(&r.plan, r.measured).to_string())
}
