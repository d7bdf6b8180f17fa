//! What a configuration's checkpoint holds: its tensor and parameter
//! counts ([`tensor_counts`]) and every expected name and shape
//! ([`visit_expected`]).

use super::source::{full_name, Dims};
use crate::error::Result;
use crate::ptv3::config::Ptv3Config;
use crate::ptv3::layout::{self, ConvW, Layout, LinW, NormW, QkvW, Sink};

/// Parameter and buffer counts of a configuration's checkpoint.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TensorCounts {
    /// Tensors (without `num_batches_tracked`).
    pub tensors: usize,
    /// Trainable parameters (PyTorch `parameters()`).
    pub parameters: usize,
    /// BatchNorm running statistics.
    pub buffers: usize,
}

struct CountSink {
    c: TensorCounts,
    layout: Layout,
}

impl Sink for CountSink {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        self.c.tensors += 1 + bias as usize;
        self.c.parameters += out * inp + if bias { out } else { 0 };
        Ok(self.layout.linear(module, out, inp, bias))
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        self.c.tensors += 1 + bias as usize;
        self.c.parameters += k * k * k * cin * cout + if bias { cout } else { 0 };
        Ok(self.layout.conv(module, k, cin, cout, bias))
    }
    fn layer_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        self.c.tensors += 2;
        self.c.parameters += 2 * c;
        Ok(self.layout.norm(c))
    }
    fn batch_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        self.c.tensors += 4;
        self.c.parameters += 2 * c;
        self.c.buffers += 2 * c;
        Ok(self.layout.norm(c))
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        self.linear(module, 3 * c, c, bias)?;
        Ok(self.layout.qkv(module, c, heads, bias))
    }
}

/// Counts the tensors and parameters `cfg` expects.
pub fn tensor_counts(cfg: &Ptv3Config) -> Result<TensorCounts> {
    let mut s = CountSink { c: TensorCounts::default(), layout: Layout::default() };
    layout::visit(cfg, &mut s)?;
    Ok(s.c)
}

/// Calls `f(name, shape)` for every tensor `cfg` expects (no prefix,
/// spconv 2 conv layout, state_dict order) — e.g. to generate weights.
pub fn visit_expected(cfg: &Ptv3Config, f: &mut dyn FnMut(&str, Dims)) -> Result<()> {
    struct Visit<'f> {
        f: &'f mut dyn FnMut(&str, Dims),
        layout: Layout,
    }
    impl Visit<'_> {
        fn t(&mut self, m: &str, leaf: &str, shape: &[usize]) -> Result<()> {
            let n = full_name("", m, leaf)?;
            (self.f)(&n, Dims::new(shape));
            Ok(())
        }
    }
    impl Sink for Visit<'_> {
        fn linear(&mut self, m: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
            self.t(m, "weight", &[out, inp])?;
            if bias {
                self.t(m, "bias", &[out])?;
            }
            Ok(self.layout.linear(m, out, inp, bias))
        }
        fn conv(&mut self, m: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
            self.t(m, "weight", &[cout, k, k, k, cin])?;
            if bias {
                self.t(m, "bias", &[cout])?;
            }
            Ok(self.layout.conv(m, k, cin, cout, bias))
        }
        fn layer_norm(&mut self, m: &str, c: usize) -> Result<NormW> {
            self.t(m, "weight", &[c])?;
            self.t(m, "bias", &[c])?;
            Ok(self.layout.norm(c))
        }
        fn batch_norm(&mut self, m: &str, c: usize) -> Result<NormW> {
            for leaf in ["weight", "bias", "running_mean", "running_var"] {
                self.t(m, leaf, &[c])?;
            }
            Ok(self.layout.norm(c))
        }
        fn qkv(&mut self, m: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
            self.t(m, "weight", &[3 * c, c])?;
            if bias {
                self.t(m, "bias", &[3 * c])?;
            }
            Ok(self.layout.qkv(m, c, heads, bias))
        }
    }
    let mut v = Visit { f, layout: Layout::default() };
    layout::visit(cfg, &mut v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ours_m_parameter_count_matches_pointcept() {
        // baselines.md: 30,281,088 parameters for one ours-m backbone.
        assert_eq!(tensor_counts(&Ptv3Config::ours_m()).unwrap().parameters, 30_281_088);
        // The tiny golden holds 131 tensors.
        assert_eq!(tensor_counts(&Ptv3Config::tiny()).unwrap().tensors, 131);
    }
}
