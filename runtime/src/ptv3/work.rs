//! The backbone's memory, planned and carved from one description:
//! [`sizes`] derives every buffer length from `(cfg, limits)` once,
//! [`WeightRegions::carve`] lists the two weight regions and the layer
//! table, [`Work::carve`] the working buffers, and [`carve`] one backbone's
//! whole list; each runs on the arena in the constructors and on a counting
//! [`Carver`] in the planners.

use super::block;
use super::config::{Limits, Precision, Ptv3Config, MAX_STAGES, MAX_THREADS};
use super::layout::{self, Layout, ModelW};
use super::slab;
use crate::arena::{Arena, Carver, Part};
use crate::error::{Error, Result};
use crate::kernels::gemm_scratch_len;
use crate::nn::pooling;
use crate::sparse::coord_table::CoordTable;
use crate::sparse::kernel_map::KernelMap;
use crate::sparse::serialize::Keyed;
use crate::sparse::subm_conv;
use heapless::Vec;

/// Everything the plan and the constructor size from `(cfg, limits)`.
pub(super) struct Sizes {
    pub(super) caps: Vec<usize, MAX_STAGES>,
    pub(super) orders: usize,
    pub(super) threads: usize,
    pub(super) layout: Layout,
    /// The feature slab's floats ([`slab::slab_len`]).
    pub(super) feat: usize,
    pub(super) fs: usize,
    pub(super) us: usize,
    /// Per-worker i8 scratch bytes (int8 GEMMs; 0 in f32).
    pub(super) is: usize,
    /// The cpe convolutions' quantized input (int8: `work` bytes and the
    /// largest level's row count of scales; 0 in f32).
    pub(super) cq: usize,
    pub(super) cqs: usize,
    /// Sigma-embedding floats: sinusoid (E), hidden (T), emb (T), SiLU(emb)
    /// (T), one block's projection (max C).
    pub(super) emb: usize,
    /// Slab floats of the encoder's [`Structure`] and of a decoder stage's
    /// [`LexBufs`] ([`carved_floats`]).
    pub(super) st: usize,
    pub(super) lx: usize,
}

pub(super) fn sizes(cfg: &Ptv3Config, limits: &Limits) -> Result<Sizes> {
    cfg.validate()?;
    // Points are indexed by u32 everywhere (orders, kernel maps).
    if limits.max_points == 0 || limits.max_points > u32::MAX as usize {
        return Err(Error::BadConfig { field: "max_points", reason: "must be 1..=2^32 - 1" });
    }
    if limits.threads == 0 || limits.threads > MAX_THREADS {
        return Err(Error::BadConfig { field: "threads", reason: "must be 1..=MAX_THREADS" });
    }
    // With the configuration's bounds (MAX_CHANNELS, MAX_PATCH) every size
    // product below fits a 64-bit usize; a 32-bit target checks the largest
    // ones first (points x widest row, widest conv, patch scratch per worker).
    if usize::BITS < 64 {
        let widest = cfg.widest() as u128;
        let patch = cfg.enc_patch_size.iter().chain(cfg.dec_patch_size.iter()).copied().max().unwrap_or(1) as u128;
        let envelope = [
            limits.max_points as u128 * widest * 64,
            125 * widest * widest * 8,
            (patch * (patch + 16 * widest) * 16 + 125 * widest * 16) * limits.threads as u128,
        ];
        if envelope.iter().any(|&b| b > usize::MAX as u128) {
            return Err(Error::CapacityExceeded { what: "plan sizes (points x channels)", capacity: usize::MAX });
        }
    }
    let mut layout = Layout::new(limits.precision);
    layout::visit(cfg, &mut layout)?;
    if layout.cursor > u32::MAX as usize || layout.i8_cursor > u32::MAX as usize {
        return Err(Error::CapacityExceeded { what: "weights", capacity: u32::MAX as usize });
    }
    let int8 = limits.precision.int8_weights();
    let int8_core = limits.precision == Precision::Int8Attention;
    // i8 scratch: the int8 GEMM's quantized row block for the longest
    // reduction of any int8 layer (block convs, linears, qkv, pooling).
    let mut is = 0usize;
    let mut need_i8 = |len: usize| {
        if int8 {
            is = is.max(len);
        }
    };
    let caps = limits.level_capacities(cfg);
    let s_count = cfg.stages();
    let last = s_count - 1;
    // The widest level's rows (the cpe convolutions' quantized input).
    let mut work = 0;
    let mut fs = subm_conv::scratch_f32(5, cfg.in_channels, cfg.enc_channels[0]);
    let mut blocks = |fs: &mut usize, cap: usize, c: usize, h: usize, p: usize| {
        *fs = (*fs).max(block::scratch_len(c, h, cfg.hidden(c), p.min(cap), int8, int8_core));
        need_i8(block::scratch_i8_len(c, h, cfg.hidden(c), cfg.emb_channels, p.min(cap), int8_core));
    };
    for s in 0..s_count {
        work = work.max(caps[s] * cfg.enc_channels[s]);
        blocks(&mut fs, caps[s], cfg.enc_channels[s], cfg.enc_num_head[s], cfg.enc_patch_size[s]);
    }
    for s in 0..last {
        let d = cfg.dec_channels[s];
        work = work.max(caps[s] * d);
        blocks(&mut fs, caps[s], d, cfg.dec_num_head[s], cfg.dec_patch_size[s]);
    }
    for s in 1..s_count {
        fs = fs.max(pooling::pool_scratch_len(cfg.enc_channels[s - 1], cfg.enc_channels[s]));
        need_i8(pooling::pool_scratch_i8_len(cfg.enc_channels[s - 1]));
    }
    for s in 0..last {
        fs = fs.max(pooling::unpool_scratch_len(cfg.dec_in_channels(s), cfg.enc_channels[s]));
        need_i8(pooling::unpool_scratch_i8_len(cfg.dec_in_channels(s), cfg.enc_channels[s]));
    }
    let c0 = cfg.out_channels();
    for h in &cfg.heads {
        fs = fs.max(subm_conv::scratch_f32(3, c0, h.channels));
    }
    let mut emb = 0;
    if cfg.emb_channels > 0 {
        let (e, t) = (cfg.sigma_embed_dim, cfg.emb_channels);
        let cmax = cfg.enc_channels.iter().chain(cfg.dec_channels.iter()).copied().max().unwrap_or(0);
        emb = e + 3 * t + cmax;
        fs = fs.max(gemm_scratch_len(e.max(t)));
    }
    let us = subm_conv::scratch_u32(5).max(subm_conv::scratch_u32(3));
    let (cq, cqs) = if int8 { (work, caps.iter().copied().max().unwrap_or(0)) } else { (0, 0) };
    let (mc, k) = (caps[0], cfg.order.len());
    let (st, lx) = (structure_floats(mc, k)?, lex_floats(mc)?);
    let feat = slab::slab_len(cfg, &caps, layout.staging, st, lx);
    Ok(Sizes { caps, orders: k, threads: limits.threads, layout, feat, fs, us, is, cq, cqs, emb, st, lx })
}

/// Slab floats of the encoder's [`Structure`] for `mc` points, `k` orders.
pub(super) fn structure_floats(mc: usize, k: usize) -> Result<usize> {
    carved_floats(|c| Structure::carve(mc, k, c).map(|_| ()))
}

/// Slab floats of a decoder stage's [`LexBufs`] for `mc` points.
pub(super) fn lex_floats(mc: usize) -> Result<usize> {
    carved_floats(|c| LexBufs::carve(mc, c).map(|_| ()))
}

/// Floats of slab a carve list needs from any 4-byte aligned start (its
/// planned bytes, plus up to 63 bytes to reach a 64-byte boundary).
fn carved_floats(list: impl FnOnce(&mut Carver<'_, '_>) -> Result<()>) -> Result<usize> {
    let mut c = Carver::plan();
    list(&mut c)?;
    Ok(c.planned().bytes_unaligned().div_ceil(core::mem::size_of::<f32>()))
}

/// A typed carver over `floats`, a region of the feature slab that no
/// live feature buffer overlaps at the steps its carves are used
/// ([`slab`]). Every carve comes back zeroed, as from the arena.
pub(super) fn slab_arena(floats: &mut [f32]) -> Arena<'_> {
    Arena::new(bytemuck::cast_slice_mut(floats))
}

/// A level's lexicographic sort (`lex_keys`, `lex`: `mc` each) and the
/// radix sort's key buffers (`keys`, `keys_tmp`: `mc` each), used while a
/// stage builds its kernel map (and by the level sorts of the encoder).
pub(super) struct LexBufs<'s> {
    pub(super) lex_keys: &'s mut [u64],
    pub(super) lex: &'s mut [u32],
    pub(super) keys: &'s mut [Keyed],
    pub(super) keys_tmp: &'s mut [Keyed],
}

impl<'s> LexBufs<'s> {
    /// The buffers for `mc` points (level 0's capacity), listed once.
    pub(super) fn carve(mc: usize, c: &mut Carver<'_, 's>) -> Result<Self> {
        let keys = c.alloc::<Keyed>("ptv3.sort", mc)?;
        let keys_tmp = c.alloc::<Keyed>("ptv3.sort", mc)?;
        let lex_keys = c.alloc::<u64>("ptv3.lex_keys", mc)?;
        let lex = c.alloc::<u32>("ptv3.lex", mc)?;
        Ok(LexBufs { lex_keys, lex, keys, keys_tmp })
    }
}

/// The level structure the encoder needs only while it runs, carved per
/// forward from the slab's structure region (`slab::structure_start`):
/// serialization codes, cluster starts, the duplicate table, the lex sort.
pub(super) struct Structure<'s> {
    /// Serialization codes (`k x mc`, order `o` at `o mc`) of the current
    /// level (one of the two, see `forward::Cursor::cur`) and of the level
    /// being pooled into.
    pub(super) codes: [&'s mut [u64]; 2],
    /// Cluster starts of the pooling (`mc + 1` entries).
    pub(super) starts: &'s mut [u32],
    /// The coordinate hash table of level 0 (duplicate check).
    pub(super) table: CoordTable<'s>,
    pub(super) lex: LexBufs<'s>,
}

impl<'s> Structure<'s> {
    /// The buffers for `mc` points and `k` orders, listed once.
    pub(super) fn carve(mc: usize, k: usize, c: &mut Carver<'_, 's>) -> Result<Self> {
        let codes = [c.alloc::<u64>("ptv3.codes", k * mc)?, c.alloc::<u64>("ptv3.codes", k * mc)?];
        let starts = c.alloc::<u32>("ptv3.cluster_starts", mc + 1)?;
        let table = c.carve_with(CoordTable::plan(mc), |a| CoordTable::new(mc, a))?.unwrap_or_else(CoordTable::empty);
        let lex = LexBufs::carve(mc, c)?;
        Ok(Structure { codes, starts, table, lex })
    }
}

/// One resolution level's buffers.
pub(super) struct Level<'a> {
    pub(super) coords: &'a mut [[u32; 3]],
    /// Argsort of order `k` at `orders[k cap ..]`.
    pub(super) orders: &'a mut [u32],
    /// Cluster (in the next level) of each point; empty for the last level.
    pub(super) cluster_of: &'a mut [u32],
    pub(super) cap: usize,
    pub(super) n: usize,
}

/// The working buffers of a forward pass (everything but the weights): the
/// buffers the forward's steps write, and the per-worker scratch. Two
/// backbones that never run at the same time can share one
/// (`Backbone::new_pair`, `Backbone::swap_work`); a backbone whose buffers
/// are lent out holds `Work::default()` (no buffers).
#[derive(Default)]
pub(super) struct Work<'a> {
    pub(super) bufs: Buffers<'a>,
    /// Per-worker scratch (f32, u32, i8), lent to the steps as `block::Ctx`.
    pub(super) fscratch: &'a mut [f32],
    pub(super) uscratch: &'a mut [u32],
    pub(super) iscratch: &'a mut [i8],
}

/// The buffers the forward's steps write.
#[derive(Default)]
pub(super) struct Buffers<'a> {
    /// Per level: coordinates, per-order orderings, clusters.
    pub(super) levels: Vec<Level<'a>, MAX_STAGES>,
    /// The k3 kernel map of the level being run (built by each encoder and
    /// decoder stage; level 0's after a forward, for the heads).
    pub(super) kmap: KernelMap<'a>,
    /// Every feature buffer of the forward (skips, stage outputs, the
    /// blocks' `y`, the unpooling's branches) and, in its free space, the
    /// encoder's [`Structure`] and the decoder's [`LexBufs`], placed by
    /// liveness ([`slab`]); its start is also the loader's staging area.
    pub(super) feat: &'a mut [f32],
    /// Sigma embedding (`E + 3T`) and the current block's projection.
    pub(super) emb: &'a mut [f32],
    /// A cpe convolution's input rows quantized once (int8) and their scales.
    pub(super) conv_q: &'a mut [i8],
    pub(super) conv_qs: &'a mut [f32],
}

impl<'a> Work<'a> {
    /// The working buffers for `z`, listed once: carved from the arena by
    /// [`Carver::arena`], only counted (by part, for the plan breakdown) by
    /// [`Carver::plan`], which hands out empty buffers and no levels.
    pub(super) fn carve(cfg: &Ptv3Config, z: &Sizes, c: &mut Carver<'_, 'a>) -> Result<Self> {
        let s_count = cfg.stages();
        let mc = z.caps[0];
        let k = z.orders;
        c.part(Part::Structure);
        let mut levels: Vec<Level<'a>, MAX_STAGES> = Vec::new();
        for (s, &cap) in z.caps.iter().enumerate() {
            let coords = c.alloc::<[u32; 3]>("ptv3.level.coords", cap)?;
            let orders = c.alloc::<u32>("ptv3.level.orders", k * cap)?;
            let cluster_of = c.alloc::<u32>("ptv3.level.cluster_of", if s + 1 < s_count { cap } else { 0 })?;
            let _ = levels.push(Level { coords, orders, cluster_of, cap, n: 0 });
        }
        // One kernel map, rebuilt per level (level 0's capacity is the largest).
        let kmap = c.carve_with(KernelMap::plan(mc, 3), |a| KernelMap::new(mc, 3, a))?.unwrap_or_default();
        c.part(Part::Features);
        let feat = c.alloc::<f32>("ptv3.features", z.feat)?;
        let emb = c.alloc::<f32>("ptv3.sigma_embedding", z.emb)?;
        let conv_q = c.alloc::<i8>("ptv3.conv_q", z.cq)?;
        let conv_qs = c.alloc::<f32>("ptv3.conv_q_scales", z.cqs)?;
        c.part(Part::Scratch);
        let fscratch = c.alloc::<f32>("ptv3.scratch", z.fs * z.threads)?;
        let uscratch = c.alloc::<u32>("ptv3.scratch_u32", z.us * z.threads)?;
        let iscratch = c.alloc::<i8>("ptv3.scratch_i8", z.is * z.threads)?;
        let bufs = Buffers { levels, kmap, feat, emb, conv_q, conv_qs };
        Ok(Work { bufs, fscratch, uscratch, iscratch })
    }
}

/// Arena name of the byte region of packed int8 / f16 matrices.
pub(super) fn byte_region(p: Precision) -> &'static str {
    match p {
        Precision::F16 => "ptv3.weights_f16",
        Precision::F32 | Precision::Int8 | Precision::Int8Attention => "ptv3.weights_i8",
    }
}

/// One backbone's weights in the arena: the f32 region (`z.layout.cursor`
/// floats), the byte region of int8 codes or f16 halves
/// (`z.layout.i8_cursor` bytes) and the layer table (`None` when planning).
pub(super) struct WeightRegions<'a> {
    pub(super) weights: &'a mut [f32],
    pub(super) weights_i8: &'a mut [i8],
    pub(super) model: Option<&'a mut ModelW>,
}

impl<'a> WeightRegions<'a> {
    /// The regions of the layout in `z`, listed once (under [`Part::Weights`]).
    pub(super) fn carve(z: &Sizes, c: &mut Carver<'_, 'a>) -> Result<Self> {
        c.part(Part::Weights);
        let weights = c.alloc::<f32>("ptv3.weights", z.layout.cursor)?;
        let weights_i8 = c.alloc::<i8>(byte_region(z.layout.precision), z.layout.i8_cursor)?;
        let model = c.place_default::<ModelW>("ptv3.layers")?;
        Ok(WeightRegions { weights, weights_i8, model })
    }
}

/// One backbone's whole list: its weight regions, then its working buffers.
pub(super) fn carve<'a>(cfg: &Ptv3Config, z: &Sizes, c: &mut Carver<'_, 'a>) -> Result<(WeightRegions<'a>, Work<'a>)> {
    let regions = WeightRegions::carve(z, c)?;
    let work = Work::carve(cfg, z, c)?;
    Ok((regions, work))
}

/// Working-buffer sizes that serve both `a` and `b` (each buffer the larger
/// of the two; the weight layout stays `a`'s). The two configurations must
/// have the same levels (capacities, orders, encoder widths).
pub(super) fn union_sizes(mut a: Sizes, b: &Sizes, ca: &Ptv3Config, cb: &Ptv3Config) -> Result<Sizes> {
    if a.caps != b.caps || a.orders != b.orders || ca.enc_channels != cb.enc_channels {
        return Err(Error::BadConfig {
            field: "backbone pair",
            reason: "the two modules differ in levels, orders or encoder channels",
        });
    }
    // A longer slab keeps every region apart (only its top moves up).
    a.feat = a.feat.max(b.feat);
    a.fs = a.fs.max(b.fs);
    a.us = a.us.max(b.us);
    a.is = a.is.max(b.is);
    a.cq = a.cq.max(b.cq);
    a.cqs = a.cqs.max(b.cqs);
    a.emb = a.emb.max(b.emb);
    a.st = a.st.max(b.st);
    a.lx = a.lx.max(b.lx);
    Ok(a)
}
