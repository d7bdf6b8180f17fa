//! PTv3 hyper-parameters (Pointcept constructor keyword names) and limits.
//!
//! Presets from semradiff.md ("Model presets"): [`Ptv3Config::ours_m`],
//! [`Ptv3Config::ours_l`], [`Ptv3Config::tiny`]. Lists are fixed-capacity
//! (`heapless`); [`Ptv3Config::validate`] checks every rule with a typed
//! error naming the field. Parsing a user's JSON lives in the tools crate.

use crate::error::{Error, Result};
use crate::math;
use crate::sparse::Order;
use heapless::Vec;

/// Most encoder stages a configuration may have.
pub const MAX_STAGES: usize = 8;
/// Most serialization orders.
pub const MAX_ORDERS: usize = 8;
/// Most transformer blocks over the whole network (encoder + decoder).
pub const MAX_BLOCKS: usize = 64;
/// Widest feature row [`Ptv3Config::validate`] accepts (channels, MLP
/// hidden width, head and embedding widths): keeps every size product of the
/// planner far inside `usize` on 64-bit targets.
pub const MAX_CHANNELS: usize = 1 << 16;
/// Narrowest attention head (`channels / heads`) [`Ptv3Config::validate`]
/// accepts (PTv3 configurations use 16 or more).
pub const MIN_HEAD_WIDTH: usize = 6;
/// Largest attention patch [`Ptv3Config::validate`] accepts.
pub const MAX_PATCH: usize = 1 << 20;
/// Most workers [`Limits::threads`] may plan for.
pub const MAX_THREADS: usize = 1024;
/// Most output heads of a stage module.
pub const MAX_HEADS: usize = 4;

/// An output head of a Sem-RaDiff stage: a SubMConv3d (k = 3, bias) from
/// `out_channels()` to `channels` on the input voxels (docs/model-format.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Head {
    /// Which head (fixes its tensor name).
    pub kind: HeadKind,
    /// Output channels.
    pub channels: usize,
}

/// The heads Sem-RaDiff defines.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum HeadKind {
    /// Stage I `struct_head` (1 channel, sigmoid -> structural mask).
    Struct,
    /// Stage I `sem_head` (S logits).
    Sem,
    /// Stage II `out_head` (S values, the network output F).
    Out,
}

impl HeadKind {
    /// The module name (`struct_head`, `sem_head`, `out_head`).
    pub const fn module(self) -> &'static str {
        match self {
            HeadKind::Struct => "struct_head",
            HeadKind::Sem => "sem_head",
            HeadKind::Out => "out_head",
        }
    }
}

/// What the cpe convolution of the first decoder block after an unpooling
/// reads. ptv3.md as written convolves the block input (the unpooled sum);
/// Pointcept's code convolves only the skip branch `GELU(BN(Linear_skip(skip)))`
/// because its sparse tensor is not refreshed by the sum (see
/// tools/reference/README.md). Real Pointcept checkpoints need `SkipBranch`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum DecoderCpe {
    /// Convolve the unpooled sum (ptv3.md read literally).
    Sum,
    /// Convolve the skip branch only: what Pointcept's code computes (its
    /// unpooling updates `feat` but leaves spconv's copy at the skip branch),
    /// so a Pointcept checkpoint reproduces its PyTorch numbers. The default;
    /// see docs/decisions.md.
    #[default]
    SkipBranch,
}

/// The PTv3 backbone configuration (names as in Pointcept).
#[derive(Clone, Debug, PartialEq)]
pub struct Ptv3Config {
    /// Input feature channels `C_in`.
    pub in_channels: usize,
    /// Serialization orders; block `i` of a stage uses `order[i % len]`.
    pub order: Vec<Order, MAX_ORDERS>,
    /// Pooling strides (powers of two), one per stage after the first.
    pub stride: Vec<u32, MAX_STAGES>,
    /// Blocks per encoder stage.
    pub enc_depths: Vec<usize, MAX_STAGES>,
    /// Channels per encoder stage.
    pub enc_channels: Vec<usize, MAX_STAGES>,
    /// Attention heads per encoder stage.
    pub enc_num_head: Vec<usize, MAX_STAGES>,
    /// Patch size per encoder stage (points).
    pub enc_patch_size: Vec<usize, MAX_STAGES>,
    /// Blocks per decoder stage (index = level).
    pub dec_depths: Vec<usize, MAX_STAGES>,
    /// Channels per decoder stage.
    pub dec_channels: Vec<usize, MAX_STAGES>,
    /// Heads per decoder stage.
    pub dec_num_head: Vec<usize, MAX_STAGES>,
    /// Patch size per decoder stage.
    pub dec_patch_size: Vec<usize, MAX_STAGES>,
    /// MLP hidden width = `floor(C * mlp_ratio)`.
    pub mlp_ratio: f64,
    /// Bias on the qkv projection.
    pub qkv_bias: bool,
    /// Attention scale; `None` (or 0, like Python's `or`) means `head_dim^-0.5`.
    pub qk_scale: Option<f64>,
    /// Pre-norm blocks (Pointcept default true).
    pub pre_norm: bool,
    /// Decoder cpe input after unpooling (not a Pointcept keyword).
    pub decoder_cpe: DecoderCpe,
    /// Sem-RaDiff stage module (not Pointcept keywords; all zero / empty
    /// for a plain backbone): output heads on the input voxels.
    pub heads: Vec<Head, MAX_HEADS>,
    /// Width E of the sinusoidal sigma embedding (`sigma_embed.mlp.0`
    /// input); 0 = no sigma embedding (Stage I, plain backbone).
    pub sigma_embed_dim: usize,
    /// Width T of the sigma embedding that every block adds through its
    /// `emb_proj` Linear(T -> C); 0 = none.
    pub emb_channels: usize,
}

fn list<T: Copy, const N: usize>(v: &[T]) -> Vec<T, N> {
    let mut out = Vec::new();
    for &x in v.iter().take(N) {
        // Capacity checked by `take`.
        let _ = out.push(x);
    }
    out
}

const ALL_ORDERS: [Order; 4] = [Order::Z, Order::ZTrans, Order::Hilbert, Order::HilbertTrans];

impl Ptv3Config {
    fn preset(
        enc_depths: &[usize],
        enc_channels: &[usize],
        enc_heads: &[usize],
        dec_depths: &[usize],
        dec_channels: &[usize],
        dec_heads: &[usize],
        patch: usize,
    ) -> Self {
        let s = enc_depths.len();
        Ptv3Config {
            in_channels: 2,
            order: list(&ALL_ORDERS),
            stride: list(&[2u32; MAX_STAGES][..s - 1]),
            enc_depths: list(enc_depths),
            enc_channels: list(enc_channels),
            enc_num_head: list(enc_heads),
            enc_patch_size: list(&[patch; MAX_STAGES][..s]),
            dec_depths: list(dec_depths),
            dec_channels: list(dec_channels),
            dec_num_head: list(dec_heads),
            dec_patch_size: list(&[patch; MAX_STAGES][..s - 1]),
            mlp_ratio: 4.0,
            qkv_bias: true,
            qk_scale: None,
            pre_norm: true,
            decoder_cpe: DecoderCpe::SkipBranch,
            heads: Vec::new(),
            sigma_embed_dim: 0,
            emb_channels: 0,
        }
    }

    /// The Stage I module on this backbone: `in_channels = 2`, `struct_head`
    /// (1) and `sem_head` (`classes`).
    pub fn stage1(mut self, classes: usize) -> Self {
        self.in_channels = 2;
        self.heads.clear();
        let _ = self.heads.push(Head { kind: HeadKind::Struct, channels: 1 });
        let _ = self.heads.push(Head { kind: HeadKind::Sem, channels: classes });
        self.sigma_embed_dim = 0;
        self.emb_channels = 0;
        self
    }

    /// The Stage II module on this backbone: `in_channels = classes + 2`,
    /// sigma embedding E -> T, `emb_proj` in every block, `out_head` (`classes`).
    pub fn stage2(mut self, classes: usize, sigma_embed_dim: usize, emb_channels: usize) -> Self {
        self.in_channels = classes + 2;
        self.heads.clear();
        let _ = self.heads.push(Head { kind: HeadKind::Out, channels: classes });
        self.sigma_embed_dim = sigma_embed_dim;
        self.emb_channels = emb_channels;
        self
    }

    /// Whether this is a stage module (heads or a sigma embedding): its
    /// backbone tensors then live under `backbone.` (docs/model-format.md).
    pub fn is_stage_module(&self) -> bool {
        !self.heads.is_empty() || self.emb_channels > 0 || self.sigma_embed_dim > 0
    }

    /// The head of `kind`, if the module has one (index, channels).
    pub fn head(&self, kind: HeadKind) -> Option<(usize, usize)> {
        self.heads.iter().position(|h| h.kind == kind).map(|i| (i, self.heads[i].channels))
    }

    /// `ours-m` (Stage I input, 2 channels).
    pub fn ours_m() -> Self {
        Self::preset(
            &[2, 2, 2, 6, 2],
            &[32, 64, 128, 256, 256],
            &[2, 4, 8, 16, 16],
            &[2, 2, 2, 2],
            &[64, 64, 128, 256],
            &[4, 4, 8, 16],
            1024,
        )
    }

    /// `ours-l` (Stage I input, 2 channels).
    pub fn ours_l() -> Self {
        Self::preset(
            &[3, 3, 3, 9, 3],
            &[32, 64, 128, 256, 512],
            &[4, 8, 16, 32, 32],
            &[3, 3, 3, 3],
            &[64, 64, 128, 256],
            &[8, 8, 16, 32],
            2048,
        )
    }

    /// `tiny` (tests and microcontrollers, 2 channels).
    pub fn tiny() -> Self {
        Self::preset(&[1, 1, 1], &[16, 32, 64], &[1, 2, 4], &[1, 1], &[16, 32], &[1, 2], 128)
    }

    /// A preset by name (`"ours-m"`, `"ours-l"`, `"tiny"`).
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "ours-m" => Some(Self::ours_m()),
            "ours-l" => Some(Self::ours_l()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// The same configuration with another input width.
    pub fn with_in_channels(mut self, c: usize) -> Self {
        self.in_channels = c;
        self
    }

    /// Encoder stages `S`.
    pub fn stages(&self) -> usize {
        self.enc_depths.len()
    }

    /// Output channels (`dec_channels[0]`, or `enc_channels[0]` without a decoder).
    pub fn out_channels(&self) -> usize {
        self.dec_channels.first().or(self.enc_channels.first()).copied().unwrap_or(0)
    }

    /// Input channels of decoder stage `s`'s unpooling (`(dec_channels ++ [enc_channels[-1]])[s + 1]`).
    pub fn dec_in_channels(&self, s: usize) -> usize {
        self.dec_channels.get(s + 1).or(self.enc_channels.last()).copied().unwrap_or(0)
    }

    /// MLP hidden width for `c` channels (Python `int(c * mlp_ratio)`).
    pub fn hidden(&self, c: usize) -> usize {
        let h = c as f64 * self.mlp_ratio;
        if h.is_finite() && h >= 0.0 {
            h as usize
        } else {
            0
        }
    }

    /// Attention multiplier for `c` channels and `heads` heads, as PyTorch
    /// applies it (Python float `qk_scale or d ** -0.5`, rounded to f32).
    pub fn scale(&self, c: usize, heads: usize) -> f32 {
        match self.qk_scale {
            Some(s) if s != 0.0 => s as f32,
            _ => math::f64::pow((c / heads.max(1)) as f64, -0.5) as f32,
        }
    }

    /// Pooling shift `p` of stage `s >= 1` (`stride = 2^p`).
    pub fn pool_shift(&self, s: usize) -> u32 {
        self.stride.get(s.wrapping_sub(1)).map_or(0, |t| t.trailing_zeros())
    }

    /// Total transformer blocks.
    pub fn blocks(&self) -> usize {
        self.enc_depths.iter().sum::<usize>() + self.dec_depths.iter().sum::<usize>()
    }

    /// The widest feature row of the network (input, stage, MLP hidden,
    /// head and embedding widths).
    pub fn widest(&self) -> usize {
        let stages = self.enc_channels.iter().chain(self.dec_channels.iter()).copied();
        let hidden = stages.clone().map(|c| self.hidden(c));
        let heads = self.heads.iter().map(|h| h.channels);
        let fixed = [self.in_channels, self.emb_channels, self.sigma_embed_dim];
        stages.chain(hidden).chain(heads).chain(fixed).max().unwrap_or(0)
    }

    /// Checks every rule; the error names the first offending field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &'static str| Err(Error::BadConfig { field, reason });
        let s = self.stages();
        if s == 0 {
            return bad("enc_depths", "needs at least one stage");
        }
        if self.in_channels == 0 || self.in_channels > MAX_CHANNELS {
            return bad("in_channels", "must be 1..=MAX_CHANNELS");
        }
        if self.emb_channels > MAX_CHANNELS || self.sigma_embed_dim > MAX_CHANNELS {
            return bad("sigma_embed", "wider than MAX_CHANNELS");
        }
        if self.order.is_empty() {
            return bad("order", "needs at least one order");
        }
        for (field, len, want) in [
            ("enc_channels", self.enc_channels.len(), s),
            ("enc_num_head", self.enc_num_head.len(), s),
            ("enc_patch_size", self.enc_patch_size.len(), s),
            ("stride", self.stride.len(), s - 1),
            ("dec_depths", self.dec_depths.len(), s - 1),
            ("dec_channels", self.dec_channels.len(), s - 1),
            ("dec_num_head", self.dec_num_head.len(), s - 1),
            ("dec_patch_size", self.dec_patch_size.len(), s - 1),
        ] {
            if len != want {
                return bad(
                    field,
                    "length does not match the number of stages (S for enc_*, S-1 for stride and dec_*)",
                );
            }
        }
        for &t in &self.stride {
            if t == 0 || !t.is_power_of_two() || t > 1 << 15 {
                return bad("stride", "must be a power of two");
            }
        }
        let levels = [
            (
                "enc_channels",
                "enc_num_head",
                "enc_patch_size",
                &self.enc_channels,
                &self.enc_num_head,
                &self.enc_patch_size,
            ),
            (
                "dec_channels",
                "dec_num_head",
                "dec_patch_size",
                &self.dec_channels,
                &self.dec_num_head,
                &self.dec_patch_size,
            ),
        ];
        for (fc, fh, fp, ch, heads, patch) in levels {
            for ((&c, &h), &p) in ch.iter().zip(heads.iter()).zip(patch.iter()) {
                if c == 0 {
                    return bad(fc, "channels must be at least 1");
                }
                if h == 0 || !c.is_multiple_of(h) {
                    return bad(fh, "heads must divide the channels");
                }
                // The attention kernel reads each head's q, k, v rows as
                // 16-lane panels: 3 x head width must be at least 16.
                if c / h < MIN_HEAD_WIDTH {
                    return bad(fh, "leaves fewer than MIN_HEAD_WIDTH (6) channels per head");
                }
                if p == 0 || p > MAX_PATCH {
                    return bad(fp, "patch size must be 1..=MAX_PATCH");
                }
                if c > MAX_CHANNELS {
                    return bad(fc, "more channels than MAX_CHANNELS");
                }
                if self.hidden(c) == 0 || self.hidden(c) > MAX_CHANNELS {
                    return bad("mlp_ratio", "gives an empty MLP or one wider than MAX_CHANNELS");
                }
            }
        }
        if !(self.mlp_ratio.is_finite() && self.mlp_ratio > 0.0) {
            return bad("mlp_ratio", "must be positive and finite");
        }
        if let Some(q) = self.qk_scale {
            if !q.is_finite() {
                return bad("qk_scale", "must be finite");
            }
        }
        if self.blocks() > MAX_BLOCKS {
            return bad("enc_depths", "more blocks than MAX_BLOCKS");
        }
        if (self.emb_channels == 0) != (self.sigma_embed_dim == 0) {
            return bad("sigma_embed", "dim and hidden must both be set or both be 0");
        }
        if self.sigma_embed_dim > 0 && (self.sigma_embed_dim < 4 || !self.sigma_embed_dim.is_multiple_of(2)) {
            return bad("sigma_embed.dim", "must be even and at least 4");
        }
        for (i, h) in self.heads.iter().enumerate() {
            if h.channels == 0 || h.channels > MAX_CHANNELS {
                return bad("heads", "a head needs 1..=MAX_CHANNELS channels");
            }
            if self.heads[..i].iter().any(|o| o.kind == h.kind) {
                return bad("heads", "a head kind appears twice");
            }
        }
        Ok(())
    }
}

/// How the backbone stores and multiplies its weight matrices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Precision {
    /// Every weight packed f32, f32 GEMM (bit-exact with the goldens).
    #[default]
    F32,
    /// Every Linear (except the one-row sigma-embedding MLP) and every block
    /// cpe SubMConv3d stored as packed int8 with per-output-channel f32
    /// scales and run on the int8 GEMM (activations quantized per row,
    /// int32 sums, f32 epilogue). The stem conv and the heads stay f32, as
    /// an int8 export keeps them (docs/blob-format.md); norms, softmax,
    /// GELU and the attention scores are f32 in both modes.
    Int8,
    /// Every Linear, conv and qkv matrix (stem and heads included, as an
    /// `--dtype f16` export stores them) packed as IEEE half, widened exactly
    /// to f32 inside the f32 GEMM's tiles: half the weight bytes of
    /// [`Precision::F32`], and the bits of an f32 run on the same
    /// f16-rounded weights. Norms and biases stay f32.
    F16,
    /// [`Precision::Int8`] (the same weights and layers) with the attention
    /// core in int8 as well: q, k, v quantized per (patch, head), the scores
    /// and `P V` summed exactly in i32, 7-bit softmax weights
    /// (`kernels::attn_i8`). Opt-in: it changes issue 6's accuracy contract
    /// (docs/decisions.md item 24), so gate it with `quant-check`.
    Int8Attention,
}

impl Precision {
    /// The command-line / report name: `f32`, `int8`, `f16` or `int8-attn`.
    pub const fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Int8 => "int8",
            Precision::F16 => "f16",
            Precision::Int8Attention => "int8-attn",
        }
    }

    /// Whether the block layers hold int8 weights ([`Precision::Int8`] or
    /// [`Precision::Int8Attention`]).
    pub const fn int8_weights(self) -> bool {
        matches!(self, Precision::Int8 | Precision::Int8Attention)
    }
}

/// Run-time limits the arena is planned for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Most input points (voxels) per forward (`1..=2^32 - 1`).
    pub max_points: usize,
    /// Exclusive upper bound of the input coordinates per axis, if known
    /// (e.g. the RCC grid 150 x 150 x 100). It bounds the pooled levels
    /// (at most one point per coarse cell), which shrinks the plan.
    pub grid: Option<[u32; 3]>,
    /// Most workers of the executor passed to `forward` (per-worker
    /// scratch; `1..=`[`MAX_THREADS`]).
    pub threads: usize,
    /// Weight storage and GEMM precision (changes the weight bytes and scratch).
    pub precision: Precision,
}

impl Limits {
    /// `max_points` points, no grid bound, one thread, f32.
    pub const fn points(max_points: usize) -> Self {
        Limits { max_points, grid: None, threads: 1, precision: Precision::F32 }
    }

    /// Capacity (points) of every level `0..stages` of `cfg`.
    pub fn level_capacities(&self, cfg: &Ptv3Config) -> Vec<usize, MAX_STAGES> {
        let mut caps = Vec::new();
        let mut cap = self.max_points;
        let mut shift = 0u32;
        let mut pmax = 0u32;
        for s in 0..cfg.stages() {
            if s > 0 {
                let p = cfg.pool_shift(s);
                shift = (shift + p).min(31);
                pmax = pmax.max(p);
                if let Some(g) = self.grid {
                    let cells = g.iter().fold(1usize, |a, &e| a.saturating_mul(e.div_ceil(1 << shift).max(1) as usize));
                    // A pooling skipped because p exceeds the depth keeps at
                    // most 8^(p - 1) points (all coordinates below 2^(p-1)).
                    let skipped = 1usize << (3 * pmax.saturating_sub(1)).min(60);
                    cap = cap.min(cells.max(skipped));
                }
            }
            let _ = caps.push(cap);
        }
        caps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid() {
        for c in [Ptv3Config::ours_m(), Ptv3Config::ours_l(), Ptv3Config::tiny()] {
            c.validate().unwrap();
            assert_eq!(c.stride.len(), c.stages() - 1);
        }
        assert_eq!(Ptv3Config::ours_m().blocks(), 22);
        assert_eq!(Ptv3Config::ours_m().out_channels(), 64);
        assert_eq!(Ptv3Config::ours_m().dec_in_channels(3), 256);
        assert_eq!(Ptv3Config::tiny().dec_in_channels(0), 32);
        assert_eq!(Ptv3Config::ours_m().scale(64, 4), 0.25);
        assert_eq!(Ptv3Config::by_name("tiny"), Some(Ptv3Config::tiny()));
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = Ptv3Config::tiny();
        c.enc_num_head[1] = 3;
        assert!(matches!(c.validate(), Err(Error::BadConfig { field: "enc_num_head", .. })));
        let mut c = Ptv3Config::tiny();
        c.stride[0] = 3;
        assert!(matches!(c.validate(), Err(Error::BadConfig { field: "stride", .. })));
        let mut c = Ptv3Config::tiny();
        let _ = c.dec_depths.pop();
        assert!(matches!(c.validate(), Err(Error::BadConfig { field: "dec_depths", .. })));
        let mut c = Ptv3Config::tiny();
        c.order.clear();
        assert!(matches!(c.validate(), Err(Error::BadConfig { field: "order", .. })));
    }

    #[test]
    fn sizes_that_would_overflow_the_planner_are_refused() {
        // 2^32 channels would wrap `k^3 cin cout` (a panic in debug builds).
        let field = |c: &Ptv3Config| match c.validate() {
            Err(Error::BadConfig { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut c = Ptv3Config::tiny();
        c.enc_channels[2] = 1 << 32;
        c.enc_num_head[2] = 1;
        assert_eq!(field(&c), "enc_channels");
        let mut c = Ptv3Config::tiny();
        c.mlp_ratio = 1e9;
        assert_eq!(field(&c), "mlp_ratio");
        let mut c = Ptv3Config::tiny();
        c.dec_num_head[1] = 8; // 32 channels / 8 heads = width 4
        assert_eq!(field(&c), "dec_num_head");
        c.dec_num_head[1] = 4; // width 8
        c.validate().unwrap();
        let mut c = Ptv3Config::tiny();
        c.dec_patch_size[0] = MAX_PATCH + 1;
        assert_eq!(field(&c), "dec_patch_size");
        let mut c = Ptv3Config::tiny();
        c.in_channels = MAX_CHANNELS + 1;
        assert_eq!(field(&c), "in_channels");
        let c = Ptv3Config::ours_m().stage1(4);
        assert_eq!(c.widest(), 1024);
        for (max_points, threads, want) in
            [(100, usize::MAX, "threads"), (100, MAX_THREADS + 1, "threads"), (usize::MAX, 1, "max_points")]
        {
            let l = Limits { max_points, grid: None, threads, precision: Precision::F32 };
            let r = crate::ptv3::Backbone::plan(&Ptv3Config::tiny(), &l);
            assert!(matches!(r, Err(Error::BadConfig { field, .. }) if field == want), "{r:?}");
        }
    }

    #[test]
    fn grid_bounds_the_levels() {
        let l = Limits { max_points: 45_000, grid: Some([150, 150, 100]), threads: 2, precision: Precision::F32 };
        let caps = l.level_capacities(&Ptv3Config::ours_m());
        assert_eq!(&caps[..], &[45_000, 45_000, 38 * 38 * 25, 19 * 19 * 13, 10 * 10 * 7]);
        let caps = Limits::points(1000).level_capacities(&Ptv3Config::ours_m());
        assert_eq!(&caps[..], &[1000; 5]);
    }
}
