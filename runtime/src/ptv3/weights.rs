//! Checkpoint access: the [`WeightSource`] trait (implemented by the tools
//! and quant crates over safetensors files or blobs in memory), the full
//! up-front check ([`check_weights`], [`WeightReport`]) and the loader sink.
//!
//! Names are Pointcept state_dict keys behind a caller prefix (`backbone.`,
//! `module.backbone.`, or empty). Every expected tensor is checked before
//! anything is read: missing, mis-shaped and (under the prefix) unexpected
//! tensors are all reported, with names and shapes. `num_batches_tracked`
//! of a BatchNorm is accepted and ignored. Conv weights may be stored in
//! spconv 2 (`[out, k, k, k, in]`) or spconv 1 (`[k, k, k, in, out]`)
//! layout; a shape that fits both needs [`LoadOptions::conv_layout`].

use super::config::Ptv3Config;
use super::layout::{self, ConvW, Layout, LinW, LowSpan, NormW, QkvW, Sink, Span, MAX_NAME};
use crate::error::{check_finite, Error, Result};
use crate::sparse::subm_conv::{self, ConvLayout};
use core::fmt::{self, Write};
use heapless::{String, Vec};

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

fn full_name(prefix: &str, module: &str, leaf: &str) -> Result<String<MAX_FULL_NAME>> {
    let mut s = String::new();
    write!(s, "{prefix}{module}.{leaf}")
        .map_err(|_| Error::CapacityExceeded { what: "tensor name", capacity: MAX_FULL_NAME })?;
    Ok(s)
}

/// The conv layout a found shape implies, or the issue it raises.
fn conv_layout_of(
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

/// The leaves of a BatchNorm already folded to `y = scale x + shift` (what
/// `semradiff export` writes; docs/blob-format.md), accepted instead of
/// PyTorch's `weight, bias, running_mean, running_var`.
pub const FOLDED_BN: [&str; 2] = ["folded_scale", "folded_shift"];

/// Whether `module` of `src` is stored in the folded form.
fn has_folded(src: &dyn WeightSource, prefix: &str, module: &str) -> Result<bool> {
    Ok(src.dims(&full_name(prefix, module, FOLDED_BN[0])?).is_some())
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

/// How many issues a [`WeightReport`] keeps with their names.
pub const REPORT_CAPACITY: usize = 32;

/// One kept issue.
#[derive(Clone, Debug)]
pub struct ReportEntry {
    /// What is wrong.
    pub kind: IssueKind,
    /// Full tensor name (truncated to [`MAX_FULL_NAME`] bytes).
    pub name: String<MAX_FULL_NAME>,
    /// Needed shape.
    pub expected: Option<Dims>,
    /// Found shape.
    pub found: Option<Dims>,
}

/// A fixed-capacity list of checkpoint problems (the first
/// [`REPORT_CAPACITY`] with names and shapes, all of them counted); its
/// `Display` prints one line per problem. For unbounded listings use
/// [`check_weights`] with a visitor.
#[derive(Clone, Debug, Default)]
pub struct WeightReport {
    /// Counts of all problems.
    pub counts: IssueCounts,
    /// The first problems.
    pub entries: Vec<ReportEntry, REPORT_CAPACITY>,
}

impl WeightReport {
    /// Checks names and shapes (no values).
    pub fn check(cfg: &Ptv3Config, src: &dyn WeightSource, opts: LoadOptions<'_>) -> Result<Self> {
        Self::check_with(cfg, src, opts, None)
    }

    /// Checks names, shapes and, with `scan`, values (see [`check_weights`]).
    pub fn check_with(
        cfg: &Ptv3Config,
        src: &dyn WeightSource,
        opts: LoadOptions<'_>,
        scan: Option<&mut [f32]>,
    ) -> Result<Self> {
        let mut entries: Vec<ReportEntry, REPORT_CAPACITY> = Vec::new();
        let counts = check_weights(cfg, src, opts, scan, &mut |i: &WeightIssue<'_>| {
            let mut name = String::new();
            for ch in i.name.chars() {
                if name.push(ch).is_err() {
                    break;
                }
            }
            let _ = entries.push(ReportEntry { kind: i.kind, name, expected: i.expected, found: i.found });
        })?;
        Ok(WeightReport { counts, entries })
    }

    /// No problem.
    pub fn is_clean(&self) -> bool {
        self.counts.is_clean()
    }

    /// Problems counted but not listed.
    pub fn unlisted(&self) -> usize {
        self.counts.total() - self.entries.len()
    }
}

impl fmt::Display for WeightReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.counts;
        writeln!(
            f,
            "{} weight problem(s): {} missing, {} unexpected, {} mis-shaped, {} ambiguous conv layout, {} non-finite",
            c.total(),
            c.missing,
            c.extra,
            c.misshaped,
            c.ambiguous,
            c.non_finite
        )?;
        for e in &self.entries {
            let what = match e.kind {
                IssueKind::Missing => "missing",
                IssueKind::Extra => "unexpected",
                IssueKind::Misshaped => "mis-shaped",
                IssueKind::AmbiguousLayout => "ambiguous layout (set the conv layout)",
                IssueKind::NonFinite => "non-finite values",
            };
            write!(f, "  {what}: {}", e.name)?;
            if let Some(d) = e.found {
                write!(f, " {d}")?;
            }
            if let Some(d) = e.expected {
                write!(f, " (expected {d})")?;
            }
            writeln!(f)?;
        }
        if self.unlisted() > 0 {
            writeln!(f, "  ... and {} more", self.unlisted())?;
        }
        Ok(())
    }
}

/// Reads and packs every tensor into the weight regions (after a clean
/// check). Int8 layers (the layout's `q` spans) take a source's stored int8
/// values as they are ([`WeightSource::read_i8`]) or quantize its f32 values
/// per output channel (`kernels::quantize_weights`' rule: the same bytes for
/// every layer shape and conv layout). F16 layers (`h` spans) round the
/// source's values to nearest even (exact for an f16 source).
pub(crate) struct LoadSink<'a> {
    pub src: &'a dyn WeightSource,
    pub opts: LoadOptions<'a>,
    pub weights: &'a mut [f32],
    pub weights_i8: &'a mut [i8],
    pub staging: &'a mut [f32],
    pub layout: Layout,
}

/// The first `len` floats of `staging`, or the capacity error.
fn stage_part(staging: &mut [f32], len: usize) -> Result<&mut [f32]> {
    let capacity = staging.len();
    staging.get_mut(..len).ok_or(Error::CapacityExceeded { what: "weight staging", capacity })
}

/// `x` viewed as bytes.
fn as_bytes(x: &mut [f32]) -> Result<&mut [i8]> {
    bytemuck::try_cast_slice_mut(x).map_err(|_| Error::WeightRead { reason: "staging cast" })
}

/// The f16 span `x` of the byte region as halves to pack `values` into,
/// after checking that every value fits the f16 range (an f32 source loaded
/// in `Precision::F16`; larger magnitudes would round to infinity). Spans
/// start 64-byte aligned with even lengths: the cast only fails on a
/// corrupted layout.
fn f16_target<'x>(values: &[f32], x: &'x mut [i8]) -> Result<&'x mut [half::f16]> {
    let max = half::f16::MAX.to_f32();
    if let Some(index) = values.iter().position(|v| v.abs() > max) {
        let kind = crate::error::BadValue::Infinite;
        return Err(Error::BadValue { what: "weights (beyond the f16 range)", index, kind });
    }
    bytemuck::try_cast_slice_mut(x).map_err(|_| Error::WeightRead { reason: "f16 span cast" })
}

/// Checks stored int8 scales (finite, not negative).
fn check_scales(s: &[f32]) -> Result<()> {
    check_finite("weight scales", s)?;
    match s.iter().position(|&v| v < 0.0) {
        Some(i) => Err(Error::BadValue { what: "weight scales", index: i, kind: crate::error::BadValue::Negative }),
        None => Ok(()),
    }
}

impl LoadSink<'_> {
    /// An int8 linear layer's weight into `q` (packed) and `l.w` (scales).
    fn linear_i8(&mut self, module: &str, l: &LinW, q: Span) -> Result<()> {
        let (out, inp) = (l.out, l.inp);
        let len = out * inp;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let vals = stage_part(self.staging, len)?;
        let scales = l.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        let bytes = &mut as_bytes(vals)?[..len];
        if self.src.read_i8(&n, bytes, scales)? {
            check_scales(scales)?;
            return crate::kernels::pack_weights_i8(bytes, out, inp, inp, dst);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        crate::kernels::quantize_weights(vals, out, inp, inp, dst, scales)
    }

    /// An int8 qkv weight (staging: `layout::staging_qkv_i8`).
    fn qkv_i8(&mut self, module: &str, c: usize, heads: usize, w: &QkvW, q: Span) -> Result<()> {
        let d = c / heads;
        let len = 3 * c * c;
        let tq = 3 * d * c;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let all = stage_part(self.staging, layout::staging_qkv_i8(c, heads))?;
        let (vals, rest) = all.split_at_mut(len);
        let (tmp, sc) = rest.split_at_mut(tq.div_ceil(4));
        let tmp = &mut as_bytes(tmp)?[..tq];
        let sc = &mut sc[..3 * c];
        let scales = w.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        if self.src.read_i8(&n, &mut as_bytes(vals)?[..len], sc)? {
            check_scales(sc)?;
            return crate::nn::attention::pack_qkv_i8(&as_bytes(vals)?[..len], sc, c, heads, dst, scales, tmp);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        // Head h's rows (q_h, k_h, v_h) quantized into one block, then packed.
        let per = crate::kernels::packed_i8_len(3 * d, c);
        for (h, dst) in dst.chunks_exact_mut(per).take(heads).enumerate() {
            for t in 0..3 {
                let r0 = t * c + h * d;
                let s0 = h * 3 * d + t * d;
                let block = &mut tmp[t * d * c..(t + 1) * d * c];
                crate::kernels::quantize_rows(d, &vals[r0 * c..], c, c, block, c, &mut scales[s0..s0 + d])?;
            }
            crate::kernels::pack_weights_i8(tmp, 3 * d, c, c, dst)?;
        }
        Ok(())
    }

    /// An int8 conv weight (staging: `layout::staging_conv_i8`).
    fn conv_i8(&mut self, module: &str, c: &ConvW, q: Span, lay: ConvLayout) -> Result<()> {
        let (k, cin, cout) = (c.k, c.cin, c.cout);
        let k3 = k * k * k;
        let (len, width) = (k3 * cin * cout, k3 * cin);
        let seg = cin;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let all = stage_part(self.staging, layout::staging_conv_i8(k, cin, cout))?;
        let (vals, rest) = all.split_at_mut(len);
        let (row, rest) = rest.split_at_mut(seg + 1);
        let (qrow, rest) = rest.split_at_mut((seg + 1).div_ceil(4));
        let (block, maxes) = rest.split_at_mut((cout * seg).div_ceil(4));
        let (qrow, block, maxes) =
            (&mut as_bytes(qrow)?[..seg + 1], &mut as_bytes(block)?[..cout * seg], &mut maxes[..cout]);
        let scales = c.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        // Stored int8 is in the spconv 2 layout of its shape (the blob's).
        if lay == ConvLayout::Spconv2 && self.src.read_i8(&n, &mut as_bytes(vals)?[..len], scales)? {
            check_scales(scales)?;
            return subm_conv::pack_i8(&as_bytes(vals)?[..len], k, cin, cout, dst);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        // Element (co, col) of the `[cout x k^3 cin]` matrix, col = o cin + ci.
        let at = |co: usize, col: usize| match lay {
            ConvLayout::Spconv2 => vals[co * width + col],
            ConvLayout::Spconv1 => vals[col * cout + co],
        };
        // Channel maxima (integer maximum of |x|'s bits, as the kernels take it).
        for (co, m) in maxes.iter_mut().enumerate() {
            let bits = (0..width).fold(0u32, |b, col| b.max(at(co, col).to_bits() & 0x7fff_ffff));
            *m = f32::from_bits(bits);
        }
        // Each offset's values of a channel are quantized with the channel
        // maximum appended, which gives the whole channel's scale and exactly
        // the bytes `quantize_weights` gives for the full row.
        let per = crate::kernels::packed_i8_len(cout, cin);
        for (sg, dst) in dst.chunks_exact_mut(per).take(k3).enumerate() {
            for co in 0..cout {
                for (i, r) in row[..seg].iter_mut().enumerate() {
                    *r = at(co, sg * seg + i);
                }
                row[seg] = maxes[co];
                crate::kernels::quantize_rows(1, row, seg + 1, seg + 1, qrow, seg + 1, &mut scales[co..co + 1])?;
                block[co * seg..(co + 1) * seg].copy_from_slice(&qrow[..seg]);
            }
            crate::kernels::pack_weights_i8(block, cout, seg, seg, dst)?;
        }
        Ok(())
    }

    fn read(&mut self, module: &str, leaf: &str, len: usize, to_staging_at: Option<usize>) -> Result<()> {
        let n = full_name(self.opts.prefix, module, leaf)?;
        let capacity = self.staging.len();
        let at = to_staging_at.unwrap_or(0);
        let dst =
            self.staging.get_mut(at..at + len).ok_or(Error::CapacityExceeded { what: "weight staging", capacity })?;
        self.src.read(&n, dst)?;
        check_finite("weights", dst)
    }

    fn read_into(&mut self, module: &str, leaf: &str, span: layout::Span) -> Result<()> {
        let n = full_name(self.opts.prefix, module, leaf)?;
        let dst = span.of_mut(self.weights);
        self.src.read(&n, dst)?;
        check_finite("weights", dst)
    }
}

impl Sink for LoadSink<'_> {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        let l = self.layout.linear(module, out, inp, bias);
        if let Some(LowSpan::I8(q)) = l.q {
            self.linear_i8(module, &l, q)?;
        } else {
            self.read(module, "weight", out * inp, Some(0))?;
            let src = &self.staging[..out * inp];
            match l.q {
                Some(LowSpan::F16(h)) => {
                    crate::kernels::pack_nk(src, out, inp, inp, f16_target(src, h.of_mut(self.weights_i8))?)
                }
                _ => crate::kernels::pack_nk(src, out, inp, inp, l.w.of_mut(self.weights)),
            }
        }
        if let Some(b) = l.b {
            self.read_into(module, "bias", b)?;
        }
        Ok(l)
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        let c = self.layout.conv(module, k, cin, cout, bias);
        let n = full_name(self.opts.prefix, module, "weight")?;
        let found = self.src.dims(&n).ok_or(Error::WeightRead { reason: "tensor vanished after the check" })?;
        let lay = conv_layout_of(found, k, cin, cout, self.opts.conv_layout)
            .map_err(|_| Error::WeightRead { reason: "conv layout changed after the check" })?;
        if let Some(LowSpan::I8(q)) = c.q {
            self.conv_i8(module, &c, q, lay)?;
        } else {
            let len = k * k * k * cin * cout;
            self.read(module, "weight", len, Some(0))?;
            let src = &self.staging[..len];
            match c.q {
                Some(LowSpan::F16(h)) => {
                    subm_conv::pack(src, lay, k, cin, cout, f16_target(src, h.of_mut(self.weights_i8))?)
                }
                _ => subm_conv::pack(src, lay, k, cin, cout, c.w.of_mut(self.weights)),
            }
        }
        if let Some(b) = c.b {
            self.read_into(module, "bias", b)?;
        }
        Ok(c)
    }
    fn layer_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        let w = self.layout.norm(c);
        self.read_into(module, "weight", w.a)?;
        self.read_into(module, "bias", w.b)?;
        Ok(w)
    }
    fn batch_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        let w = self.layout.norm(c);
        if has_folded(self.src, self.opts.prefix, module)? {
            self.read_into(module, FOLDED_BN[0], w.a)?;
            self.read_into(module, FOLDED_BN[1], w.b)?;
            return Ok(w);
        }
        self.read_into(module, "weight", w.a)?;
        self.read_into(module, "bias", w.b)?;
        self.read(module, "running_mean", c, Some(0))?;
        self.read(module, "running_var", c, Some(c))?;
        let (a0, b0) = (w.a.off as usize, w.b.off as usize);
        let (head, tail) = self.weights.split_at_mut(b0.max(a0));
        let (sa, sb) =
            if a0 < b0 { (&mut head[a0..a0 + c], &mut tail[..c]) } else { (&mut tail[..c], &mut head[b0..b0 + c]) };
        crate::nn::norm::fold_batch_norm(sa, sb, &self.staging[..c], &self.staging[c..2 * c])?;
        Ok(w)
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        let q = self.layout.qkv(module, c, heads, bias);
        if let Some(LowSpan::I8(qs)) = q.q {
            self.qkv_i8(module, c, heads, &q, qs)?;
        } else {
            self.read(module, "weight", 3 * c * c, Some(0))?;
            let src = &self.staging[..3 * c * c];
            match q.q {
                Some(LowSpan::F16(h)) => {
                    let dst = f16_target(src, h.of_mut(self.weights_i8))?;
                    crate::nn::attention::pack_qkv(src, None, c, heads, dst, None)
                }
                _ => crate::nn::attention::pack_qkv(src, None, c, heads, q.w.of_mut(self.weights), None),
            }
        }
        if let Some(b) = q.b {
            self.read(module, "bias", 3 * c, Some(0))?;
            let d = c / heads;
            let dst = b.of_mut(self.weights);
            for h in 0..heads {
                for t in 0..3 {
                    for j in 0..d {
                        dst[h * 3 * d + t * d + j] = self.staging[t * c + h * d + j];
                    }
                }
            }
        }
        Ok(q)
    }
}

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
