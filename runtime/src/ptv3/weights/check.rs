//! The full up-front check of a checkpoint against a configuration: every
//! expected tensor's presence and shape (and, when asked, its values) and
//! every unexpected name under the prefix, each problem an [`IssueKind`].

use super::source::{full_name, has_folded, Dims, LoadOptions, WeightSource, FOLDED_BN, MAX_PREFIX};
use crate::error::{check_finite, Error, Result};
use crate::ptv3::config::Ptv3Config;
use crate::ptv3::layout::{self, ConvW, Layout, LinW, NormW, QkvW, Sink};
use crate::sparse::subm_conv::ConvLayout;

/// Kinds of checkpoint problems.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum IssueKind {
    /// An expected tensor is absent.
    Missing,
    /// A tensor under the prefix that the configuration does not use.
    Extra,
    /// Wrong shape.
    Misshaped,
    /// A conv shape that fits both spconv layouts (set `conv_layout`).
    AmbiguousLayout,
    /// NaN or infinity in the values (only when values are scanned).
    NonFinite,
}

/// One problem, as visited by [`check_weights`].
#[derive(Clone, Copy, Debug)]
pub struct WeightIssue<'n> {
    /// What is wrong.
    pub kind: IssueKind,
    /// Full tensor name (with prefix).
    pub name: &'n str,
    /// The shape the configuration needs (spconv 2 layout for convs).
    pub expected: Option<Dims>,
    /// The shape the source holds.
    pub found: Option<Dims>,
}

/// Problem counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IssueCounts {
    /// Missing tensors.
    pub missing: usize,
    /// Unexpected tensors.
    pub extra: usize,
    /// Mis-shaped tensors.
    pub misshaped: usize,
    /// Conv weights of ambiguous layout.
    pub ambiguous: usize,
    /// Tensors with non-finite values.
    pub non_finite: usize,
}

impl IssueCounts {
    /// No problem at all.
    pub fn is_clean(&self) -> bool {
        *self == IssueCounts::default()
    }

    /// Total problems.
    pub fn total(&self) -> usize {
        self.missing + self.extra + self.misshaped + self.ambiguous + self.non_finite
    }

    fn add(&mut self, k: IssueKind) {
        match k {
            IssueKind::Missing => self.missing += 1,
            IssueKind::Extra => self.extra += 1,
            IssueKind::Misshaped => self.misshaped += 1,
            IssueKind::AmbiguousLayout => self.ambiguous += 1,
            IssueKind::NonFinite => self.non_finite += 1,
        }
    }

    /// The error summarising these counts.
    pub fn error(&self) -> Error {
        Error::WeightMismatch {
            missing: self.missing,
            extra: self.extra,
            misshaped: self.misshaped,
            ambiguous: self.ambiguous,
            non_finite: self.non_finite,
        }
    }
}

/// The conv layout a found shape implies, or the issue it raises.
pub(super) fn conv_layout_of(
    found: Dims,
    k: usize,
    cin: usize,
    cout: usize,
    forced: Option<ConvLayout>,
) -> core::result::Result<ConvLayout, IssueKind> {
    let v2 = found == Dims::new(&[cout, k, k, k, cin]);
    let v1 = found == Dims::new(&[k, k, k, cin, cout]);
    match (forced, v2, v1) {
        (Some(ConvLayout::Spconv2), true, _) => Ok(ConvLayout::Spconv2),
        (Some(ConvLayout::Spconv1), _, true) => Ok(ConvLayout::Spconv1),
        (Some(_), _, _) => Err(IssueKind::Misshaped),
        (None, true, false) => Ok(ConvLayout::Spconv2),
        (None, false, true) => Ok(ConvLayout::Spconv1),
        (None, true, true) => Err(IssueKind::AmbiguousLayout),
        (None, false, false) => Err(IssueKind::Misshaped),
    }
}

/// Checks expected tensors' presence and shape.
struct CheckSink<'a> {
    src: &'a dyn WeightSource,
    opts: LoadOptions<'a>,
    scan: Option<&'a mut [f32]>,
    counts: IssueCounts,
    visit: &'a mut dyn FnMut(&WeightIssue<'_>),
    layout: Layout,
}

impl CheckSink<'_> {
    fn issue(&mut self, kind: IssueKind, name: &str, expected: Option<Dims>, found: Option<Dims>) {
        self.counts.add(kind);
        (self.visit)(&WeightIssue { kind, name, expected, found });
    }

    fn want(&mut self, module: &str, leaf: &str, shape: &[usize]) -> Result<()> {
        let n = full_name(self.opts.prefix, module, leaf)?;
        let want = Dims::new(shape);
        match self.src.dims(&n) {
            None => self.issue(IssueKind::Missing, &n, Some(want), None),
            Some(d) if d != want => self.issue(IssueKind::Misshaped, &n, Some(want), Some(d)),
            Some(d) => self.scan_values(&n, d)?,
        }
        Ok(())
    }

    fn scan_values(&mut self, n: &str, d: Dims) -> Result<()> {
        let len = d.numel();
        let Some(buf) = self.scan.as_deref_mut() else { return Ok(()) };
        if buf.len() < len {
            return Err(Error::CapacityExceeded { what: "weight scan buffer", capacity: buf.len() });
        }
        self.src.read(n, &mut buf[..len])?;
        if check_finite("weights", &buf[..len]).is_err() {
            self.issue(IssueKind::NonFinite, n, Some(d), Some(d));
        }
        Ok(())
    }
}

impl Sink for CheckSink<'_> {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        self.want(module, "weight", &[out, inp])?;
        if bias {
            self.want(module, "bias", &[out])?;
        }
        Ok(self.layout.linear(module, out, inp, bias))
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        let n = full_name(self.opts.prefix, module, "weight")?;
        // The expected shape in the layout asked for (spconv 2 unless forced).
        let want = match self.opts.conv_layout {
            Some(ConvLayout::Spconv1) => Dims::new(&[k, k, k, cin, cout]),
            _ => Dims::new(&[cout, k, k, k, cin]),
        };
        match self.src.dims(&n) {
            None => self.issue(IssueKind::Missing, &n, Some(want), None),
            Some(d) => match conv_layout_of(d, k, cin, cout, self.opts.conv_layout) {
                Ok(_) => self.scan_values(&n, d)?,
                Err(kind) => self.issue(kind, &n, Some(want), Some(d)),
            },
        }
        if bias {
            self.want(module, "bias", &[cout])?;
        }
        Ok(self.layout.conv(module, k, cin, cout, bias))
    }
    fn layer_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        self.want(module, "weight", &[c])?;
        self.want(module, "bias", &[c])?;
        Ok(self.layout.norm(c))
    }
    fn batch_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        let leaves: &[&str] = if has_folded(self.src, self.opts.prefix, module)? {
            &FOLDED_BN
        } else {
            &["weight", "bias", "running_mean", "running_var"]
        };
        for leaf in leaves {
            self.want(module, leaf, &[c])?;
        }
        Ok(self.layout.norm(c))
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        self.want(module, "weight", &[3 * c, c])?;
        if bias {
            self.want(module, "bias", &[3 * c])?;
        }
        Ok(self.layout.qkv(module, c, heads, bias))
    }
}

/// Answers "is `name` (without prefix) a tensor the configuration uses?".
struct NameSink<'a> {
    name: &'a str,
    found: bool,
    layout: Layout,
}

impl NameSink<'_> {
    fn test(&mut self, module: &str, leaves: &[&str]) {
        if let Some(rest) = self.name.strip_prefix(module).and_then(|r| r.strip_prefix('.')) {
            if leaves.contains(&rest) {
                self.found = true;
            }
        }
    }
}

impl Sink for NameSink<'_> {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        self.test(module, if bias { &["weight", "bias"] } else { &["weight"] });
        Ok(self.layout.linear(module, out, inp, bias))
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        self.test(module, if bias { &["weight", "bias"] } else { &["weight"] });
        Ok(self.layout.conv(module, k, cin, cout, bias))
    }
    fn layer_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        self.test(module, &["weight", "bias"]);
        Ok(self.layout.norm(c))
    }
    fn batch_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        self.test(module, &["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]);
        self.test(module, &FOLDED_BN);
        Ok(self.layout.norm(c))
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        self.test(module, if bias { &["weight", "bias"] } else { &["weight"] });
        Ok(self.layout.qkv(module, c, heads, bias))
    }
}

/// Checks every tensor of `cfg` in `src` before anything is loaded and calls
/// `visit` for each problem (all of them, in state_dict order, unexpected
/// names last). With `scan`, also reads every well-shaped tensor into it
/// (it must hold the largest tensor) and reports non-finite values.
pub fn check_weights(
    cfg: &Ptv3Config,
    src: &dyn WeightSource,
    opts: LoadOptions<'_>,
    scan: Option<&mut [f32]>,
    visit: &mut dyn FnMut(&WeightIssue<'_>),
) -> Result<IssueCounts> {
    if opts.prefix.len() > MAX_PREFIX {
        return Err(Error::CapacityExceeded { what: "weight name prefix", capacity: MAX_PREFIX });
    }
    let mut sink = CheckSink { src, opts, scan, counts: IssueCounts::default(), visit, layout: Layout::default() };
    layout::visit(cfg, &mut sink)?;
    let mut counts = sink.counts;
    let visit = sink.visit;
    let mut failure = None;
    src.visit_names(&mut |n: &str| {
        let Some(rest) = n.strip_prefix(opts.prefix) else { return };
        let mut ns = NameSink { name: rest, found: false, layout: Layout::default() };
        if let Err(e) = layout::visit(cfg, &mut ns) {
            failure = Some(e);
        }
        if !ns.found {
            counts.add(IssueKind::Extra);
            visit(&WeightIssue { kind: IssueKind::Extra, name: n, expected: None, found: src.dims(n) });
        }
    });
    match failure {
        Some(e) => Err(e),
        None => Ok(counts),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv_layouts() {
        let l = |d: &[usize], f| conv_layout_of(Dims::new(d), 3, 16, 32, f);
        assert_eq!(l(&[32, 3, 3, 3, 16], None), Ok(ConvLayout::Spconv2));
        assert_eq!(l(&[3, 3, 3, 16, 32], None), Ok(ConvLayout::Spconv1));
        assert_eq!(l(&[3, 3, 3, 16, 32], Some(ConvLayout::Spconv2)), Err(IssueKind::Misshaped));
        assert_eq!(l(&[32, 3, 3, 3, 15], None), Err(IssueKind::Misshaped));
        // cin = cout = k = 3: both layouts give [3, 3, 3, 3, 3].
        let amb = conv_layout_of(Dims::new(&[3; 5]), 3, 3, 3, None);
        assert_eq!(amb, Err(IssueKind::AmbiguousLayout));
        assert_eq!(conv_layout_of(Dims::new(&[3; 5]), 3, 3, 3, Some(ConvLayout::Spconv1)), Ok(ConvLayout::Spconv1));
        assert_eq!(format!("{}", Dims::new(&[3, 5])), "[3, 5]");
    }
}
