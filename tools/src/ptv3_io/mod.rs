//! PTv3 checkpoint I/O: Pointcept constructor kwargs (`PTV3.json`) and
//! safetensors state dicts, for `semradiff backbone-run` and the tests.

pub mod config_json;
pub mod safetensors_source;

use semradiff_runtime::ptv3::weights::WeightSource;

/// A weight value that is not finite: its tensor, flat index and value.
#[derive(Clone, Debug, PartialEq)]
pub struct NonFiniteWeight {
    /// The tensor's full name.
    pub tensor: String,
    /// Flat (row-major) index of the first offending value.
    pub index: usize,
    /// The value (NaN or an infinity).
    pub value: f32,
}

impl std::fmt::Display for NonFiniteWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = if self.value.is_nan() { "NaN".to_string() } else { format!("{}", self.value) };
        write!(f, "tensor `{}` holds {what} at flat index {}: weights must be finite", self.tensor, self.index)
    }
}

/// The first non-finite value among the float tensors of `src`, tensors in
/// name order (as the runtime would read them, f16 widened and int8
/// dequantized); tensors the source cannot read as floats are skipped
/// (their dtype is reported where they are loaded). The runtime's own
/// check names no tensor, so the command line scans before loading.
pub fn first_non_finite(src: &dyn WeightSource) -> Option<NonFiniteWeight> {
    first_value(src, &|v| !v.is_finite()).map(|(tensor, index, value)| NonFiniteWeight { tensor, index, value })
}

/// The first value of `src` (tensors in name order) for which `bad` holds:
/// `(tensor, flat index, value)`.
pub fn first_value(src: &dyn WeightSource, bad: &dyn Fn(f32) -> bool) -> Option<(String, usize, f32)> {
    let mut names = Vec::new();
    src.visit_names(&mut |n| names.push(n.to_string()));
    let mut buf = Vec::new();
    for tensor in names {
        let Some(d) = src.dims(&tensor) else { continue };
        buf.clear();
        buf.resize(d.numel(), 0.0f32);
        if src.read(&tensor, &mut buf).is_err() {
            continue;
        }
        if let Some(index) = buf.iter().position(|&v| bad(v)) {
            return Some((tensor, index, buf[index]));
        }
    }
    None
}
