//! The checkpoint a backbone reads: the [`WeightSource`] trait (implemented
//! by the tools and quant crates over safetensors files or blobs in
//! memory), tensor shapes ([`Dims`]) and how checkpoint names are formed
//! ([`LoadOptions`]: a caller prefix, then the module and the leaf).

use crate::error::{Error, Result};
use crate::ptv3::layout::MAX_NAME;
use crate::sparse::subm_conv::ConvLayout;
use core::fmt::{self, Write};
use heapless::String;

/// Highest tensor rank a [`Dims`] records.
pub const MAX_RANK: usize = 6;
/// Longest accepted name prefix.
pub const MAX_PREFIX: usize = 64;
/// Longest full tensor name (prefix + module + leaf).
pub const MAX_FULL_NAME: usize = MAX_PREFIX + MAX_NAME + 24;

/// A tensor shape (up to [`MAX_RANK`] dimensions are kept; `rank` is exact).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    rank: u8,
    d: [usize; MAX_RANK],
}

impl Dims {
    /// From a shape slice.
    pub fn new(shape: &[usize]) -> Self {
        let mut d = [0; MAX_RANK];
        for (x, &s) in d.iter_mut().zip(shape) {
            *x = s;
        }
        Dims { rank: shape.len().min(255) as u8, d }
    }

    /// The dimensions (at most [`MAX_RANK`]).
    pub fn as_slice(&self) -> &[usize] {
        &self.d[..(self.rank as usize).min(MAX_RANK)]
    }

    /// Element count (saturating).
    pub fn numel(&self) -> usize {
        self.as_slice().iter().fold(1usize, |a, &b| a.saturating_mul(b))
    }
}

impl fmt::Debug for Dims {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

impl fmt::Display for Dims {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.as_slice().iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        if self.rank as usize > MAX_RANK {
            f.write_str(", ...")?;
        }
        f.write_str("]")
    }
}

/// A store of named f32 tensors (a checkpoint).
pub trait WeightSource {
    /// Shape of tensor `name`, or `None` if the source does not hold it.
    fn dims(&self, name: &str) -> Option<Dims>;
    /// Writes tensor `name` as f32 in row-major order into `out`, whose
    /// length is the tensor's element count. Sources holding f16 / bf16
    /// convert here.
    fn read(&self, name: &str, out: &mut [f32]) -> Result<()>;
    /// Calls `f` once with every tensor name the source holds.
    fn visit_names(&self, f: &mut dyn FnMut(&str));
    /// Writes tensor `name` as the source stores it in int8, if it does:
    /// `q` (the tensor's element count, row-major in its stored shape, values
    /// in `[-127, 127]`) and `scales` (one per `shape[0]` row; an element is
    /// `q * scales[row]`). Returns `Ok(true)` when filled from stored int8,
    /// `Ok(false)` (the default) when the source holds no int8 form; the
    /// loader then quantizes [`WeightSource::read`]'s values itself.
    fn read_i8(&self, name: &str, q: &mut [i8], scales: &mut [f32]) -> Result<bool> {
        let _ = (name, q, scales);
        Ok(false)
    }
}

/// How to map checkpoint names and layouts.
#[derive(Clone, Copy, Debug, Default)]
pub struct LoadOptions<'p> {
    /// Prefix before every key (e.g. `"backbone."`); at most [`MAX_PREFIX`] bytes.
    pub prefix: &'p str,
    /// Conv weight layout; `None` detects it from the shape.
    pub conv_layout: Option<ConvLayout>,
}

/// `prefix` + `module` + `.` + `leaf`: a full tensor name.
pub(super) fn full_name(prefix: &str, module: &str, leaf: &str) -> Result<String<MAX_FULL_NAME>> {
    let mut s = String::new();
    write!(s, "{prefix}{module}.{leaf}")
        .map_err(|_| Error::CapacityExceeded { what: "tensor name", capacity: MAX_FULL_NAME })?;
    Ok(s)
}

/// The leaves of a BatchNorm already folded to `y = scale x + shift` (what
/// `semradiff export` writes; docs/blob-format.md), accepted instead of
/// PyTorch's `weight, bias, running_mean, running_var`.
pub const FOLDED_BN: [&str; 2] = ["folded_scale", "folded_shift"];

/// Whether `module` of `src` is stored in the folded form.
pub(super) fn has_folded(src: &dyn WeightSource, prefix: &str, module: &str) -> Result<bool> {
    Ok(src.dims(&full_name(prefix, module, FOLDED_BN[0])?).is_some())
}
