//! PTv3 checkpoint I/O: Pointcept constructor kwargs (`PTV3.json`) and
//! safetensors state dicts, for `semradiff backbone-run` and the tests.

pub mod config_json;
pub mod safetensors_source;
