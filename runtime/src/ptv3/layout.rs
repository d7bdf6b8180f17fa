//! The network's structure, written down once: [`walk_into`] visits every module
//! of a configuration in state_dict order (embedding, encoder stages, decoder
//! stages from the deepest) and asks a [`Sink`] for each one. The planner,
//! the checkpoint checker and the loader are three sinks over the same walk,
//! so they cannot disagree about names, shapes or the packed layout.
//!
//! Weights live in two regions: packed f32 (spans in floats) and, with
//! [`Precision::Int8`] or [`Precision::F16`], a byte region of packed
//! low-precision matrices (spans in bytes, 64-byte aligned). An int8 layer's
//! `q` span ([`LowSpan::I8`]) is its packed int8 matrix and its `w` span
//! (f32 region) its per-output-channel scales; an f16 layer's `q` span
//! ([`LowSpan::F16`]) holds its packed halves (2 bytes each) and its `w`
//! span is empty. Which modules are int8
//! is decided here, by name ([`keeps_f32`]), for all sinks at once; in f16
//! every matrix is f16.

use super::config::{Precision, Ptv3Config, MAX_BLOCKS, MAX_HEADS, MAX_STAGES};
use crate::error::{Error, Result};
use core::fmt::Write;
use heapless::{String, Vec};

/// Longest module path (without prefix) the walk builds.
pub const MAX_NAME: usize = 96;

/// A range of a packed weight region (64-byte aligned start): in floats of
/// the f32 region, or in bytes of the int8 region (`q` spans).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Span {
    /// First element.
    pub off: u32,
    /// Elements.
    pub len: u32,
}

impl Span {
    /// The elements of this span in `w`.
    pub fn of<'w, T>(&self, w: &'w [T]) -> &'w [T] {
        &w[self.off as usize..(self.off + self.len) as usize]
    }

    /// The elements of this span in `w`, mutable.
    pub fn of_mut<'w, T>(&self, w: &'w mut [T]) -> &'w mut [T] {
        &mut w[self.off as usize..(self.off + self.len) as usize]
    }
}

/// A packed matrix in the byte region: int8 codes or f16 halves (one enum,
/// so a layer descriptor is no larger than with int8 alone: the load-time
/// stack holds many of them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LowSpan {
    /// Packed int8 codes (bytes).
    I8(Span),
    /// Packed f16 halves (bytes, two per element).
    F16(Span),
}

/// Modules that stay f32 in [`Precision::Int8`]; the one rule, also the
/// int8 exporter's (tools `model_io::export`, on a tensor's module path, so
/// an int8 blob and an f32 model run in int8 quantize the same layers): the
/// stem conv (it sees the raw inputs and Stage II's noisy `x`), the output
/// heads (`*_head`, they produce the logits) and the sigma-embedding MLP
/// (`sigma_embed.mlp.{0,2}`: it conditions every Stage II block on the noise
/// level, runs on one row per forward, so int8 saves no time, and holds
/// `E T + T T` values, a few KiB).
pub fn keeps_f32(module: &str) -> bool {
    module.contains("embedding.stem.conv") || module.ends_with("_head") || module.contains("sigma_embed.")
}

/// A linear layer `[out, in]` (+ bias).
#[derive(Clone, Copy, Debug, Default)]
pub struct LinW {
    /// Packed f32 weight, or the `out` scales of an int8 weight (empty for f16).
    pub w: Span,
    /// Packed int8 or f16 weight (bytes of the byte region), if not f32.
    pub q: Option<LowSpan>,
    /// Bias.
    pub b: Option<Span>,
    /// Output features.
    pub out: usize,
    /// Input features.
    pub inp: usize,
}

/// A submanifold convolution.
#[derive(Clone, Copy, Debug, Default)]
pub struct ConvW {
    /// Packed f32 weight (`sparse::subm_conv::pack`), or the `cout` scales
    /// of an int8 weight (empty for f16).
    pub w: Span,
    /// Packed int8 weight (`sparse::subm_conv::pack_i8`) or f16 weight
    /// (`sparse::subm_conv::pack`, bytes), if not f32.
    pub q: Option<LowSpan>,
    /// Bias.
    pub b: Option<Span>,
    /// Kernel size.
    pub k: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

/// A LayerNorm (weight, bias) or folded BatchNorm (scale, shift).
#[derive(Clone, Copy, Debug, Default)]
pub struct NormW {
    /// Weight or scale.
    pub a: Span,
    /// Bias or shift.
    pub b: Span,
}

/// Per-head packed qkv projection.
#[derive(Clone, Copy, Debug, Default)]
pub struct QkvW {
    /// `nn::attention::pack_qkv` weights, or the `3 C` reordered scales of
    /// an int8 weight (empty for f16).
    pub w: Span,
    /// `nn::attention::pack_qkv_i8` weights or `nn::attention::pack_qkv`
    /// halves (bytes), if not f32.
    pub q: Option<LowSpan>,
    /// Reordered bias.
    pub b: Option<Span>,
}

/// One transformer block.
#[derive(Clone, Copy, Debug, Default)]
pub struct BlockW {
    /// `cpe.0` (k = 3, bias).
    pub cpe_conv: ConvW,
    /// `cpe.1`.
    pub cpe_lin: LinW,
    /// `cpe.2` (LayerNorm).
    pub cpe_ln: NormW,
    /// `norm1.0`.
    pub norm1: NormW,
    /// `attn.qkv`.
    pub qkv: QkvW,
    /// `attn.proj`.
    pub proj: LinW,
    /// `norm2.0`.
    pub norm2: NormW,
    /// `mlp.0.fc1`.
    pub fc1: LinW,
    /// `mlp.0.fc2`.
    pub fc2: LinW,
    /// `emb_proj` Linear(T -> C) (stage II only).
    pub emb_proj: Option<LinW>,
    /// Channels.
    pub channels: usize,
    /// Heads.
    pub heads: usize,
    /// Patch size.
    pub patch: usize,
    /// Index into `order`.
    pub order: usize,
    /// Attention multiplier.
    pub scale: f32,
}

/// Pooling `down`.
#[derive(Clone, Copy, Debug, Default)]
pub struct DownW {
    /// `down.proj`.
    pub proj: LinW,
    /// `down.norm.0` (folded).
    pub bn: NormW,
}

/// Unpooling `up`.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpW {
    /// `up.proj.0`.
    pub proj: LinW,
    /// `up.proj.1`.
    pub bn: NormW,
    /// `up.proj_skip.0`.
    pub skip: LinW,
    /// `up.proj_skip.1`.
    pub skip_bn: NormW,
}

/// The whole network's descriptors.
#[derive(Clone, Debug, Default)]
pub struct ModelW {
    /// `embedding.stem.conv` (k = 5, no bias).
    pub stem: ConvW,
    /// `embedding.stem.norm`.
    pub stem_bn: NormW,
    /// Pooling of encoder stage `s` (`None` for stage 0).
    pub down: Vec<Option<DownW>, MAX_STAGES>,
    /// Unpooling of decoder stage `s` (index = level).
    pub up: Vec<UpW, MAX_STAGES>,
    /// Block range of encoder stage `s` in `blocks`.
    pub enc_blocks: Vec<(usize, usize), MAX_STAGES>,
    /// Block range of decoder stage `s` in `blocks`.
    pub dec_blocks: Vec<(usize, usize), MAX_STAGES>,
    /// Every block.
    pub blocks: Vec<BlockW, MAX_BLOCKS>,
    /// The stage module's heads, in `Ptv3Config::heads` order.
    pub heads: Vec<ConvW, MAX_HEADS>,
    /// `sigma_embed.mlp.0` and `sigma_embed.mlp.2` (stage II only).
    pub sigma_mlp: Option<(LinW, LinW)>,
}

/// What the walk asks for at each module (`module` = path without prefix,
/// e.g. `enc.enc0.block1.attn.qkv`).
pub trait Sink {
    /// A `Linear(inp -> out)`.
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW>;
    /// A `SubMConv3d(cin -> cout, k)`.
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW>;
    /// A `LayerNorm(c)`.
    fn layer_norm(&mut self, module: &str, c: usize) -> Result<NormW>;
    /// A `BatchNorm1d(c)` (eval).
    fn batch_norm(&mut self, module: &str, c: usize) -> Result<NormW>;
    /// The attention's `qkv` Linear(c -> 3c) split into heads.
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW>;
}

/// Builds `fmt` into a fixed-capacity string (error if it does not fit).
pub fn name(args: core::fmt::Arguments<'_>) -> Result<String<MAX_NAME>> {
    let mut s = String::new();
    s.write_fmt(args).map_err(|_| Error::CapacityExceeded { what: "module name", capacity: MAX_NAME })?;
    Ok(s)
}

fn block(
    sink: &mut dyn Sink,
    cfg: &Ptv3Config,
    base: &str,
    c: usize,
    heads: usize,
    patch: usize,
    i: usize,
) -> Result<BlockW> {
    let m = |leaf: &str| name(format_args!("{base}block{i}.{leaf}"));
    let hidden = cfg.hidden(c);
    Ok(BlockW {
        cpe_conv: sink.conv(&m("cpe.0")?, 3, c, c, true)?,
        cpe_lin: sink.linear(&m("cpe.1")?, c, c, true)?,
        cpe_ln: sink.layer_norm(&m("cpe.2")?, c)?,
        norm1: sink.layer_norm(&m("norm1.0")?, c)?,
        qkv: sink.qkv(&m("attn.qkv")?, c, heads, cfg.qkv_bias)?,
        proj: sink.linear(&m("attn.proj")?, c, c, true)?,
        norm2: sink.layer_norm(&m("norm2.0")?, c)?,
        fc1: sink.linear(&m("mlp.0.fc1")?, hidden, c, true)?,
        fc2: sink.linear(&m("mlp.0.fc2")?, c, hidden, true)?,
        emb_proj: if cfg.emb_channels > 0 {
            Some(sink.linear(&m("emb_proj")?, c, cfg.emb_channels, true)?)
        } else {
            None
        },
        channels: c,
        heads,
        patch,
        order: i % cfg.order.len().max(1),
        scale: cfg.scale(c, heads),
    })
}

fn push<T, const N: usize>(v: &mut Vec<T, N>, x: T, what: &'static str) -> Result<()> {
    v.push(x).map_err(|_| Error::CapacityExceeded { what, capacity: N })
}

/// [`walk_into`] without building the layer table (planner, checker, counters).
pub fn visit(cfg: &Ptv3Config, sink: &mut dyn Sink) -> Result<()> {
    walk_into(cfg, sink, None)
}

/// Visits every module of `cfg` (validated first) in state_dict order. A
/// stage module ([`Ptv3Config::is_stage_module`]) has its backbone under
/// `backbone.`, then its heads, then `sigma_embed.mlp.{0,2}`. With `out`,
/// writes the layer table there (every field set; it is tens of KB, so the
/// loader fills one placed in the arena instead of returning it by value).
pub fn walk_into(cfg: &Ptv3Config, sink: &mut dyn Sink, mut out: Option<&mut ModelW>) -> Result<()> {
    cfg.validate()?;
    let s_count = cfg.stages();
    let bb = if cfg.is_stage_module() { "backbone." } else { "" };
    let stem =
        sink.conv(&name(format_args!("{bb}embedding.stem.conv"))?, 5, cfg.in_channels, cfg.enc_channels[0], false)?;
    let stem_bn = sink.batch_norm(&name(format_args!("{bb}embedding.stem.norm"))?, cfg.enc_channels[0])?;
    if let Some(m) = out.as_deref_mut() {
        m.stem = stem;
        m.stem_bn = stem_bn;
        m.down.clear();
        m.up.clear();
        m.enc_blocks.clear();
        m.dec_blocks.clear();
        m.blocks.clear();
        m.heads.clear();
        m.sigma_mlp = None;
    }
    for s in 0..s_count {
        let c = cfg.enc_channels[s];
        let down = if s > 0 {
            let base = name(format_args!("{bb}enc.enc{s}.down."))?;
            let proj = sink.linear(&name(format_args!("{base}proj"))?, c, cfg.enc_channels[s - 1], true)?;
            let bn = sink.batch_norm(&name(format_args!("{base}norm.0"))?, c)?;
            Some(DownW { proj, bn })
        } else {
            None
        };
        let base = name(format_args!("{bb}enc.enc{s}."))?;
        let start = out.as_deref().map_or(0, |m| m.blocks.len());
        if let Some(m) = out.as_deref_mut() {
            push(&mut m.down, down, "stages")?;
        }
        for i in 0..cfg.enc_depths[s] {
            let b = block(sink, cfg, &base, c, cfg.enc_num_head[s], cfg.enc_patch_size[s], i)?;
            if let Some(m) = out.as_deref_mut() {
                push(&mut m.blocks, b, "blocks")?;
            }
        }
        if let Some(m) = out.as_deref_mut() {
            let end = m.blocks.len();
            push(&mut m.enc_blocks, (start, end), "stages")?;
        }
    }
    if let Some(m) = out.as_deref_mut() {
        for _ in 0..s_count.saturating_sub(1) {
            push(&mut m.up, UpW::default(), "stages")?;
            push(&mut m.dec_blocks, (0, 0), "stages")?;
        }
    }
    for s in (0..s_count.saturating_sub(1)).rev() {
        let c = cfg.dec_channels[s];
        let base = name(format_args!("{bb}dec.dec{s}.up."))?;
        let up = UpW {
            proj: sink.linear(&name(format_args!("{base}proj.0"))?, c, cfg.dec_in_channels(s), true)?,
            bn: sink.batch_norm(&name(format_args!("{base}proj.1"))?, c)?,
            skip: sink.linear(&name(format_args!("{base}proj_skip.0"))?, c, cfg.enc_channels[s], true)?,
            skip_bn: sink.batch_norm(&name(format_args!("{base}proj_skip.1"))?, c)?,
        };
        let base = name(format_args!("{bb}dec.dec{s}."))?;
        let start = out.as_deref().map_or(0, |m| m.blocks.len());
        if let Some(m) = out.as_deref_mut() {
            m.up[s] = up;
        }
        for i in 0..cfg.dec_depths[s] {
            let b = block(sink, cfg, &base, c, cfg.dec_num_head[s], cfg.dec_patch_size[s], i)?;
            if let Some(m) = out.as_deref_mut() {
                push(&mut m.blocks, b, "blocks")?;
            }
        }
        if let Some(m) = out.as_deref_mut() {
            m.dec_blocks[s] = (start, m.blocks.len());
        }
    }
    let c0 = cfg.out_channels();
    for h in &cfg.heads {
        let conv = sink.conv(h.kind.module(), 3, c0, h.channels, true)?;
        if let Some(m) = out.as_deref_mut() {
            push(&mut m.heads, conv, "heads")?;
        }
    }
    if cfg.sigma_embed_dim > 0 {
        let (e, t) = (cfg.sigma_embed_dim, cfg.emb_channels);
        let mlp = (sink.linear("sigma_embed.mlp.0", t, e, true)?, sink.linear("sigma_embed.mlp.2", t, t, true)?);
        if let Some(m) = out {
            m.sigma_mlp = Some(mlp);
        }
    }
    Ok(())
}

/// Assigns spans in walk order (each rounded up to 16 floats = 64 bytes in
/// the f32 region, 64 bytes in the int8 region).
#[derive(Clone, Copy, Debug, Default)]
pub struct Layout {
    /// Floats assigned so far.
    pub cursor: usize,
    /// Bytes of the byte region (int8 or f16 matrices) assigned so far.
    pub i8_cursor: usize,
    /// Staging floats the loader needs (largest raw tensor, plus the int8
    /// conversion's room: [`staging_qkv_i8`], [`staging_conv_i8`]).
    pub staging: usize,
    /// Which precision the int8-capable modules get.
    pub precision: Precision,
}

/// Staging floats of an int8 qkv projection loaded by `weights::LoadSink`:
/// the raw `3C x C` values (an int8 source's bytes land at their start),
/// one head's reordered int8 rows (`3 C D` bytes) and `3 C` scales.
pub const fn staging_qkv_i8(c: usize, heads: usize) -> usize {
    let d = match c.checked_div(heads) {
        Some(d) => d,
        None => 0,
    };
    3 * c * c + (3 * d * c).div_ceil(4) + 3 * c
}

/// Staging floats of an int8 conv loaded by `weights::LoadSink`: the raw
/// values, one offset's `cin` values of a channel plus the channel maximum
/// (f32), their quantized bytes, one `cout x cin` int8 block and the `cout`
/// channel maxima.
pub const fn staging_conv_i8(k: usize, cin: usize, cout: usize) -> usize {
    k * k * k * cin * cout + (cin + 1) + (cin + 1).div_ceil(4) + (cout * cin).div_ceil(4) + cout
}

impl Layout {
    /// An empty layout for `precision`.
    pub const fn new(precision: Precision) -> Self {
        Layout { cursor: 0, i8_cursor: 0, staging: 0, precision }
    }

    /// A span of `len` floats (offsets saturate at `u32::MAX`; the planner
    /// rejects such sizes).
    pub fn take(&mut self, len: usize) -> Span {
        let s = Span { off: self.cursor.min(u32::MAX as usize) as u32, len: len.min(u32::MAX as usize) as u32 };
        self.cursor = self.cursor.saturating_add(len.div_ceil(16) * 16);
        s
    }

    /// A span of `len` bytes of the byte region (offsets saturate likewise).
    pub fn take_i8(&mut self, len: usize) -> Span {
        let s = Span { off: self.i8_cursor.min(u32::MAX as usize) as u32, len: len.min(u32::MAX as usize) as u32 };
        self.i8_cursor = self.i8_cursor.saturating_add(len.div_ceil(64) * 64);
        s
    }

    /// Notes a raw tensor of `len` floats.
    pub fn stage(&mut self, len: usize) {
        self.staging = self.staging.max(len);
    }

    /// Whether `module` is stored as int8 in this layout.
    pub fn is_int8(&self, module: &str) -> bool {
        self.precision.int8_weights() && !keeps_f32(module)
    }

    /// Whether the matrices are stored as f16 in this layout (all of them).
    pub fn is_f16(&self) -> bool {
        self.precision == Precision::F16
    }

    /// A packed float matrix of `len` elements: f16 bytes (`q`, with an
    /// empty `w`) or f32 floats (`w`).
    fn take_float(&mut self, len: usize) -> (Span, Option<LowSpan>) {
        if self.is_f16() {
            (Span::default(), Some(LowSpan::F16(self.take_i8(len.saturating_mul(2)))))
        } else {
            (self.take(len), None)
        }
    }

    /// The spans (and staging needs) of a linear layer.
    pub fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> LinW {
        self.stage(out * inp);
        if self.is_int8(module) {
            let q = Some(LowSpan::I8(self.take_i8(crate::kernels::packed_i8_len(out, inp))));
            return LinW { w: self.take(out), q, b: bias.then(|| self.take(out)), out, inp };
        }
        let (w, q) = self.take_float(crate::kernels::packed_len(out, inp));
        LinW { w, q, b: bias.then(|| self.take(out)), out, inp }
    }

    /// The spans of a conv.
    pub fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> ConvW {
        if self.is_int8(module) {
            self.stage(staging_conv_i8(k, cin, cout));
            let q = Some(LowSpan::I8(self.take_i8(crate::sparse::subm_conv::packed_i8_len(k, cin, cout))));
            return ConvW { w: self.take(cout), q, b: bias.then(|| self.take(cout)), k, cin, cout };
        }
        self.stage(k * k * k * cin * cout);
        let (w, q) = self.take_float(crate::sparse::subm_conv::packed_len(k, cin, cout));
        ConvW { w, q, b: bias.then(|| self.take(cout)), k, cin, cout }
    }

    /// The spans of a norm.
    pub fn norm(&mut self, c: usize) -> NormW {
        self.stage(2 * c);
        NormW { a: self.take(c), b: self.take(c) }
    }

    /// The spans of a qkv projection.
    pub fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> QkvW {
        if self.is_int8(module) {
            self.stage(staging_qkv_i8(c, heads));
            let q = Some(LowSpan::I8(self.take_i8(crate::nn::attention::qkv_packed_i8_len(c, heads))));
            return QkvW { w: self.take(3 * c), q, b: bias.then(|| self.take(3 * c)) };
        }
        self.stage(3 * c * c);
        let (w, q) = self.take_float(crate::nn::attention::qkv_packed_len(c, heads));
        QkvW { w, q, b: bias.then(|| self.take(3 * c)) }
    }
}

impl Sink for Layout {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        Ok(Layout::linear(self, module, out, inp, bias))
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        Ok(Layout::conv(self, module, k, cin, cout, bias))
    }
    fn layer_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        Ok(self.norm(c))
    }
    fn batch_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        Ok(self.norm(c))
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        Ok(Layout::qkv(self, module, c, heads, bias))
    }
}
