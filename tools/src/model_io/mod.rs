//! Sem-RaDiff model files (docs/model-format.md): the configuration JSON,
//! safetensors / blob containers as a `WeightSource`, the deterministic
//! generated weights of `init-model`.

pub mod config;
pub mod export;
pub mod file;
pub mod generated;

pub use file::{ModelFile, ModelKind};
