//! Int8 attention core of one (patch, head): `softmax(q k^T) v` with q, k,
//! v and the softmax weights in int8 and every product summed exactly in i32
//! (the opt-in [`crate::ptv3::Precision::Int8Attention`]; docs/decisions.md
//! item 24). Not issue 6's default scheme, which keeps this math f32.
//!
//! # Scheme (every path: generic, AVX2, AVX-512 VNNI, AMX, NEON dotprod)
//!
//! For a patch of `len` keys and head width `d`, with `Q(x, inv)` the
//! rounding of [`super::int8`] (`rne(clamp(x inv, -127, 127))`) and the row
//! rule `row_q` there (scale `max / 127`, zero below `2^-100`):
//!
//! 1. **Keys, per channel.** `ks[j] = max_key |k[key][j]| / 127`,
//!    `kq[key][j] = Q(k[key][j], 127 / max)`.
//! 2. **Values, per channel.** The same: `vs[j]`, `vq[key][j]`.
//! 3. **A query, per row.** `u[j] = (q[j] * qk_scale) * ks[j]` (f32, in this
//!    order), then `u` is quantized as one row: `qs`, `qq[j]`.
//! 4. **Scores.** `s[key] = sum_j qq[j] kq[key][j]` (i32, exact), so
//!    `score = qs s`; `mx = max_key s`.
//! 5. **Softmax weights, 7 bits.** With `c = qs * log2(e)` and the exact
//!    integer distance to the maximum `e = max(s, mx - 2^30) - mx` (in
//!    `[-2^30, 0]`; `mx - 2^30` saturating): `t = max((e as f32) * c, -9)`,
//!    `n = rne(t)`, `f = t - n`, `y = poly(f) * 2^n` with the cubic
//!    [`POLY`] (`127 * 2^f` to 7.5e-5 relative, Horner with fused
//!    multiply-adds), `p[key] = rne(y)` in `0..=127` (exactly 127 at the
//!    maximum, where `t = 0`; 0 below `2^-9`); `z = sum_key p[key]` (i32, at
//!    least 127, so `1 / z` is finite). (A first version took `t` from
//!    `fma(s, c, -(mx as f32) c)`: for logits beyond ~2^27 the rounding of
//!    the product made even the maximum's weight 0 and the output NaN.)
//! 6. **Output.** `acc[j] = sum_key p[key] vq[key][j]` (i32, exact) and
//!    `o[j] = (acc[j] as f32) * (vs[j] * (1 / (z as f32)))`.
//!
//! Every step is IEEE f32 arithmetic in a fixed order or exact integer
//! arithmetic, so all paths give the same bits. Non-finite keys or values
//! (scale NaN) make the whole (patch, head) output NaN, a non-finite query
//! its own row: as the f32 softmax would.
//!
//! # Packed layouts (built by [`pack_kv`])
//!
//! `dp = ceil(d / 4) 4`, `dv = ceil(d / 16) 16`, `lp = ceil(len / 64) 64`;
//! padding is zero (padded keys never count: their score is replaced by
//! `i32::MIN` before the maximum and their weight by 0 before `z` and
//! `P V`). The VNNI sums `(q + 128) k` may wrap in i32 for very wide heads;
//! subtracting `corr` (also modulo 2^32) still gives the exact `s`.
//! * keys `[lp / 16][dp / 4][16 keys][4 channels]` i8 (one 64-byte block per
//!   16 keys and 4 channels), plus `corr[key] = 128 sum_j kq[key][j]` (i32,
//!   the VNNI kernel's unsigned-operand correction);
//! * values `[lp / 4][dv / 16][16 channels][4 keys]` i8.

use super::attn_i8_pack::{ChannelInv, PackedKv};
use super::attn_i8_weight::weight;
pub use super::attn_i8_weight::{POLY, T_MIN};
use super::int8::QuantizeFn;
use super::int8_quant::{q1, quantize_row_generic, row_q, RowQ};
use super::Kernels;
use crate::error::{Error, Result};

/// Step 4: the scores of all `scores.len()` keys (a multiple of 16) from
/// the query `qq` and the keys `kp` (`d4` groups of 4 channels; `corr`: the
/// VNNI key corrections, read by that kernel only); returns the maximum
/// over the first `full` keys.
///
/// # Safety
/// The slices have the padded lengths of the module docs.
pub(crate) type ScoresFn =
    unsafe fn(qq: &[i8], kp: &[i8], corr: &[i32], d4: usize, scores: &mut [i32], full: usize) -> i32;
/// Step 5: the weights of the first `lp` scores (a multiple of 16) into
/// `codes`, given `c = qs log2 e` and the maximum `mx`; returns their sum.
///
/// # Safety
/// As [`ScoresFn`].
pub(crate) type WeightsFn = unsafe fn(scores: &[i32], c: f32, mx: i32, codes: &mut [i8], lp: usize) -> i32;
/// Step 6's sums `acc[j] = sum_key codes[key] vq[key][j]` over `lp` keys for
/// `16 v16` channels.
///
/// # Safety
/// As [`ScoresFn`].
pub(crate) type ValuesFn = unsafe fn(codes: &[i8], vp: &[i8], lp: usize, v16: usize, acc: &mut [i32]);
/// Step 3 for head width 16 in one pass: `(q, qk_scale, ks, qq) -> qs`.
///
/// # Safety
/// `q`, `ks`, `qq` hold at least 16 elements.
pub(crate) type Query16Fn = unsafe fn(q: &[f32], qk_scale: f32, ks: &[f32], qq: &mut [i8]) -> f32;
/// The packing for head width 16: `(k, v, ld, len, inv, out)`.
///
/// # Safety
/// `k`, `v` hold `len` rows of 16 floats `ld` apart, `inv.k`, `inv.v` 16
/// floats, `out.kp` and `out.vp` at least `ceil(len / 4) 64` zeroed bytes.
pub(crate) type Pack16Fn =
    unsafe fn(k: &[f32], v: &[f32], ld: usize, len: usize, inv: ChannelInv<'_>, out: PackedKv<'_>);
/// Step 6's sums for 16 queries at once on AMX tiles (head width 16):
/// `(codes, vp, lp, acc)`.
///
/// # Safety
/// `codes` 16 x `lp` bytes, `vp` `lp / 4` rows of 64 bytes, `acc` 16 x 16
/// words, `lp` a multiple of 64.
pub(crate) type BlockValuesFn = unsafe fn(codes: &[i8], vp: &[i8], lp: usize, acc: &mut [i32]);

/// The int8 attention entries of the kernel table. The AMX table's are the
/// VNNI ones plus `block_values`; the plain NEON table's are the portable
/// ones (no kernel of its own).
#[derive(Clone, Copy, Debug)]
pub struct AttnI8Kernels {
    /// Step 3's row quantizer (with `offset` for VNNI).
    pub(crate) quantize: QuantizeFn,
    /// The query and the key scores are offset by 128 (VNNI's unsigned
    /// operand; the keys' corrections are then filled).
    pub(crate) offset: bool,
    pub(crate) scores: ScoresFn,
    pub(crate) weights: WeightsFn,
    pub(crate) values: ValuesFn,
    /// Step 3 for head width 16, where a kernel has it.
    pub(crate) query16: Option<Query16Fn>,
    /// The packing for head width 16 (keys and values `ld` apart), where a
    /// kernel has it.
    pub(crate) pack16: Option<Pack16Fn>,
    /// `P V` of a query block on AMX tiles (head width 16), where present.
    pub(crate) block_values: Option<BlockValuesFn>,
}

/// The portable entries.
pub(crate) const PORTABLE: AttnI8Kernels = AttnI8Kernels {
    quantize: quantize_row_generic,
    offset: false,
    scores: scores_generic,
    weights: weights_generic,
    values: values_generic,
    query16: None,
    pack16: None,
    block_values: None,
};

/// Installs the AVX2 (+ FMA) kernels.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut AttnI8Kernels) {
    use super::attn_i8_x86 as x;
    // SAFETY (every entry below): installed only in tables of sets that
    // require AVX2 + FMA, handed out only where the CPU runs the set; the
    // slice contract is the entry type's.
    unsafe fn scores(qq: &[i8], kp: &[i8], _corr: &[i32], d4: usize, scores: &mut [i32], full: usize) -> i32 {
        // SAFETY: see above.
        unsafe { x::scores_avx2(qq, kp, d4, scores, full) }
    }
    k.quantize = super::int8::quantize_avx2;
    k.scores = scores;
    k.weights = x::weights_avx2;
    k.values = x::values_avx2;
}

/// Installs the AVX-512 VNNI kernels.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512_vnni(k: &mut AttnI8Kernels) {
    use super::attn_i8_x86 as x;
    // SAFETY (every entry below): installed only in tables of sets that
    // require AVX-512F + BW + VNNI, handed out only where the CPU runs the
    // set; the slice contract is the entry type's.
    unsafe fn query16(q: &[f32], qk_scale: f32, ks: &[f32], qq: &mut [i8]) -> f32 {
        // SAFETY: see above.
        unsafe { x::query16_avx512(q, qk_scale, ks, qq, true) }
    }
    k.quantize = super::int8::quantize_avx512;
    k.offset = true;
    k.scores = x::scores_avx512;
    k.weights = x::weights_avx512;
    k.values = x::values_avx512;
    k.query16 = Some(query16);
    k.pack16 = Some(x::pack16_avx512);
}

/// Installs the AMX `P V` of a query block.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_amx(k: &mut AttnI8Kernels) {
    unsafe fn block_values(codes: &[i8], vp: &[i8], lp: usize, acc: &mut [i32]) {
        // SAFETY: installed only in the AMX table, handed out only where the
        // CPU has AMX and the OS allows it; the tiles are configured for
        // this call; the slice contract is the entry type's.
        unsafe {
            let _tiles = super::int8_amx::TileScope::new();
            super::int8_amx::values_tiles(codes, vp, lp, acc);
        }
    }
    k.block_values = Some(block_values);
}

/// Installs the dot-product kernels (the plain NEON set has none).
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon_dot(k: &mut AttnI8Kernels) {
    use super::attn_i8_neon as a;
    // SAFETY (every entry below): installed only in tables of sets that
    // require NEON + dotprod, handed out only where the CPU runs the set;
    // the slice contract is the entry type's.
    unsafe fn scores(qq: &[i8], kp: &[i8], _corr: &[i32], d4: usize, scores: &mut [i32], full: usize) -> i32 {
        // SAFETY: see above.
        unsafe { a::scores_dot(qq, kp, d4, scores, full) }
    }
    k.quantize = super::int8::quantize_neon;
    k.scores = scores;
    k.weights = a::weights_neon;
    k.values = a::values_dot;
}

/// `log2(e)` in f32.
const LOG2E: f32 = core::f32::consts::LOG2_E;
/// Longest patch (keys) the exact i32 sums allow (`127 * 127 * 2^17 < 2^31`).
pub const MAX_KEYS: usize = 1 << 17;
/// Widest head the exact i32 sums allow.
pub const MAX_HEAD: usize = 1 << 17;

const fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// `(dp, dv, lp)`: padded key channels, value channels and keys.
pub const fn padded(len: usize, d: usize) -> (usize, usize, usize) {
    (round_up(d, 4), round_up(d, 16), round_up(len, 64))
}

/// Queries per [`Kv::attend_block`] (one AMX tile of rows: `P V` of 16
/// queries per tile product).
pub const BLOCK: usize = 16;

/// Bytes of i8 scratch for a patch of `len` keys, head width `d`.
pub const fn scratch_bytes(len: usize, d: usize) -> usize {
    let (dp, dv, lp) = padded(len, d);
    lp * dp + lp * dv + BLOCK * lp + dv
}

/// 32-bit words (f32 or i32) of scratch for `len` keys, head width `d`.
pub const fn scratch_words(len: usize, d: usize) -> usize {
    let (dp, dv, lp) = padded(len, d);
    lp + lp + dp + dv + BLOCK * dv + dv
}

/// The packed keys and values of one (patch, head), in caller scratch.
pub struct Kv<'s> {
    len: usize,
    d: usize,
    kp: &'s mut [i8],
    vp: &'s mut [i8],
    codes: &'s mut [i8],
    qq: &'s mut [i8],
    /// The VNNI kernel's key corrections (filled for that path only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    corr: &'s mut [i32],
    scores: &'s mut [i32],
    ks: &'s mut [f32],
    vs: &'s mut [f32],
    acc: &'s mut [i32],
    u: &'s mut [f32],
    /// The kernels `attend` runs (the caller's table's).
    kern: AttnI8Kernels,
    /// `attend_block` runs `P V` on AMX tiles (head width 16).
    amx: bool,
    /// Keys or values held NaN / infinity: every output is NaN.
    non_finite: bool,
}

/// f32 rows: row `i` at `data[i ld..i ld + width]`.
#[derive(Clone, Copy, Debug)]
pub struct Rows<'a> {
    /// The backing floats.
    pub data: &'a [f32],
    /// Floats between consecutive rows.
    pub ld: usize,
}

impl Rows<'_> {
    fn check(&self, what: &'static str, rows: usize, d: usize) -> Result<()> {
        let need = extent(rows, self.ld, d);
        match need {
            Some(need) if self.ld >= d && self.data.len() >= need => Ok(()),
            _ => Err(Error::ShapeMismatch { what, expected: need.unwrap_or(usize::MAX), got: self.data.len() }),
        }
    }
}

/// `(rows - 1) ld + width` floats (0 for no rows), or `None` on overflow.
fn extent(rows: usize, ld: usize, width: usize) -> Option<usize> {
    if rows == 0 {
        Some(0)
    } else {
        super::int8_quant::extent(rows, ld, width)
    }
}

/// Per-channel scales of `rows` (`len x d`) into `scales` and the
/// quantization reciprocals into `inv` (0 for a zero or non-finite channel,
/// which quantizes to zeros); whether a channel was non-finite.
fn channel_scales(rows: &Rows<'_>, len: usize, d: usize, scales: &mut [f32], inv: &mut [f32]) -> bool {
    let max: &mut [u32] = bytemuck::cast_slice_mut(&mut inv[..d]);
    max.fill(0);
    for i in 0..len {
        for (m, x) in max.iter_mut().zip(&rows.data[i * rows.ld..i * rows.ld + d]) {
            *m = (*m).max(x.to_bits() & 0x7fff_ffff);
        }
    }
    let mut non_finite = false;
    for (s, iv) in scales[..d].iter_mut().zip(inv[..d].iter_mut()) {
        let (scale, r) = match row_q(iv.to_bits()) {
            RowQ::Zero => (0.0, 0.0),
            RowQ::NonFinite => (f32::NAN, 0.0),
            RowQ::Scaled { scale, inv } => (scale, inv),
        };
        non_finite |= scale.is_nan();
        *s = scale;
        *iv = r;
    }
    non_finite
}

/// Quantizes and packs keys `k` and values `v` (`len x d` each) into the
/// scratch (`bytes`: [`scratch_bytes`], `words`: [`scratch_words`]), for
/// the kernels of table `kern` (usually [`super::kernels()`]).
pub fn pack_kv<'s>(
    kern: &Kernels,
    k: Rows<'_>,
    v: Rows<'_>,
    len: usize,
    d: usize,
    bytes: &'s mut [i8],
    words: &'s mut [f32],
) -> Result<Kv<'s>> {
    if len == 0 || len > MAX_KEYS || d == 0 || d > MAX_HEAD {
        return Err(Error::BadConfig {
            field: "attention.int8",
            reason: "keys must be 1..=2^17 and head width 1..=2^17",
        });
    }
    k.check("attention.int8.keys", len, d)?;
    v.check("attention.int8.values", len, d)?;
    let (dp, dv, lp) = padded(len, d);
    for (what, got, want) in [
        ("attention.int8.scratch", bytes.len(), scratch_bytes(len, d)),
        ("attention.int8.words", words.len(), scratch_words(len, d)),
    ] {
        if got < want {
            return Err(Error::ShapeMismatch { what, expected: want, got });
        }
    }
    let (kp, rest) = bytes.split_at_mut(lp * dp);
    let (vp, rest) = rest.split_at_mut(lp * dv);
    let (codes, qq) = rest.split_at_mut(BLOCK * lp);
    let words: &mut [i32] = bytemuck::cast_slice_mut(&mut words[..scratch_words(len, d)]);
    let (corr, rest) = words.split_at_mut(lp);
    let (scores, rest) = rest.split_at_mut(lp);
    let (ks, rest) = rest.split_at_mut(dp);
    let (vs, rest) = rest.split_at_mut(dv);
    let (acc, u) = rest.split_at_mut(BLOCK * dv);
    let ks: &mut [f32] = bytemuck::cast_slice_mut(ks);
    let vs: &mut [f32] = bytemuck::cast_slice_mut(vs);
    let u: &mut [f32] = bytemuck::cast_slice_mut(u);
    kp.fill(0);
    vp.fill(0);
    // Per-channel scales and reciprocals (`acc` holds the values' for a moment).
    let d4 = dp / 4;
    let vinv: &mut [f32] = bytemuck::cast_slice_mut(&mut acc[..d]);
    let non_finite = channel_scales(&k, len, d, ks, u) | channel_scales(&v, len, d, vs, vinv);
    // Quantize row by row (`inv = 0`: a zero or non-finite channel gives 0)
    // and scatter into the packed layouts.
    let vinv: &[f32] = bytemuck::cast_slice(&acc[..d]);
    let kern = kern.attn_i8;
    let amx = d == 16 && kern.block_values.is_some();
    match kern.pack16 {
        // SAFETY: the rows were checked above, `kp` and `vp` (zeroed) hold
        // `lp 16 >= ceil(len / 4) 64` bytes, `u` and `vinv` 16 floats.
        Some(pack16) if d == 16 && k.ld == v.ld => unsafe {
            pack16(k.data, v.data, k.ld, len, ChannelInv { k: u, v: vinv }, PackedKv { kp, vp })
        },
        _ => pack_rows(&k, &v, len, d, ChannelInv { k: u, v: vinv }, PackedKv { kp, vp }),
    }
    // The VNNI correction of every key: 128 times the sum of its bytes
    // (only that kernel reads it).
    if kern.offset {
        for (key, c) in corr.iter_mut().enumerate() {
            let (kb, l) = (key / 16, key % 16);
            let sum: i32 =
                (0..d4).map(|jq| kp[(kb * d4 + jq) * 64 + 4 * l..][..4].iter().map(|&q| q as i32).sum::<i32>()).sum();
            *c = 128 * sum;
        }
    }
    Ok(Kv { len, d, kp, vp, codes, qq, corr, scores, ks, vs, acc, u, kern, amx, non_finite })
}

/// The portable packing: the `len` rows of `d` channels of `k` and `v`
/// quantized with the channel reciprocals `inv` and scattered into `out`.
fn pack_rows(k: &Rows<'_>, v: &Rows<'_>, len: usize, d: usize, inv: ChannelInv<'_>, out: PackedKv<'_>) {
    let (ChannelInv { k: kinv, v: vinv }, PackedKv { kp, vp }) = (inv, out);
    let (dp, dv, _) = padded(len, d);
    let (d4, v16) = (dp / 4, dv / 16);
    let mut row = [0i8; 16];
    for i in 0..len {
        let (kb, l) = (i / 16, i % 16);
        let kr = &k.data[i * k.ld..i * k.ld + d];
        for (j0, (xs, invs)) in kr.chunks(16).zip(kinv[..d].chunks(16)).enumerate() {
            for ((q, &x), &iv) in row.iter_mut().zip(xs).zip(invs) {
                *q = q1(x, iv);
            }
            for (b, &q) in row[..xs.len()].iter().enumerate() {
                let j = 16 * j0 + b;
                kp[((kb * d4 + j / 4) * 16 + l) * 4 + j % 4] = q;
            }
        }
        let vr = &v.data[i * v.ld..i * v.ld + d];
        for (cb, (xs, invs)) in vr.chunks(16).zip(vinv[..d].chunks(16)).enumerate() {
            for ((q, &x), &iv) in row.iter_mut().zip(xs).zip(invs) {
                *q = q1(x, iv);
            }
            let base = (i / 4 * v16 + cb) * 64 + i % 4;
            for (c, &q) in row[..xs.len()].iter().enumerate() {
                vp[base + 4 * c] = q;
            }
        }
    }
}

impl Kv<'_> {
    /// Attention output `o` (`d` floats) of the query `q` (`d` floats,
    /// unscaled; `qk_scale` is the softmax temperature, e.g. `D^-0.5`), on
    /// the path chosen in [`pack_kv`].
    pub fn attend(&mut self, q: &[f32], qk_scale: f32, o: &mut [f32]) -> Result<()> {
        let d = self.d;
        if q.len() < d || o.len() < d {
            return Err(Error::ShapeMismatch { what: "attention.int8.query", expected: d, got: q.len().min(o.len()) });
        }
        let qs = self.quantize_query(q, qk_scale);
        if self.non_finite || qs.is_nan() {
            o[..d].fill(f32::NAN);
            return Ok(());
        }
        let z = self.weights_row(qs, 0);
        let (dv, lp) = (padded(self.len, d).1, padded(self.len, d).2);
        let (codes, acc) = (&self.codes[..lp], &mut self.acc[..dv]);
        // SAFETY: the slices have the padded lengths of the module docs.
        unsafe { (self.kern.values)(codes, self.vp, lp, dv / 16, acc) };
        self.output(0, z, &mut o[..d]);
        Ok(())
    }

    /// Step 3: the query row scaled by the key scales, quantized into `qq`
    /// (for VNNI as `q + 128`, its unsigned operand); returns `qs` (NaN for
    /// a non-finite row).
    fn quantize_query(&mut self, q: &[f32], qk_scale: f32) -> f32 {
        let d = self.d;
        match self.kern.query16 {
            // SAFETY: `q` (checked by the callers), `ks` and `qq` hold 16 values.
            Some(query16) if d == 16 => unsafe { query16(q, qk_scale, self.ks, self.qq) },
            _ => {
                for ((u, &x), &k) in self.u.iter_mut().zip(&q[..d]).zip(&self.ks[..d]) {
                    *u = (x * qk_scale) * k;
                }
                (self.kern.quantize)(&self.u[..d], &mut self.qq[..d], self.kern.offset)
            }
        }
    }

    /// Step 6's division: output row `o` from `acc` row `i` and the sum `z`.
    fn output(&self, i: usize, z: i32, o: &mut [f32]) {
        let d = self.d;
        let r = 1.0 / (z as f32);
        for ((o, &a), &s) in o[..d].iter_mut().zip(&self.acc[i * d..(i + 1) * d]).zip(&self.vs[..d]) {
            *o = (a as f32) * (s * r);
        }
    }

    /// [`Kv::attend`] for `m <= BLOCK` queries (row `i` at `q[i ld..]`,
    /// outputs at `o[i d..]`): on AMX tiles when `pack_kv` chose them (the
    /// same bits), else query by query.
    pub fn attend_block(&mut self, q: &[f32], ld: usize, m: usize, qk_scale: f32, o: &mut [f32]) -> Result<()> {
        let d = self.d;
        let need = extent(m, ld, d).unwrap_or(usize::MAX);
        if m > BLOCK || ld < d || q.len() < need || o.len() < m * d {
            return Err(Error::ShapeMismatch { what: "attention.int8.block", expected: need.max(m * d), got: q.len() });
        }
        if let Some(block_values) = self.kern.block_values.filter(|_| self.amx && !self.non_finite) {
            self.block_tiles(block_values, q, ld, m, qk_scale, o);
            return Ok(());
        }
        for i in 0..m {
            self.attend(&q[i * ld..i * ld + d], qk_scale, &mut o[i * d..(i + 1) * d])?;
        }
        Ok(())
    }

    /// [`Kv::attend_block`] with `P V` on AMX: per query the VNNI scores and
    /// the weights into row `i` of the block's weights, then one `tdpbssd`
    /// per 64 keys for all `BLOCK` queries. (Scores on AMX tiles too were
    /// slower: a block's 16 score rows, 64 KiB, leave L1.)
    /// Head width 16 (`amx`), shapes checked by the caller.
    fn block_tiles(
        &mut self,
        block_values: BlockValuesFn,
        q: &[f32],
        ld: usize,
        m: usize,
        qk_scale: f32,
        o: &mut [f32],
    ) {
        let lp = padded(self.len, 16).2;
        let mut qs = [f32::NAN; BLOCK];
        let mut z = [1i32; BLOCK];
        for i in 0..BLOCK {
            if i < m {
                qs[i] = self.quantize_query(&q[i * ld..i * ld + 16], qk_scale);
            }
            if i >= m || qs[i].is_nan() {
                self.codes[i * lp..(i + 1) * lp].fill(0);
            } else {
                z[i] = self.weights_row(qs[i], i);
            }
        }
        // SAFETY: `codes` BLOCK rows of `lp` bytes, `vp` `lp / 4` rows of
        // 64 bytes (v16 = 1), `acc` BLOCK x 16 words, `lp` a multiple of 64.
        unsafe { block_values(self.codes, self.vp, lp, self.acc) };
        for i in 0..m {
            let out = &mut o[i * 16..(i + 1) * 16];
            if qs[i].is_nan() {
                out.fill(f32::NAN);
            } else {
                self.output(i, z[i], out);
            }
        }
    }

    /// Steps 4-5 for the quantized query in `qq` (scale `qs`): its weights
    /// into row `row` of `codes`; returns their sum `z`.
    fn weights_row(&mut self, qs: f32, row: usize) -> i32 {
        let (dp, dv, lp) = padded(self.len, self.d);
        // `qq` holds `dv >= dp` bytes (zero past `d`): NEON reads it 16 at a time.
        let (len, d4) = (self.len, dp / 4);
        let full = (len / 16) * 16;
        let (qq, kp, scores) = (&self.qq[..dv], &self.kp[..lp * dp], &mut self.scores[..lp]);
        let codes = &mut self.codes[row * lp..(row + 1) * lp];
        // Scores; the kernels return the maximum over the first `full` keys.
        // SAFETY: the slices have the padded lengths of the module docs.
        let mx = unsafe { (self.kern.scores)(qq, kp, &self.corr[..lp], d4, scores, full) };
        let mx = mx.max(tail_max(scores, full, len));
        let c = qs * LOG2E;
        // SAFETY: as above.
        let z = unsafe { (self.kern.weights)(scores, c, mx, codes, lp) };
        z - zero_tail(codes, len)
    }
}

/// The maximum of the scores `full..len` (keys past the SIMD blocks), after
/// replacing the padded keys' scores (`len..`) by `i32::MIN`.
fn tail_max(scores: &mut [i32], full: usize, len: usize) -> i32 {
    let mut mx = i32::MIN;
    for (key, s) in scores.iter_mut().enumerate().skip(full) {
        if key < len {
            mx = mx.max(*s);
        } else {
            *s = i32::MIN;
        }
    }
    mx
}

/// Zeroes the weights of the padded keys (`len..`; with a zero query every
/// score is 0, so they are not 0 by themselves); returns their old sum.
fn zero_tail(codes: &mut [i8], len: usize) -> i32 {
    let mut sum = 0;
    for w in &mut codes[len..] {
        sum += *w as i32;
        *w = 0;
    }
    sum
}

/// Scores of all `scores.len()` keys (`d4` groups of 4 channels); returns
/// the maximum over the first `full` keys.
pub(crate) fn scores_generic(qq: &[i8], kp: &[i8], _corr: &[i32], d4: usize, scores: &mut [i32], full: usize) -> i32 {
    let mut mx = i32::MIN;
    for (key, out) in scores.iter_mut().enumerate() {
        let (kb, l) = (key / 16, key % 16);
        let mut s = 0i32;
        for j in 0..4 * d4 {
            s += qq[j] as i32 * kp[((kb * d4 + j / 4) * 16 + l) * 4 + j % 4] as i32;
        }
        *out = s;
        if key < full {
            mx = mx.max(s);
        }
    }
    mx
}

/// Weights of the first `lp` scores into `codes`; returns their sum.
pub(crate) fn weights_generic(scores: &[i32], c: f32, mx: i32, codes: &mut [i8], lp: usize) -> i32 {
    let mut z = 0i32;
    for (w, &s) in codes[..lp].iter_mut().zip(&scores[..lp]) {
        *w = weight(s, c, mx);
        z += *w as i32;
    }
    z
}

/// `acc[j] = sum_key codes[key] vq[key][j]` for `16 v16` channels.
pub(crate) fn values_generic(codes: &[i8], vp: &[i8], lp: usize, v16: usize, acc: &mut [i32]) {
    for (j, a) in acc.iter_mut().enumerate().take(16 * v16) {
        let mut sum = 0i32;
        for key in 0..lp {
            sum += codes[key] as i32 * vp[((key / 4 * v16 + j / 16) * 16 + j % 16) * 4 + key % 4] as i32;
        }
        *a = sum;
    }
}

#[cfg(test)]
#[path = "attn_i8_tests.rs"]
mod tests;
