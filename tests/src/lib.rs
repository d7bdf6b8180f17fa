//! Shared helpers for the end-to-end tests in `tests/tests/`.
//!
//! PTv3: a [`safetensors_source::SafetensorsSource`] (checkpoint reader
//! implementing the runtime's `WeightSource`), the deterministic
//! [`generated::GeneratedWeights`] of tools/reference/GENERATED_WEIGHTS.md,
//! a Pointcept-kwargs JSON reader ([`config_json`]) and the golden-file
//! comparison ([`golden`]), and one backbone forward in a chosen precision
//! ([`backbone_run`]), and a counting global allocator
//! ([`counting_alloc`]).

pub mod backbone_run;
pub mod counting_alloc;
pub mod golden;

pub use semradiff_tools::model_io::generated;
pub use semradiff_tools::ptv3_io::{config_json, safetensors_source};

/// `tests/golden/<name>` of this repository.
pub fn golden_path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("golden").join(name)
}
