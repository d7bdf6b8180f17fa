//! Serialized patch attention (ptv3.md, "Serialized attention").
//!
//! Points are taken in the serialized order of one curve and cut into patches
//! of `P` ([`patch_span`]: one patch if `N <= P`, else full patches plus an
//! overlapping last patch of the final `P` points of which only the last
//! `N mod P` give their output). Inside a patch, per head `h`:
//! `softmax((q * scale) k^T) v`, written to channels `h D .. h D + D` of the
//! output row of each point (input order). The projection `attn.proj` is not
//! applied here.
//!
//! One task per (patch, head group): [`head_group`] heads (all of them when
//! there are enough patches to keep the workers busy, fewer on the deep,
//! few-patch levels; a function of the shapes only, never of the thread
//! count). A task gathers the patch's rows once (optionally LayerNorm-ing
//! them), computes its heads' q, k, v with one GEMM (the heads' packed
//! matrices are consecutive panels), then per head and for query blocks of
//! [`QUERY_BLOCK`]: `S^T = K (q scale)^T` (`[P x 64]`, the
//! only scores ever stored), column softmax numerators and sums, then
//! `O = S V / sum` written straight into the output rows (the GEMM reads
//! `S^T` in place, scatters rows by the order, scales rows by `1 / sum`).
//! Scratch per worker is [`scratch_len`]; nothing is sized by `N`.
//!
//! With int8 qkv weights ([`QkvData::I8`]) the patch rows are always
//! gathered (and LayerNorm-ed) into the f32 scratch, then the head's q, k, v
//! come from the int8 GEMM (rows quantized per row, [`scratch_i8_len`] bytes
//! of i8 scratch); the scores, softmax and `P V` stay f32.
//!
//! With [`Core::Int8`] (opt-in, `Precision::Int8Attention`) each head's
//! keys and values are quantized per channel and packed once per patch, and
//! every query row runs the int8 core of [`kernels::attn_i8`] (int8 scores,
//! 7-bit softmax weights, exact i32 sums) instead of the f32 score blocks.

use crate::error::{Error, Result};
use crate::kernels::{
    self, attn_i8, gemm_ex, gemm_i8, gemm_i8_scratch_len, gemm_scratch_len, Epilogue, EpilogueI8, Executor, MatA,
    PackedI8, Panels, PerWorker, Product, Shape, SharedMut, NR,
};

/// Queries per score block.
pub const QUERY_BLOCK: usize = 64;

/// Per-head packed `qkv` matrices `[3 D x C]` (rows q_h, k_h, v_h) in
/// any weight precision.
#[derive(Clone, Copy, Debug)]
pub enum QkvData<'a> {
    /// [`qkv_packed_len`] floats from [`pack_qkv`].
    F32(&'a [f32]),
    /// [`qkv_packed_len`] halves from [`pack_qkv`] (widened by the GEMM tiles).
    F16(&'a [half::f16]),
    /// [`qkv_packed_i8_len`] bytes and `3 C` scales (head-major row order)
    /// from [`pack_qkv_i8`].
    I8 {
        /// Packed int8 matrices, one per head.
        q: &'a [i8],
        /// Per-row scales, reordered like the rows.
        scales: &'a [f32],
    },
}

/// Which arithmetic computes `softmax(q k^T) v` inside a patch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Core {
    /// f32 scores, softmax and `P V` (the default of every precision).
    #[default]
    F32,
    /// The int8 core of [`kernels::attn_i8`] (`Precision::Int8Attention`).
    Int8,
}

/// Per-head packed `qkv` weights of one attention layer.
#[derive(Clone, Copy, Debug)]
pub struct AttentionWeights<'a> {
    /// `heads` packed `[3 D x C]` matrices (rows q_h, k_h, v_h).
    pub qkv: QkvData<'a>,
    /// `heads x 3 D` biases in the same row order, or none.
    pub qkv_bias: Option<&'a [f32]>,
    /// Channels `C`.
    pub channels: usize,
    /// Heads `H` (`C % H == 0`).
    pub heads: usize,
    /// Multiplier of q (`qk_scale` or `D^-0.5`, rounded to f32).
    pub scale: f32,
    /// The arithmetic of the attention core.
    pub core: Core,
}

/// Elements (f32 or f16) of the per-head packed qkv weights.
pub const fn qkv_packed_len(c: usize, heads: usize) -> usize {
    heads * kernels::packed_len(3 * (c / heads), c)
}

/// Bytes of the per-head packed int8 qkv weights.
pub const fn qkv_packed_i8_len(c: usize, heads: usize) -> usize {
    heads * kernels::packed_i8_len(3 * (c / heads), c)
}

/// The int8 [`pack_qkv`]: `q [3C x C]` (PyTorch row order, values in
/// `[-127, 127]`) and its row scales -> per-head packed matrices in `out_q`
/// ([`qkv_packed_i8_len`] bytes) and the scales in the same head-major row
/// order in `out_scales` (`3 C`). `tmp` holds `3 C C / heads` bytes.
pub fn pack_qkv_i8(
    q: &[i8],
    scales: &[f32],
    c: usize,
    heads: usize,
    out_q: &mut [i8],
    out_scales: &mut [f32],
    tmp: &mut [i8],
) -> Result<()> {
    let d = c / heads.max(1);
    let per = kernels::packed_i8_len(3 * d, c);
    for (what, got, need) in [
        ("qkv.q", q.len(), 3 * c * c),
        ("qkv.scales", scales.len(), 3 * c),
        ("qkv.out_q", out_q.len(), heads * per),
        ("qkv.out_scales", out_scales.len(), 3 * c),
        ("qkv.tmp", tmp.len(), 3 * d * c),
    ] {
        if got < need {
            return Err(Error::ShapeMismatch { what, expected: need, got });
        }
    }
    for (h, dst) in out_q.chunks_exact_mut(per).take(heads).enumerate() {
        for t in 0..3 {
            let src = (t * c + h * d) * c;
            tmp[t * d * c..(t + 1) * d * c].copy_from_slice(&q[src..src + d * c]);
            out_scales[h * 3 * d + t * d..h * 3 * d + (t + 1) * d]
                .copy_from_slice(&scales[t * c + h * d..t * c + h * d + d]);
        }
        kernels::pack_weights_i8(&tmp[..3 * d * c], 3 * d, c, c, dst)?;
    }
    Ok(())
}

/// Reorders a PyTorch `qkv.weight [3C x C]` (output channel `t C + h D + j`)
/// into per-head packed blocks of f32 or f16 (rounded to nearest even), and
/// the bias likewise.
pub fn pack_qkv<E: kernels::PanelElem>(
    w: &[f32],
    bias: Option<&[f32]>,
    c: usize,
    heads: usize,
    out_w: &mut [E],
    out_b: Option<&mut [f32]>,
) {
    let d = c / heads;
    let per = kernels::packed_len(3 * d, c);
    for (h, dst) in out_w.chunks_exact_mut(per).take(heads).enumerate() {
        // Pack one 16-row group at a time from the three t-blocks.
        for (jp, panel) in dst.chunks_exact_mut(NR * c).enumerate() {
            for jj in 0..NR {
                let r = jp * NR + jj;
                if r < 3 * d {
                    let (t, j) = (r / d, r % d);
                    let src = &w[(t * c + h * d + j) * c..(t * c + h * d + j + 1) * c];
                    for (p, &v) in src.iter().enumerate() {
                        panel[p * NR + jj] = E::from_f32(v);
                    }
                } else {
                    for p in 0..c {
                        panel[p * NR + jj] = E::default();
                    }
                }
            }
        }
    }
    if let (Some(b), Some(ob)) = (bias, out_b) {
        for h in 0..heads {
            for t in 0..3 {
                for j in 0..d {
                    ob[h * 3 * d + t * d + j] = b[t * c + h * d + j];
                }
            }
        }
    }
}

/// Number of patches of `n` points with patch size `p`.
pub const fn patch_count(n: usize, p: usize) -> usize {
    if n == 0 {
        0
    } else if n <= p {
        1
    } else {
        n.div_ceil(p)
    }
}

/// Patch `t` of `n` points: `(start, len, take_lo, take_hi)` in sorted
/// positions; the patch holds `start .. start + len` and writes the output of
/// positions `start + take_lo .. start + take_hi`.
pub const fn patch_span(n: usize, p: usize, t: usize) -> (usize, usize, usize, usize) {
    if n <= p {
        (0, n, 0, n)
    } else if (t + 1) * p <= n {
        (t * p, p, 0, p)
    } else {
        let r = n % p;
        (n - p, p, p - r, p)
    }
}

/// Per-worker scratch floats for channels `c`, `heads`, patch size `p`
/// (points per patch `min(N, p)`, so `p` bounds it; q, k, v of a whole
/// [`head_group`] of up to `heads` heads), with the [`Core::Int8`] words
/// and a block of output rows when `int8_core`.
pub const fn scratch_len(c: usize, heads: usize, p: usize, int8_core: bool) -> usize {
    let d = c / heads;
    let mq = QUERY_BLOCK;
    let k_max = if c > p { c } else { p };
    let core = if int8_core { attn_i8::scratch_words(p, d) + attn_i8::BLOCK * d } else { 0 };
    p * c + p * 3 * c + NR + mq * d + p * mq + 2 * mq + gemm_scratch_len(if k_max > d { k_max } else { d }) + core
}

/// Tasks the head grouping aims for: enough for any small worker pool to
/// balance, few enough that each task shares its gather, LayerNorm and
/// (int8) row quantization over several heads.
const MIN_TASKS: usize = 8;

/// Heads one task handles for `patches` patches of `heads` heads of width
/// `d`: the largest divisor `g` of `heads` leaving at least [`MIN_TASKS`]
/// tasks (1 when even single heads leave fewer, or when a head's `3 d`
/// q, k, v rows do not fill whole 16-column panels, so consecutive heads'
/// packed matrices would not form one). Grouping never changes a bit: every
/// output element of the qkv GEMM sums its reduction in the same order for
/// any number of columns.
pub const fn head_group(patches: usize, heads: usize, d: usize) -> usize {
    if !(3 * d).is_multiple_of(NR) {
        return 1;
    }
    let mut g = heads;
    while g > 1 {
        if heads.is_multiple_of(g) && patches * (heads / g) >= MIN_TASKS {
            return g;
        }
        g -= 1;
    }
    1
}

/// Per-worker i8 scratch bytes with int8 qkv weights for `c` channels
/// (and, when `int8_core`, the packed keys and values of `heads` heads of
/// patches of at most `p` points).
pub const fn scratch_i8_len(c: usize, heads: usize, p: usize, int8_core: bool) -> usize {
    let gemm = gemm_i8_scratch_len(c);
    let core = if int8_core { attn_i8::scratch_bytes(p, c / heads) } else { 0 };
    if core > gemm {
        core
    } else {
        gemm
    }
}

/// Optional LayerNorm applied to each gathered row (pre-norm blocks).
pub type RowNorm<'a> = Option<(&'a [f32], &'a [f32])>;

/// Attention of `x` (`n x C`, input order) along `order` (sorted position ->
/// point) with patch size `patch`; writes `out` (`n x C`, input order).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    exec: &dyn Executor,
    x: &[f32],
    n: usize,
    norm: RowNorm<'_>,
    order: &[u32],
    patch: usize,
    w: &AttentionWeights<'_>,
    out: &mut [f32],
    scratch: &PerWorker<'_, f32>,
    iscratch: &PerWorker<'_, i8>,
) -> Result<()> {
    attention_with_group(exec, x, n, norm, order, patch, w, out, scratch, iscratch, None)
}

/// [`attention`] with `group` heads per task (`None` = [`head_group`]); for
/// benchmarks and tests: every grouping gives the same bits, only the time
/// differs. A group that does not divide the heads is an error.
#[allow(clippy::too_many_arguments)]
pub fn attention_with_group(
    exec: &dyn Executor,
    x: &[f32],
    n: usize,
    norm: RowNorm<'_>,
    order: &[u32],
    patch: usize,
    w: &AttentionWeights<'_>,
    out: &mut [f32],
    scratch: &PerWorker<'_, f32>,
    iscratch: &PerWorker<'_, i8>,
    group: Option<usize>,
) -> Result<()> {
    let (c, heads) = (w.channels, w.heads);
    if heads == 0 || c == 0 || !c.is_multiple_of(heads) || patch == 0 {
        return Err(Error::BadConfig { field: "attention", reason: "channels must be a positive multiple of heads" });
    }
    let g = group.unwrap_or(head_group(patch_count(n, patch), heads, c / heads));
    if g == 0 || !heads.is_multiple_of(g) {
        return Err(Error::BadConfig { field: "attention.group", reason: "must divide the heads" });
    }
    let pl = patch.min(n.max(1));
    let int8_core = w.core == Core::Int8;
    let need = scratch_len(c, heads, pl, int8_core);
    let core_i8 = if int8_core { attn_i8::scratch_bytes(pl, c / heads) } else { 0 };
    let (w_got, w_need, i_need) = match w.qkv {
        QkvData::F32(p) => (p.len(), qkv_packed_len(c, heads), core_i8),
        QkvData::F16(p) => (p.len(), qkv_packed_len(c, heads), core_i8),
        QkvData::I8 { q, scales } => {
            if scales.len() < 3 * c {
                return Err(Error::ShapeMismatch { what: "attention.qkv_scales", expected: 3 * c, got: scales.len() });
            }
            (q.len(), qkv_packed_i8_len(c, heads), scratch_i8_len(c, heads, pl, int8_core))
        }
    };
    for (what, got, want) in [
        ("attention.x", x.len(), n * c),
        ("attention.out", out.len(), n * c),
        ("attention.order", order.len(), n),
        ("attention.qkv", w_got, w_need),
        ("attention.scratch", scratch.stride(), need),
        ("attention.scratch_i8", iscratch.stride(), i_need),
    ] {
        if got < want {
            return Err(Error::ShapeMismatch { what, expected: want, got });
        }
    }
    if let Some(b) = w.qkv_bias {
        if b.len() < 3 * c {
            return Err(Error::ShapeMismatch { what: "attention.qkv_bias", expected: 3 * c, got: b.len() });
        }
    }
    // Each point's output row is written by the one task owning its sorted
    // position, so a repeated point would be written by two tasks at once.
    // `out` (overwritten below in full) marks the points seen.
    let seen = &mut out[..n];
    seen.fill(0.0);
    for &i in &order[..n] {
        match seen.get_mut(i as usize) {
            Some(s) if *s == 0.0 => *s = 1.0,
            _ => return Err(Error::BadConfig { field: "attention.order", reason: "not a permutation of the points" }),
        }
    }
    let shared = SharedMut::new(&mut out[..n * c]);
    let errors = kernels::TaskErrors::new();
    let patches = patch_count(n, patch);
    let groups = heads / g;
    let (scratch, iscratch) = (scratch.slots(), iscratch.slots());
    exec.run(patches * groups, &|task, worker| {
        let (t, h0) = (task / groups, task % groups * g);
        // SAFETY: the worker's scratch slots are used by this task only.
        let (s, is) = unsafe { (scratch.slot(worker), iscratch.slot(worker)) };
        if let Err(e) = patch_heads(x, n, norm, order, patch, w, t, h0..h0 + g, &shared, s, is) {
            errors.report(task, e);
        }
    });
    errors.into_result()
}

/// The packed `[3 D |hs| x C]` block of heads `hs` (f32 or f16 panels).
fn head_block<'w, E: kernels::PanelElem>(
    packed: &'w [E],
    hs: &core::ops::Range<usize>,
    d: usize,
    c: usize,
) -> kernels::PackedMatrix<'w, E> {
    let per = kernels::packed_len(3 * d, c);
    kernels::PackedMatrix { data: &packed[hs.start * per..hs.end * per], n: 3 * d * hs.len(), k: c }
}

/// The qkv rows of a patch from float weights `wh`: from the normalised
/// copy `xs` (`len x C`) when there is one, else gathering rows `rows` of `x`
/// inside the GEMM.
#[allow(clippy::too_many_arguments)]
fn qkv_float<E: kernels::PanelElem>(
    kern: &kernels::Kernels,
    len: usize,
    x: &[f32],
    rows: &[u32],
    xs: &[f32],
    wh: &kernels::PackedMatrix<'_, E>,
    qkv: &mut [f32],
    epi: Epilogue<'_>,
    gs: &mut [f32],
) -> Result<()> {
    let (c, ld) = (wh.k, wh.n);
    if xs.is_empty() {
        let a = MatA { data: x, ld: c, trans: false, rows: Some(rows) };
        gemm_ex(kern, Product { m: len, a, w: wh.panels(), epi, shape: Shape::Tall }, qkv, ld, gs)
    } else {
        kernels::gemm_on(kern, len, xs, c, wh, qkv, ld, epi, gs)
    }
}

/// Patch `t`, heads `hs`: q, k, v of the heads from one GEMM over the
/// patch's rows (`ld = 3 D |hs|` floats per row, head `hs.start + i` at
/// columns `3 D i ..`), then per head the score blocks.
#[allow(clippy::too_many_arguments)]
fn patch_heads(
    x: &[f32],
    n: usize,
    norm: RowNorm<'_>,
    order: &[u32],
    patch: usize,
    w: &AttentionWeights<'_>,
    t: usize,
    hs: core::ops::Range<usize>,
    out: &SharedMut<'_, f32>,
    s: &mut [f32],
    is: &mut [i8],
) -> Result<()> {
    let (c, heads) = (w.channels, w.heads);
    let d = c / heads;
    let ld = 3 * d * hs.len();
    let (start, len, lo, hi) = patch_span(n, patch, t);
    let mq = QUERY_BLOCK;
    let int8 = matches!(w.qkv, QkvData::I8 { .. });
    let (xs, s) = s.split_at_mut(if norm.is_some() || int8 { len * c } else { 0 });
    // qkv has NR floats of padding: the V panel view reads 16 lanes per row.
    let (qkv, s) = s.split_at_mut(len * ld + NR);
    let (qp, s) = s.split_at_mut(mq * d);
    let (st, s) = s.split_at_mut(len * mq);
    let (inv, s) = s.split_at_mut(mq);
    let (sums, gs) = s.split_at_mut(mq);
    let bias = w.qkv_bias.map(|b| &b[hs.start * 3 * d..hs.end * 3 * d]);
    let kern = kernels::kernels();
    let epi = Epilogue { bias, accumulate: false, c_rows: None, row_scale: None };
    if !xs.is_empty() {
        for (i, row) in xs.chunks_exact_mut(c).enumerate() {
            let p = order[start + i] as usize;
            row.copy_from_slice(&x[p * c..(p + 1) * c]);
        }
        if let Some((g, b)) = norm {
            super::norm::layer_norm_inplace(xs, c, g, b);
        }
    }
    match w.qkv {
        QkvData::I8 { q, scales } => {
            let per = kernels::packed_i8_len(3 * d, c);
            let sc = &scales[hs.start * 3 * d..hs.end * 3 * d];
            let wh = PackedI8 { data: &q[hs.start * per..hs.end * per], scales: sc, n: ld, k: c };
            let epi = EpilogueI8 { bias, accumulate: false };
            gemm_i8(len, xs, c, &wh, &mut qkv[..len * ld], ld, epi, is)?;
        }
        QkvData::F32(packed) => {
            let wh = head_block(packed, &hs, d, c);
            qkv_float(kern, len, x, &order[start..start + len], xs, &wh, &mut qkv[..len * ld], epi, gs)?;
        }
        QkvData::F16(packed) => {
            let wh = head_block(packed, &hs, d, c);
            qkv_float(kern, len, x, &order[start..start + len], xs, &wh, &mut qkv[..len * ld], epi, gs)?;
        }
    }
    if w.core == Core::Int8 {
        // The GEMM is done: its scratch (sized with the core words) is free.
        return int8_core(
            &qkv[..len * ld + NR],
            ld,
            d,
            c,
            lo,
            hi,
            &order[start..start + len],
            w.scale,
            hs,
            out,
            gs,
            is,
        );
    }
    for (i, h) in hs.enumerate() {
        let qkv_h = &qkv[i * 3 * d..];
        let mut q0 = lo;
        while q0 < hi {
            let m = mq.min(hi - q0);
            let mp = m.div_ceil(NR) * NR;
            kernels::pack_nk(&qkv_h[q0 * ld..], m, d, ld, &mut qp[..mp * d]);
            for v in qp[..mp * d].iter_mut() {
                *v *= w.scale;
            }
            let q_panels = Panels { data: &qp[..mp * d], n: mp, k: d, row_stride: NR, panel_stride: NR * d };
            let keys = MatA { data: &qkv_h[d..], ld, trans: false, rows: None };
            let p = Product { m: len, a: keys, w: q_panels, epi: Epilogue::default(), shape: Shape::Tall };
            gemm_ex(kern, p, &mut st[..len * mp], mp, gs)?;
            if !kernels::softmax::exp_shift_sum_cols(&mut st[..len * mp], len, mp, &mut sums[..mp]) {
                return Err(Error::ShapeMismatch { what: "attention.softmax", expected: mp, got: sums.len() });
            }
            for (r, &z) in inv[..m].iter_mut().zip(&sums[..m]) {
                *r = 1.0 / z;
            }
            // O [m x D] = P [m x len] V [len x D]: P(q, p) = st[p mp + q] read
            // in place, V rows as one 16-lane panel, rows scattered to the points.
            let p_t = MatA { data: &st[..len * mp], ld: mp, trans: true, rows: None };
            let v = Panels { data: &qkv_h[2 * d..], n: d, k: len, row_stride: ld, panel_stride: NR };
            let rows = &order[start + q0..start + q0 + m];
            let epi = Epilogue { bias: None, accumulate: false, c_rows: Some(rows), row_scale: Some(&inv[..m]) };
            // SAFETY: the view starts at column h D of `out`; this task alone
            // writes rows `rows` (its patch's output positions) at columns
            // h D .. h D + D (its heads), so concurrent tasks touch disjoint floats.
            unsafe {
                let base = out.as_ptr().add(h * d);
                let p = Product { m, a: p_t, w: v, epi, shape: Shape::Tall };
                kernels::gemm_ex_raw(kern, p, base, out.len() - h * d, c, gs)?;
            }
            q0 += m;
        }
    }
    Ok(())
}

/// [`Core::Int8`] for heads `hs` of one patch: q, k, v of head
/// `hs.start + i` at columns `3 D i ..` of `qkv` (`ld` floats per row, the
/// patch's rows in sorted order `rows`); queries `lo..hi` write their rows.
#[allow(clippy::too_many_arguments)]
fn int8_core(
    qkv: &[f32],
    ld: usize,
    d: usize,
    c: usize,
    lo: usize,
    hi: usize,
    rows: &[u32],
    scale: f32,
    hs: core::ops::Range<usize>,
    out: &SharedMut<'_, f32>,
    s: &mut [f32],
    is: &mut [i8],
) -> Result<()> {
    let len = rows.len();
    let kern = kernels::kernels();
    let (words, s) = s.split_at_mut(attn_i8::scratch_words(len, d));
    let ob = &mut s[..attn_i8::BLOCK * d];
    for (i, h) in hs.enumerate() {
        let qkv_h = &qkv[i * 3 * d..];
        let k = attn_i8::Rows { data: &qkv_h[d..], ld };
        let v = attn_i8::Rows { data: &qkv_h[2 * d..], ld };
        let mut kv = attn_i8::pack_kv(kern, k, v, len, d, is, words)?;
        let mut q0 = lo;
        while q0 < hi {
            let m = attn_i8::BLOCK.min(hi - q0);
            kv.attend_block(&qkv_h[q0 * ld..], ld, m, scale, &mut ob[..m * d])?;
            for (i, o) in ob[..m * d].chunks_exact(d).enumerate() {
                let p = rows[q0 + i] as usize;
                // SAFETY: this task alone writes row `p` (a point of its
                // patch's output positions) at columns h D .. h D + D (one of
                // its heads): concurrent tasks touch disjoint floats; `p < n`
                // (checked order).
                unsafe { out.part(p * c + h * d, d) }.copy_from_slice(o);
            }
            q0 += m;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{Serial, ThreadPool};
    use std::vec::Vec;

    /// Naive reference: for each sorted position, its owning patch per the
    /// rule, then per head a full softmax over that patch (f64).
    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        n: usize,
        c: usize,
        heads: usize,
        order: &[u32],
        p: usize,
        w: &[f32],
        b: &[f32],
        scale: f32,
    ) -> Vec<f32> {
        let d = c / heads;
        let qkv: Vec<f64> = (0..n)
            .flat_map(|i| {
                (0..3 * c)
                    .map(move |o| (0..c).map(|k| x[i * c + k] as f64 * w[o * c + k] as f64).sum::<f64>() + b[o] as f64)
            })
            .collect();
        let mut out = vec![0.0f32; n * c];
        for pos in 0..n {
            let (start, len) = if n <= p {
                (0, n)
            } else if pos < n / p * p {
                (pos / p * p, p)
            } else {
                (n - p, p)
            };
            let qi = order[pos] as usize;
            for h in 0..heads {
                let q: Vec<f64> = (0..d).map(|j| ((qkv[qi * 3 * c + h * d + j] as f32) * scale) as f64).collect();
                let scores: Vec<f64> = (start..start + len)
                    .map(|kp| {
                        let ki = order[kp] as usize;
                        (0..d).map(|j| q[j] * qkv[ki * 3 * c + c + h * d + j]).sum::<f64>()
                    })
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for j in 0..d {
                    let v: f64 = (start..start + len)
                        .zip(&e)
                        .map(|(kp, ev)| ev * qkv[order[kp] as usize * 3 * c + 2 * c + h * d + j])
                        .sum();
                    out[qi * c + h * d + j] = (v / z) as f32;
                }
            }
        }
        out
    }

    fn case(n: usize, c: usize, heads: usize, p: usize, threads: usize) -> (Vec<f32>, Vec<f32>) {
        case_p(n, c, heads, p, threads, false)
    }

    fn case_p(n: usize, c: usize, heads: usize, p: usize, threads: usize, int8: bool) -> (Vec<f32>, Vec<f32>) {
        case_g(n, c, heads, p, threads, int8, None, false, Core::F32)
    }

    /// One attention run (int8 qkv weights when `int8`, `group` heads per
    /// task, a LayerNorm on the rows when `norm`, the attention core
    /// `core`) and the f64 reference of the un-normed run.
    #[allow(clippy::too_many_arguments)]
    fn case_g(
        n: usize,
        c: usize,
        heads: usize,
        p: usize,
        threads: usize,
        int8: bool,
        group: Option<usize>,
        norm: bool,
        core: Core,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut seed = (n * 131 + c * 7 + p) as u64 | 1;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 40) % 2001) as f32 / 1000.0 - 1.0
        };
        let x: Vec<f32> = (0..n * c).map(|_| rnd()).collect();
        let w: Vec<f32> = (0..3 * c * c).map(|_| rnd() * 0.5).collect();
        let b: Vec<f32> = (0..3 * c).map(|_| rnd() * 0.1).collect();
        // A permutation: i -> (i * a + 3) mod n with gcd(a, n) = 1.
        let a = (1..n.max(2)).rev().find(|a| gcd(*a, n) == 1).unwrap_or(1);
        let order: Vec<u32> = (0..n).map(|i| ((i * a + 3) % n) as u32).collect();
        let scale = (1.0 / ((c / heads) as f64).sqrt()) as f32;
        let mut pw = vec![0.0; qkv_packed_len(c, heads)];
        let mut pb = vec![0.0; 3 * c];
        pack_qkv(&w, Some(&b), c, heads, &mut pw, Some(&mut pb));
        let (mut q, mut qs) = (vec![0i8; 3 * c * c], vec![0.0f32; 3 * c]);
        kernels::quantize_rows(3 * c, &w, c, c, &mut q, c, &mut qs).unwrap();
        let (mut pq, mut pqs) = (vec![0i8; qkv_packed_i8_len(c, heads)], vec![0.0f32; 3 * c]);
        let mut tmp = vec![0i8; 3 * c * c / heads];
        pack_qkv_i8(&q, &qs, c, heads, &mut pq, &mut pqs, &mut tmp).unwrap();
        let data = if int8 { QkvData::I8 { q: &pq, scales: &pqs } } else { QkvData::F32(&pw) };
        let aw = AttentionWeights { qkv: data, qkv_bias: Some(&pb), channels: c, heads, scale, core };
        let int8_core = core == Core::Int8;
        let len = scratch_len(c, heads, p.min(n), int8_core);
        let mut sbuf = vec![0.0; len * threads];
        let scratch = PerWorker::new(&mut sbuf, threads);
        let mut ibuf = vec![0i8; scratch_i8_len(c, heads, p.min(n), int8_core) * threads];
        let iscratch = PerWorker::new(&mut ibuf, threads);
        let mut out = vec![f32::NAN; n * c];
        let (gamma, beta): (Vec<f32>, Vec<f32>) = (0..c).map(|i| (1.0 + 0.01 * i as f32, 0.02 * i as f32)).unzip();
        let rn = if norm { Some((&gamma[..], &beta[..])) } else { None };
        if threads == 1 {
            attention_with_group(&Serial, &x, n, rn, &order, p, &aw, &mut out, &scratch, &iscratch, group).unwrap();
        } else {
            let pool = ThreadPool::new(threads).unwrap();
            attention_with_group(&pool, &x, n, rn, &order, p, &aw, &mut out, &scratch, &iscratch, group).unwrap();
        }
        (out, naive(&x, n, c, heads, &order, p, &w, &b, scale))
    }

    fn gcd(a: usize, b: usize) -> usize {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }

    #[test]
    fn patch_rule() {
        assert_eq!(patch_count(5, 8), 1);
        assert_eq!(patch_span(5, 8, 0), (0, 5, 0, 5));
        assert_eq!(patch_count(16, 8), 2);
        assert_eq!(patch_span(16, 8, 1), (8, 8, 0, 8));
        assert_eq!(patch_count(19, 8), 3);
        assert_eq!(patch_span(19, 8, 2), (11, 8, 5, 8));
    }

    #[test]
    fn matches_naive_per_patch() {
        for &(n, c, heads, p) in &[
            (30, 16, 2, 64),
            (64, 32, 2, 64),
            (128, 32, 2, 64),
            (200, 16, 1, 64),
            (203, 48, 3, 64),
            (150, 64, 4, 20),
            (77, 8, 1, 7),
        ] {
            let (got, want) = case(n, c, heads, p, 1);
            let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0.0, f32::max);
            assert!(err < 2e-5, "n {n} c {c} h {heads} p {p}: err {err}");
        }
    }

    #[test]
    fn thread_count_does_not_change_bits() {
        let (a, _) = case(203, 32, 2, 48, 1);
        let (b, _) = case(203, 32, 2, 48, 3);
        assert_eq!(a, b);
        let (a, _) = case_p(203, 32, 2, 48, 1, true);
        let (b, _) = case_p(203, 32, 2, 48, 3, true);
        assert_eq!(a, b);
    }

    /// SQNR (dB) of `got` against `want`.
    fn sqnr(got: &[f32], want: &[f32]) -> f64 {
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (g, w) in got.iter().zip(want) {
            num += (*g as f64 - *w as f64).powi(2);
            den += (*w as f64).powi(2);
        }
        10.0 * (den / num).log10()
    }

    #[test]
    fn int8_core_is_close_to_the_f64_reference() {
        // Every patch rule (one patch, full patches, an overlapping last
        // one), head widths 8 and 16, int8 and f32 qkv weights.
        for &(n, c, heads, p) in &[(30, 16, 1, 64), (128, 32, 2, 64), (203, 48, 3, 64), (150, 64, 4, 20), (77, 8, 1, 7)]
        {
            for int8 in [false, true] {
                let (got, want) = case_g(n, c, heads, p, 1, int8, None, false, Core::Int8);
                let db = sqnr(&got, &want);
                assert!(db > 30.0, "n {n} c {c} h {heads} p {p} int8 {int8}: SQNR {db:.1} dB");
                let (f32_core, _) = case_g(n, c, heads, p, 1, int8, None, false, Core::F32);
                assert!(got != f32_core, "the int8 core ran");
            }
        }
    }

    #[test]
    fn int8_core_bits_do_not_depend_on_threads_or_grouping() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (base, _) = case_g(203, 64, 4, 48, 1, true, Some(1), true, Core::Int8);
        for (threads, g) in [(1, 4), (2, 1), (3, 2), (2, 4)] {
            let (got, _) = case_g(203, 64, 4, 48, threads, true, Some(g), true, Core::Int8);
            assert_eq!(bits(&got), bits(&base), "threads {threads} group {g}");
        }
    }

    #[test]
    fn head_groups_follow_the_task_count() {
        // ours-m levels: 45 patches x 2 heads; 4 x 16; 1 x 16.
        assert_eq!(head_group(45, 2, 16), 2);
        assert_eq!(head_group(4, 16, 16), 8);
        assert_eq!(head_group(1, 16, 16), 2);
        assert_eq!(head_group(3, 2, 16), 1);
        // 3 D not a whole number of panels: one head per task.
        assert_eq!(head_group(100, 4, 8), 1);
    }

    #[test]
    fn head_grouping_never_changes_a_bit() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for int8 in [false, true] {
            for norm in [false, true] {
                let (base, _) = case_g(203, 64, 4, 48, 1, int8, Some(1), norm, Core::F32);
                for g in [2, 4] {
                    let (got, _) = case_g(203, 64, 4, 48, 2, int8, Some(g), norm, Core::F32);
                    assert_eq!(bits(&got), bits(&base), "int8 {int8} norm {norm} group {g}");
                }
            }
        }
        let (c, heads) = (64, 4);
        let aw = AttentionWeights {
            qkv: QkvData::F32(&[]),
            qkv_bias: None,
            channels: c,
            heads,
            scale: 1.0,
            core: Core::F32,
        };
        let mut sbuf = vec![0.0; scratch_len(c, heads, 8, false)];
        let scratch = PerWorker::new(&mut sbuf, 1);
        let iscratch = PerWorker::new(&mut [], 1);
        let mut out = vec![0.0; 8 * c];
        let order: Vec<u32> = (0..8).collect();
        let r = attention_with_group(
            &Serial,
            &[0.0; 8 * 64],
            8,
            None,
            &order,
            8,
            &aw,
            &mut out,
            &scratch,
            &iscratch,
            Some(3),
        );
        assert!(
            matches!(r, Err(Error::BadConfig { field: "attention.group", .. })),
            "a group that does not divide the heads is refused: {r:?}"
        );
    }

    #[test]
    fn an_order_that_repeats_a_point_or_a_short_bias_is_refused() {
        // With a repeated point two patch tasks would write one output row
        // at once (a data race on the pool); both are refused before any task.
        let (n, c, heads, p) = (4usize, 16usize, 1usize, 2usize);
        let w = vec![0.01f32; 3 * c * c];
        let mut pw = vec![0.0; qkv_packed_len(c, heads)];
        pack_qkv(&w, None, c, heads, &mut pw, None);
        let bias = vec![0.0f32; 3 * c];
        let mut sbuf = vec![0.0; scratch_len(c, heads, p, false) * 2];
        let scratch = PerWorker::new(&mut sbuf, 2);
        let iscratch = PerWorker::new(&mut [], 2);
        let pool = ThreadPool::new(2).unwrap();
        let x = vec![0.5f32; n * c];
        let run = |order: &[u32], b: &[f32]| {
            let aw = AttentionWeights {
                qkv: QkvData::F32(&pw),
                qkv_bias: Some(b),
                channels: c,
                heads,
                scale: 0.25,
                core: Core::F32,
            };
            let mut out = vec![0.0f32; n * c];
            attention(&pool, &x, n, None, order, p, &aw, &mut out, &scratch, &iscratch)
        };
        for order in [[0u32, 1, 0, 1], [0, 1, 2, 2], [0, 1, 2, 4]] {
            let r = run(&order, &bias);
            assert!(matches!(r, Err(Error::BadConfig { field: "attention.order", .. })), "{order:?}: {r:?}");
        }
        let r = run(&[3, 1, 2, 0], &bias[..3 * c - 1]);
        assert!(matches!(r, Err(Error::ShapeMismatch { what: "attention.qkv_bias", .. })), "{r:?}");
        assert!(run(&[3, 1, 2, 0], &bias).is_ok());
    }

    #[test]
    fn int8_qkv_approximates_the_reference() {
        for &(n, c, heads, p) in &[(64, 32, 2, 64), (203, 48, 3, 64), (150, 64, 4, 20), (77, 8, 1, 7)] {
            let (got, want) = case_p(n, c, heads, p, 1, true);
            let (mut e2, mut s2) = (0.0f64, 0.0f64);
            for (g, w) in got.iter().zip(&want) {
                e2 += ((g - w) as f64).powi(2);
                s2 += (*w as f64).powi(2);
            }
            let sqnr = 10.0 * (s2 / e2.max(1e-30)).log10();
            assert!(sqnr > 25.0, "n {n} c {c} h {heads} p {p}: SQNR {sqnr:.1} dB");
        }
    }
}
