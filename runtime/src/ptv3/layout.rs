//! The network's structure, written down once: [`walk`] visits every module
//! of a configuration in state_dict order (embedding, encoder stages, decoder
//! stages from the deepest) and asks a [`Sink`] for each one. The planner,
//! the checkpoint checker and the loader are three sinks over the same walk,
//! so they cannot disagree about names, shapes or the packed layout.

use super::config::{Ptv3Config, MAX_BLOCKS, MAX_HEADS, MAX_STAGES};
use crate::error::{Error, Result};
use core::fmt::Write;
use heapless::{String, Vec};

/// Longest module path (without prefix) the walk builds.
pub const MAX_NAME: usize = 96;

/// A range of the packed weight region, in floats (64-byte aligned start).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Span {
    /// First float.
    pub off: u32,
    /// Floats.
    pub len: u32,
}

impl Span {
    /// The floats of this span in `w`.
    pub fn of<'w>(&self, w: &'w [f32]) -> &'w [f32] {
        &w[self.off as usize..(self.off + self.len) as usize]
    }

    /// The floats of this span in `w`, mutable.
    pub fn of_mut<'w>(&self, w: &'w mut [f32]) -> &'w mut [f32] {
        &mut w[self.off as usize..(self.off + self.len) as usize]
    }
}

/// A linear layer `[out, in]` (+ bias).
#[derive(Clone, Copy, Debug, Default)]
pub struct LinW {
    /// Packed weight.
    pub w: Span,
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
    /// Packed weight (`sparse::subm_conv::pack`).
    pub w: Span,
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
    /// `nn::attention::pack_qkv` weights.
    pub w: Span,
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

/// Visits every module of `cfg` (validated first) in state_dict order. A
/// stage module ([`Ptv3Config::is_stage_module`]) has its backbone under
/// `backbone.`, then its heads, then `sigma_embed.mlp.{0,2}`.
pub fn walk(cfg: &Ptv3Config, sink: &mut dyn Sink) -> Result<ModelW> {
    cfg.validate()?;
    let s_count = cfg.stages();
    let bb = if cfg.is_stage_module() { "backbone." } else { "" };
    let mut m = ModelW {
        stem: sink.conv(
            &name(format_args!("{bb}embedding.stem.conv"))?,
            5,
            cfg.in_channels,
            cfg.enc_channels[0],
            false,
        )?,
        stem_bn: sink.batch_norm(&name(format_args!("{bb}embedding.stem.norm"))?, cfg.enc_channels[0])?,
        ..ModelW::default()
    };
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
        push(&mut m.down, down, "stages")?;
        let base = name(format_args!("{bb}enc.enc{s}."))?;
        let start = m.blocks.len();
        for i in 0..cfg.enc_depths[s] {
            let b = block(sink, cfg, &base, c, cfg.enc_num_head[s], cfg.enc_patch_size[s], i)?;
            push(&mut m.blocks, b, "blocks")?;
        }
        push(&mut m.enc_blocks, (start, m.blocks.len()), "stages")?;
    }
    for _ in 0..s_count.saturating_sub(1) {
        push(&mut m.up, UpW::default(), "stages")?;
        push(&mut m.dec_blocks, (0, 0), "stages")?;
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
        m.up[s] = up;
        let base = name(format_args!("{bb}dec.dec{s}."))?;
        let start = m.blocks.len();
        for i in 0..cfg.dec_depths[s] {
            let b = block(sink, cfg, &base, c, cfg.dec_num_head[s], cfg.dec_patch_size[s], i)?;
            push(&mut m.blocks, b, "blocks")?;
        }
        m.dec_blocks[s] = (start, m.blocks.len());
    }
    let c0 = cfg.out_channels();
    for h in &cfg.heads {
        let conv = sink.conv(h.kind.module(), 3, c0, h.channels, true)?;
        push(&mut m.heads, conv, "heads")?;
    }
    if cfg.sigma_embed_dim > 0 {
        let (e, t) = (cfg.sigma_embed_dim, cfg.emb_channels);
        m.sigma_mlp =
            Some((sink.linear("sigma_embed.mlp.0", t, e, true)?, sink.linear("sigma_embed.mlp.2", t, t, true)?));
    }
    Ok(m)
}

/// Assigns spans in walk order (each rounded up to 16 floats = 64 bytes).
#[derive(Clone, Copy, Debug, Default)]
pub struct Layout {
    /// Floats assigned so far.
    pub cursor: usize,
    /// Largest raw tensor (floats), for the loader's staging buffer.
    pub staging: usize,
}

impl Layout {
    /// A span of `len` floats (offsets saturate at `u32::MAX`; the planner
    /// rejects such sizes).
    pub fn take(&mut self, len: usize) -> Span {
        let s = Span { off: self.cursor.min(u32::MAX as usize) as u32, len: len.min(u32::MAX as usize) as u32 };
        self.cursor = self.cursor.saturating_add(len.div_ceil(16) * 16);
        s
    }

    /// Notes a raw tensor of `len` floats.
    pub fn stage(&mut self, len: usize) {
        self.staging = self.staging.max(len);
    }

    /// The spans (and staging needs) of a linear layer.
    pub fn linear(&mut self, out: usize, inp: usize, bias: bool) -> LinW {
        self.stage(out * inp);
        LinW { w: self.take(crate::kernels::packed_len(out, inp)), b: bias.then(|| self.take(out)), out, inp }
    }

    /// The spans of a conv.
    pub fn conv(&mut self, k: usize, cin: usize, cout: usize, bias: bool) -> ConvW {
        self.stage(k * k * k * cin * cout);
        let w = self.take(crate::sparse::subm_conv::packed_len(k, cin, cout));
        ConvW { w, b: bias.then(|| self.take(cout)), k, cin, cout }
    }

    /// The spans of a norm.
    pub fn norm(&mut self, c: usize) -> NormW {
        self.stage(2 * c);
        NormW { a: self.take(c), b: self.take(c) }
    }

    /// The spans of a qkv projection.
    pub fn qkv(&mut self, c: usize, heads: usize, bias: bool) -> QkvW {
        self.stage(3 * c * c);
        QkvW { w: self.take(crate::nn::attention::qkv_packed_len(c, heads)), b: bias.then(|| self.take(3 * c)) }
    }
}

impl Sink for Layout {
    fn linear(&mut self, _: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        Ok(Layout::linear(self, out, inp, bias))
    }
    fn conv(&mut self, _: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        Ok(Layout::conv(self, k, cin, cout, bias))
    }
    fn layer_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        Ok(self.norm(c))
    }
    fn batch_norm(&mut self, _: &str, c: usize) -> Result<NormW> {
        Ok(self.norm(c))
    }
    fn qkv(&mut self, _: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        Ok(Layout::qkv(self, c, heads, bias))
    }
}
