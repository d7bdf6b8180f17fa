//! The backbone's forward pass proper, one function per step in the order
//! they run (ptv3.md, "Network"):
//!
//! ```text
//! serialize_level0                      codes + per-order sort of level 0
//! embed                                 SubMConv k5 -> BN -> GELU
//! encoder_stage(s), s = 0 .. S          pool_level (s > 0), neighbours, blocks
//! decoder_stage(s), s = S - 2 .. 0      unpooling, blocks
//! out <- work_a                         N x out_channels, input order
//! ```
//!
//! Shapes: level `s` holds `n_s = levels[s].n` points (`n_0 = N`, the
//! input), `C_s = enc_channels[s]` encoder and `D_s = dec_channels[s]`
//! decoder channels, feature rows in the level's order. Every feature
//! buffer lives in the one feature slab, placed by liveness ([`super::slab`]):
//! encoder stage `s` writes its features into `X_s` (the skip connection),
//! the last one (`s = S - 1`) at the slab's top; each decoder stage reads
//! the coarser features from the top and leaves its own there.

use super::block::{self, BlockIo, Ctx};
use super::config::{DecoderCpe, Limits, Precision, Ptv3Config, MAX_STAGES};
use super::layout::{self, ModelW};
use super::slab;
use super::timing::{Op, Timer};
use super::views::{bn, conv_weights, linear};
use super::work::{self, Buffers, Level, LexBufs, Structure, Work};
use crate::arena::Carver;
use crate::error::{Error, Result};
use crate::kernels::{Executor, PerWorker, RowsF32, SharedMut};
use crate::nn::activation::gelu_inplace;
use crate::nn::linear::{gemm_any, par_rows, GemmScratch, ROWS};
use crate::nn::norm::batch_norm_inplace;
use crate::nn::pooling::{self, Bn, Clusters, LevelCodes, ParentOut, Pool, PooledLevel, Rows, Unpool};
use crate::sparse::kernel_map::KernelMap;
use crate::sparse::kernel_map::{lex_sort, LexNeighbors};
use crate::sparse::serialize::{depth_of, sort_by_code, Keyed};
use crate::sparse::subm_conv;

/// Which stage a [`Tap`] shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Stage {
    /// After the embedding (level 0).
    Embedding,
    /// After encoder stage `s` (its last block).
    Encoder(usize),
    /// After decoder stage `s`.
    Decoder(usize),
}

/// A stage output: `grid_coord.len()` rows of `channels` features, rows in
/// the level's order (input order at level 0, ascending shifted order-0
/// code for pooled levels).
#[derive(Clone, Copy, Debug)]
pub struct Tap<'t> {
    /// The stage.
    pub stage: Stage,
    /// Voxel coordinates of the level (pooled: `coord >> shift`).
    pub grid_coord: &'t [[u32; 3]],
    /// `grid_coord.len() x channels` features.
    pub feat: &'t [f32],
    /// Feature width.
    pub channels: usize,
}

/// What a forward reads besides its input: configuration, limits, the
/// layer table and the weight regions (f32, and int8 codes or f16 halves).
pub(super) struct Network<'r> {
    pub cfg: &'r Ptv3Config,
    pub limits: &'r Limits,
    pub model: &'r ModelW,
    pub w: &'r [f32],
    pub wi: &'r [i8],
}

/// A forward's input, output and observers: `feat` (`N x in_channels`),
/// `out` (`N x out_channels`), both in input order; `tap` sees every
/// stage, `timer` every operation.
pub(super) struct Io<'r> {
    pub feat: &'r [f32],
    pub out: &'r mut [f32],
    pub exec: &'r dyn Executor,
    pub tap: &'r mut dyn FnMut(&Tap<'_>),
    pub timer: &'r mut Timer,
}

/// What every step reads: the configuration, the layer table and the
/// execution context (executor, weight regions, per-worker scratch).
struct Net<'r> {
    cfg: &'r Ptv3Config,
    model: &'r ModelW,
    ctx: Ctx<'r>,
}

/// What the encoder carries from one level to the next.
struct Cursor {
    /// Bits per axis of the current level's serialization codes.
    depth: u32,
    /// Which of `Buffers::codes` holds the current level's codes.
    cur: usize,
}

/// The forward pass proper (inputs validated, level-0 coordinates in
/// `work.levels[0]`, sigma embedding in `work.emb`) of `net` on `work`.
pub(super) fn run(net: &Network<'_>, work: &mut Work<'_>, io: Io<'_>) -> Result<()> {
    let Network { cfg, limits, model, w, wi } = *net;
    let Io { feat, out, exec, tap, timer } = io;
    let Work { bufs, fscratch, uscratch, iscratch } = work;
    let fs = PerWorker::new(&mut fscratch[..], limits.threads);
    let us = PerWorker::new(&mut uscratch[..], limits.threads);
    let is = PerWorker::new(&mut iscratch[..], limits.threads);
    let int8_core = limits.precision == Precision::Int8Attention;
    let ctx = Ctx { exec, w, wi, fs: &fs, is: &is, us: &us, pre_norm: cfg.pre_norm, int8_core };
    let net = Net { cfg, model, ctx };

    // The encoder's structure lives in the slab's free space (`slab`); the
    // slab goes back into `bufs` whether or not the encoder succeeds.
    let slab_floats = core::mem::take(&mut bufs.feat);
    let encoded = encoder(&net, bufs, &mut *slab_floats, feat, timer, tap);
    bufs.feat = slab_floats;
    encoded?;
    for s in (0..cfg.stages() - 1).rev() {
        decoder_stage(&net, bufs, s, timer, tap)?;
    }
    let (n0, cap0, oc) = (bufs.levels[0].n, bufs.levels[0].cap, cfg.out_channels());
    out.copy_from_slice(&slab::top(bufs.feat, cap0 * oc)[..n0 * oc]);
    Ok(())
}

/// The encoder on `slab` (the feature slab, out of `b` meanwhile): carves
/// the [`Structure`] from its structure region, serializes level 0, embeds
/// `feat` and runs every encoder stage.
fn encoder(
    net: &Net<'_>,
    b: &mut Buffers<'_>,
    slab: &mut [f32],
    feat: &[f32],
    timer: &mut Timer,
    tap: &mut dyn FnMut(&Tap<'_>),
) -> Result<()> {
    let cfg = net.cfg;
    let caps = caps_of(&b.levels);
    let (mc, k) = (caps[0], cfg.order.len());
    let t = work::structure_floats(mc, k)?;
    let (mut enc, region) = slab::encoder_parts(slab, cfg, &caps, t);
    let mut arena = work::slab_arena(region);
    let mut st = Structure::carve(mc, k, &mut Carver::arena(&mut arena))?;
    let cursor = Cursor { depth: serialize_level0(net, b, &mut st)?, cur: 0 };
    timer.lap(Op::Structure);
    embed(net, b, &mut enc, &mut st.lex, feat, timer, tap)?;
    let mut state = EncoderState { feat: enc, structure: st, cursor };
    for s in 0..cfg.stages() {
        encoder_stage(net, b, &mut state, s, timer, tap)?;
    }
    Ok(())
}

/// What the encoder's stages share while they run: the slab's encoder
/// feature regions, the level structure carved from its free space, and
/// the pooling cursor.
struct EncoderState<'e, 's> {
    /// The slab's encoder feature regions (`X_s`, `y`).
    feat: slab::EncoderFeat<'e>,
    /// Codes, cluster starts, duplicate table and lex sort.
    structure: Structure<'s>,
    /// Which codes buffer holds the current level, and its depth.
    cursor: Cursor,
}

/// Level 0's serialization: checks the `n_0` coordinates for duplicates
/// (`table`), writes order `o`'s codes into `codes[0][o cap .. o cap + n_0]`
/// and sorts them into `levels[0].orders[o cap ..]`. Returns the codes'
/// depth (bits per axis).
fn serialize_level0(net: &Net<'_>, b: &mut Buffers<'_>, st: &mut Structure<'_>) -> Result<u32> {
    let lv = &mut b.levels[0];
    let (n0, cap, k) = (lv.n, lv.cap, net.cfg.order.len());
    let coords = &lv.coords[..n0];
    let depth = depth_of(coords)?;
    st.table.build("grid_coord", coords)?;
    let dst = SharedMut::new(&mut st.codes[0][..]);
    let orders = &net.cfg.order;
    net.ctx.exec.run(k, &|o, _| {
        // SAFETY: order o alone writes codes[o cap .. o cap + n0].
        let d = unsafe { dst.part(o * cap, n0) };
        for (v, &c) in d.iter_mut().zip(coords) {
            *v = orders[o].code(c, depth);
        }
    });
    let level0 = LevelCodesOf { codes: &*st.codes[0], stride: cap, orders: k, n: n0, bits: 3 * depth };
    sort_orders(&level0, lv, st.lex.keys, st.lex.keys_tmp)?;
    Ok(depth)
}

/// The embedding: lex-sorts level 0 (`lex`, `lex_keys`), then
/// SubMConv k5 of `feat` (`n_0 x in_channels`) -> BN -> GELU into encoder
/// stage 0's output (`n_0 x C_0`, `X_0`).
fn embed(
    net: &Net<'_>,
    b: &mut Buffers<'_>,
    enc: &mut slab::EncoderFeat<'_>,
    lx: &mut LexBufs<'_>,
    feat: &[f32],
    timer: &mut Timer,
    tap: &mut dyn FnMut(&Tap<'_>),
) -> Result<()> {
    let (cfg, ctx) = (net.cfg, &net.ctx);
    let c0 = cfg.enc_channels[0];
    let caps = caps_of(&b.levels);
    let lv = &b.levels[0];
    let n0 = lv.n;
    let (x0, _) = slab::encoder_split(enc, cfg, &caps, 0);
    lex_sort(&lv.coords[..n0], lx.lex_keys, lx.lex, lx.keys, lx.keys_tmp)?;
    let nb = LexNeighbors::new(&lv.coords[..n0], &lx.lex[..n0], &lx.lex_keys[..n0], 5)?;
    let stem = conv_weights(ctx.w, ctx.wi, &net.model.stem);
    subm_conv::subm_conv(feat, &nb, &stem, &mut x0[..n0 * c0], ctx.exec, ctx.conv_scratch())?;
    bn_gelu(ctx.exec, x0, n0, c0, &bn(ctx.w, &net.model.stem_bn))?;
    timer.lap(Op::Embedding);
    tap(&Tap { stage: Stage::Embedding, grid_coord: &lv.coords[..n0], feat: &x0[..n0 * c0], channels: c0 });
    Ok(())
}

/// Encoder stage `s`: pools level `s - 1` into level `s` (`s > 0`, see
/// [`pool_level`]), builds level `s`'s k3 kernel map (`kmap`),
/// then runs the stage's blocks in place on its output (`n_s x C_s`,
/// `X_s`; the stage's `y` as scratch).
fn encoder_stage(
    net: &Net<'_>,
    b: &mut Buffers<'_>,
    state: &mut EncoderState<'_, '_>,
    s: usize,
    timer: &mut Timer,
    tap: &mut dyn FnMut(&Tap<'_>),
) -> Result<()> {
    let cfg = net.cfg;
    if s > 0 {
        pool_level(net, b, state, s, timer)?;
    }
    let EncoderState { feat: enc, structure: st, .. } = state;
    let c = cfg.enc_channels[s];
    let n = b.levels[s].n;
    // Level 0 is lex-sorted by the embedding already.
    build_kernel_map(net, &b.levels, &mut b.kmap, &mut st.lex, s, s > 0)?;
    timer.lap(Op::Structure);
    let caps = caps_of(&b.levels);
    let lv = &b.levels[s];
    let (x, y) = slab::encoder_split(enc, cfg, &caps, s);
    let (b0, b1) = net.model.enc_blocks[s];
    for blk in &net.model.blocks[b0..b1] {
        let order = &lv.orders[blk.order * lv.cap..blk.order * lv.cap + n];
        let e = block_embedding(&net.ctx, cfg, blk, b.emb)?;
        let io = BlockIo {
            x: &mut *x,
            y: &mut *y,
            conv_in: None,
            emb: e,
            n,
            nb: &b.kmap,
            order,
            conv_q: (&mut b.conv_q[..], &mut b.conv_qs[..]),
        };
        block::run(&net.ctx, blk, io, timer)?;
    }
    tap(&Tap { stage: Stage::Encoder(s), grid_coord: &lv.coords[..n], feat: &x[..n * c], channels: c });
    Ok(())
}

/// Pools level `s - 1` into level `s` (`s > 0`): the clusters of the
/// shifted order-0 codes give level `s`'s `n_s` coordinates, codes (the
/// other `codes` buffer, sorted per order into `levels[s].orders`) and
/// `levels[s - 1].cluster_of`; then the features `X_{s-1}`
/// (`n_{s-1} x C_{s-1}`) -> linear -> BN -> max per cluster into stage
/// `s`'s output `X_s` (`n_s x C_s`). Flips `cursor.cur`, lowers `cursor.depth`.
fn pool_level(
    net: &Net<'_>,
    b: &mut Buffers<'_>,
    state: &mut EncoderState<'_, '_>,
    s: usize,
    timer: &mut Timer,
) -> Result<()> {
    let EncoderState { feat: enc, structure: st, cursor } = state;
    let (cfg, ctx) = (net.cfg, &net.ctx);
    let (k, c) = (cfg.order.len(), cfg.enc_channels[s]);
    let p = cfg.pool_shift(s);
    let p = if p > cursor.depth { 0 } else { p };
    // Codes keep level 0's stride at every level.
    let stride = b.levels[0].cap;
    let caps = caps_of(&b.levels);
    let (fine_lv, rest) = b.levels.split_at_mut(s);
    let fine_lv = &mut fine_lv[s - 1];
    let lv = &mut rest[0];
    let nf = fine_lv.n;
    let (ca, cb) = st.codes.split_at_mut(1);
    let (src_codes, dst_codes) = if cursor.cur == 0 { (&*ca[0], &mut *cb[0]) } else { (&*cb[0], &mut *ca[0]) };
    let fine = LevelCodes {
        codes: src_codes,
        stride,
        orders: k,
        n: nf,
        order0: &fine_lv.orders[..nf],
        coords: &fine_lv.coords[..nf],
    };
    let mut pooled = PooledLevel {
        cluster_of: &mut fine_lv.cluster_of[..],
        starts: &mut st.starts[..],
        coords: &mut lv.coords[..],
        codes: dst_codes,
        stride,
    };
    let m = pooling::pool_structure(&fine, p, &mut pooled)?;
    cursor.depth -= p;
    lv.n = m;
    let pooled_codes = LevelCodesOf { codes: dst_codes, stride, orders: k, n: m, bits: 3 * cursor.depth };
    sort_orders(&pooled_codes, lv, st.lex.keys, st.lex.keys_tmp)?;
    timer.lap(Op::Structure);
    let down = net.model.down[s].ok_or(Error::BadConfig { field: "stride", reason: "missing pooling" })?;
    let (x_prev, x) = slab::pool_split(enc, cfg, &caps, s);
    let layer = Pool { proj: linear(ctx.w, ctx.wi, &down.proj), bn: bn(ctx.w, &down.bn) };
    let clusters = Clusters { starts: st.starts, m };
    pooling::pool_features(ctx.exec, x_prev, &fine, clusters, &layer, &mut x[..m * c], ctx.layer_scratch())?;
    timer.lap(Op::Pooling);
    cursor.cur = 1 - cursor.cur;
    Ok(())
}

/// Decoder stage `s` (`s < S - 1`): unpools the coarser features at the
/// slab's top (`n_{s+1} x D_{s+1}`, via `y'`) and the skip `X_s`
/// (`n_s x C_s`) into the stage's output at the top (`n_s x D_s`; with
/// [`DecoderCpe::SkipBranch`] the skip branch also into `A`, the first
/// block's CPE input), then runs the stage's blocks in place on it.
fn decoder_stage(
    net: &Net<'_>,
    b: &mut Buffers<'_>,
    s: usize,
    timer: &mut Timer,
    tap: &mut dyn FnMut(&Tap<'_>),
) -> Result<()> {
    let (cfg, ctx) = (net.cfg, &net.ctx);
    let d = cfg.dec_channels[s];
    let up = net.model.up[s];
    let layer = Unpool {
        proj: linear(ctx.w, ctx.wi, &up.proj),
        bn: bn(ctx.w, &up.bn),
        proj_skip: linear(ctx.w, ctx.wi, &up.skip),
        bn_skip: bn(ctx.w, &up.skip_bn),
    };
    let caps = caps_of(&b.levels);
    {
        // The lex sort sits where y' goes once the map is built (`slab`).
        let (_, free) = b.feat.split_at_mut(slab::decoder_lex_start(cfg, &caps, s));
        let mc = caps[0];
        let mut arena = work::slab_arena(&mut free[..work::lex_floats(mc)?]);
        let mut lx = LexBufs::carve(mc, &mut Carver::arena(&mut arena))?;
        build_kernel_map(net, &b.levels, &mut b.kmap, &mut lx, s, true)?;
    }
    timer.lap(Op::Structure);
    let m = b.levels[s + 1].n;
    let lv = &b.levels[s];
    let n = lv.n;
    let r = slab::decoder_regions(cfg, &caps, s);
    let (coarse_in, coarse_out) = slab::decoder_coarse_split(b.feat, &r);
    pooling::unpool_coarse(ctx.exec, Rows { data: coarse_in, rows: m }, &layer, coarse_out, ctx.layer_scratch())?;
    let p = slab::decoder_parent_split(b.feat, &r, slab::x_len(cfg, &caps, s));
    let keep_a = p.keep.map(|a| &mut a[..n * d]);
    let (skip, coarse_b) = (Rows { data: p.skip, rows: n }, Rows { data: &p.coarse[..m * d], rows: m });
    let outs = ParentOut { out: &mut p.out[..n * d], keep_a };
    pooling::unpool_parent(ctx.exec, skip, &lv.cluster_of[..n], &layer, coarse_b, outs, ctx.layer_scratch())?;
    timer.lap(Op::Unpooling);
    let keep = cfg.decoder_cpe == DecoderCpe::SkipBranch;
    let (x, mut a, y) = slab::decoder_blocks_split(b.feat, &r);
    let (b0, b1) = net.model.dec_blocks[s];
    for (i, blk) in net.model.blocks[b0..b1].iter().enumerate() {
        let order = &lv.orders[blk.order * lv.cap..blk.order * lv.cap + n];
        let e = block_embedding(ctx, cfg, blk, b.emb)?;
        let io = BlockIo {
            x: &mut *x,
            y: &mut *y,
            conv_in: if keep && i == 0 { a.as_deref_mut() } else { None },
            emb: e,
            n,
            nb: &b.kmap,
            order,
            conv_q: (&mut b.conv_q[..], &mut b.conv_qs[..]),
        };
        block::run(ctx, blk, io, timer)?;
    }
    tap(&Tap { stage: Stage::Decoder(s), grid_coord: &lv.coords[..n], feat: &x[..n * d], channels: d });
    Ok(())
}

/// Builds level `s`'s k3 kernel map into `kmap` (after lex-sorting the
/// level into `lex` / `lex_keys` when `sort`; else they hold its order).
/// The map is a function of the coordinates alone, so rebuilding it for a
/// decoder stage gives the encoder's map again.
fn build_kernel_map(
    net: &Net<'_>,
    levels: &[Level<'_>],
    kmap: &mut KernelMap<'_>,
    lx: &mut LexBufs<'_>,
    s: usize,
    sort: bool,
) -> Result<()> {
    let lv = &levels[s];
    let n = lv.n;
    if sort {
        lex_sort(&lv.coords[..n], lx.lex_keys, lx.lex, lx.keys, lx.keys_tmp)?;
    }
    let nb3 = LexNeighbors::new(&lv.coords[..n], &lx.lex[..n], &lx.lex_keys[..n], 3)?;
    kmap.build_from(&nb3, net.ctx.exec)
}

/// Every level's capacity (points), as the slab was planned.
fn caps_of(levels: &[Level<'_>]) -> heapless::Vec<usize, MAX_STAGES> {
    levels.iter().map(|l| l.cap).collect()
}

/// The serialization codes of one level: order `o`'s `n` codes at
/// `codes[o stride ..]`, `bits` significant bits each.
struct LevelCodesOf<'c> {
    codes: &'c [u64],
    stride: usize,
    orders: usize,
    n: usize,
    bits: u32,
}

/// Sorts every order's codes of `c` into `lv.orders[o cap ..]` (`keys`,
/// `tmp`: the sort's two key buffers).
fn sort_orders(c: &LevelCodesOf<'_>, lv: &mut Level<'_>, keys: &mut [Keyed], tmp: &mut [Keyed]) -> Result<()> {
    for o in 0..c.orders {
        let codes = &c.codes[o * c.stride..o * c.stride + c.n];
        sort_by_code(codes, c.bits, keys, tmp, &mut lv.orders[o * lv.cap..o * lv.cap + c.n])?;
    }
    Ok(())
}

/// Rows of `x` (`c` wide): BN then GELU, in parallel.
fn bn_gelu(exec: &dyn Executor, x: &mut [f32], rows: usize, c: usize, b: &Bn<'_>) -> Result<()> {
    let xs = SharedMut::new(&mut x[..rows * c]);
    par_rows(exec, rows, ROWS, &|r0, m, _| {
        // SAFETY: rows r0..r0+m belong to this task.
        let xr = unsafe { xs.part(r0 * c, m * c) };
        batch_norm_inplace(xr, c, b.scale, b.shift);
        gelu_inplace(xr);
        Ok(())
    })
}

/// `emb_proj(SiLU(emb))` of block `b` (`emb`: `E + 3T` sigma embedding
/// values, then the projection's `out` values) into the tail of `emb`
/// (None without one); weights and scratch (worker slot 0) are `ctx`'s.
fn block_embedding<'e>(
    ctx: &Ctx<'_>,
    cfg: &Ptv3Config,
    b: &layout::BlockW,
    emb: &'e mut [f32],
) -> Result<Option<&'e [f32]>> {
    let Some(p) = b.emb_proj else { return Ok(None) };
    let (e, t) = (cfg.sigma_embed_dim, cfg.emb_channels);
    let (head, tail) = emb.split_at_mut(e + 3 * t);
    let silu = &head[e + 2 * t..];
    let l = linear(ctx.w, ctx.wi, &p);
    let out = &mut tail[..p.out];
    // SAFETY: called between blocks, when no parallel task runs; worker
    // slot 0 is this thread's alone.
    let (f32s, i8s) = unsafe { (ctx.fs.slots().slot(0), ctx.is.slots().slot(0)) };
    gemm_any(RowsF32 { m: 1, a: silu, lda: t }, &l, out, p.out, false, &mut GemmScratch { f32s, i8s })?;
    Ok(Some(&*out))
}
