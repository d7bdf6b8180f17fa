//! # semradiff for Python (`semradiff._native`)
//!
//! The runtime in a PyTorch user's notebook: numpy arrays in and out, the
//! same bits as the `semradiff` command line. Built by maturin
//! (`pyproject.toml`) into the `semradiff` package, whose `__init__.py`
//! re-exports everything here and whose `__init__.pyi` holds the types.
//!
//! ## Files
//!
//! - [`errors`]: the exception hierarchy and error -> exception mapping;
//! - [`arrays`]: dtype / shape / memory-order rules of every array argument;
//! - [`model`]: `Model` (files, state dicts, configuration);
//! - [`pipeline`]: `Pipeline` (push, infer, arena and plan);
//! - [`backbone`]: `backbone_run` (a PTv3 checkpoint stage by stage);
//! - [`commands`]: `export`, `quant_check`, `eval`, `simulate`, `mem`.

pub mod arrays;
pub mod backbone;
pub mod commands;
pub mod errors;
pub mod model;
pub mod pipeline;

use pyo3::prelude::*;

/// The kernel set the runtime chose for this process and the CPU features
/// it saw, e.g. ``kernels: avx2 (cpu: avx2 fma f16c popcnt)``.
#[pyfunction]
fn kernels() -> String {
    semradiff_tools::cmd::kernels_line()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("Error", py.get_type::<errors::Error>())?;
    m.add("InputError", py.get_type::<errors::InputError>())?;
    m.add("ModelError", py.get_type::<errors::ModelError>())?;
    m.add("ArenaTooSmall", py.get_type::<errors::ArenaTooSmall>())?;
    m.add("FileError", py.get_type::<errors::FileError>())?;
    m.add_class::<model::Model>()?;
    m.add_class::<pipeline::Pipeline>()?;
    m.add_function(wrap_pyfunction!(backbone::backbone_run, m)?)?;
    m.add_function(wrap_pyfunction!(commands::export, m)?)?;
    m.add_function(wrap_pyfunction!(commands::quant_check, m)?)?;
    m.add_function(wrap_pyfunction!(commands::eval, m)?)?;
    m.add_function(wrap_pyfunction!(commands::simulate, m)?)?;
    m.add_function(wrap_pyfunction!(commands::mem, m)?)?;
    m.add_function(wrap_pyfunction!(kernels, m)?)?;
    Ok(())
}
