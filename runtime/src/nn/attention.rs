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

use super::linear::Scratch;
use crate::error::{Error, Result};
use crate::kernels::{
    self, attn_i8, gemm_ex, gemm_i8, gemm_i8_scratch_len, gemm_scratch_len, Epilogue, EpilogueI8, Executor, MatA,
    PackedI8, Panels, Product, RowsF32, Shape, SharedMut, NR,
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

/// The rows attention reads: `x` (`n x C`, input order), an optional
/// LayerNorm of each gathered row, the serialized `order` (sorted position
/// -> point, `n` entries) and the patch size `patch` (points).
#[derive(Clone, Copy, Debug)]
pub struct AttentionInput<'a> {
    /// Input rows, `n x C` floats in input order.
    pub x: &'a [f32],
    /// Points.
    pub n: usize,
    /// LayerNorm applied to each gathered row (pre-norm blocks), if any.
    pub norm: RowNorm<'a>,
    /// Sorted position -> point (`n` entries, a permutation).
    pub order: &'a [u32],
    /// Points per patch.
    pub patch: usize,
}

/// Attention of `input` (see [`AttentionInput`]); writes `out` (`n x C`,
/// input order). Scratch per worker: [`scratch_len`] floats and
/// [`scratch_i8_len`] bytes (the bytes may be empty for f32 qkv weights
/// with the f32 core).
pub fn attention(
    exec: &dyn Executor,
    input: AttentionInput<'_>,
    w: &AttentionWeights<'_>,
    out: &mut [f32],
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    attention_with_group(exec, input, w, out, scratch, None)
}

/// [`attention`] with `group` heads per task (`None` = [`head_group`]); for
/// benchmarks and tests: every grouping gives the same bits, only the time
/// differs. A group that does not divide the heads is an error.
pub fn attention_with_group(
    exec: &dyn Executor,
    input: AttentionInput<'_>,
    w: &AttentionWeights<'_>,
    out: &mut [f32],
    scratch: Scratch<'_, '_>,
    group: Option<usize>,
) -> Result<()> {
    let AttentionInput { x, n, order, patch, .. } = input;
    let Scratch { f32s: scratch, i8s: iscratch } = scratch;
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
        if let Err(e) = patch_heads(&input, w, t, h0..h0 + g, &shared, s, is) {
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

/// A patch's input rows: its `rows.len()` points `rows` (sorted order) of
/// `x` (`n x C`), or their gathered (normalised) copy `xs` (`len x C`) when
/// it is not empty.
#[derive(Clone, Copy)]
struct PatchRows<'a> {
    x: &'a [f32],
    rows: &'a [u32],
    xs: &'a [f32],
}

/// The qkv rows of a patch from float weights `wh`: from the normalised
/// copy `xs` when there is one, else gathering rows `rows` of `x` inside
/// the GEMM.
fn qkv_float<E: kernels::PanelElem>(
    kern: &kernels::Kernels,
    src: PatchRows<'_>,
    wh: &kernels::PackedMatrix<'_, E>,
    qkv: &mut [f32],
    epi: Epilogue<'_>,
    gs: &mut [f32],
) -> Result<()> {
    let PatchRows { x, rows, xs } = src;
    let (c, ld, len) = (wh.k, wh.n, rows.len());
    if xs.is_empty() {
        let a = MatA { data: x, ld: c, trans: false, rows: Some(rows) };
        gemm_ex(kern, Product { m: len, a, w: wh.panels(), epi, shape: Shape::Tall }, qkv, ld, gs)
    } else {
        kernels::gemm_on(kern, RowsF32 { m: len, a: xs, lda: c }, wh, qkv, ld, epi, gs)
    }
}

/// Patch `t`, heads `hs`: q, k, v of the heads from one GEMM over the
/// patch's rows (`ld = 3 D |hs|` floats per row, head `hs.start + i` at
/// columns `3 D i ..`), then per head the score blocks.
fn patch_heads(
    input: &AttentionInput<'_>,
    w: &AttentionWeights<'_>,
    t: usize,
    hs: core::ops::Range<usize>,
    out: &SharedMut<'_, f32>,
    s: &mut [f32],
    is: &mut [i8],
) -> Result<()> {
    let AttentionInput { x, n, norm, order, patch } = *input;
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
            gemm_i8(RowsF32 { m: len, a: xs, lda: c }, &wh, &mut qkv[..len * ld], ld, epi, is)?;
        }
        QkvData::F32(packed) => {
            let wh = head_block(packed, &hs, d, c);
            let src = PatchRows { x, rows: &order[start..start + len], xs };
            qkv_float(kern, src, &wh, &mut qkv[..len * ld], epi, gs)?;
        }
        QkvData::F16(packed) => {
            let wh = head_block(packed, &hs, d, c);
            let src = PatchRows { x, rows: &order[start..start + len], xs };
            qkv_float(kern, src, &wh, &mut qkv[..len * ld], epi, gs)?;
        }
    }
    if w.core == Core::Int8 {
        // The GEMM is done: its scratch (sized with the core words) is free.
        let heads_qkv = HeadsQkv { qkv: &qkv[..len * ld + NR], ld, d, c, rows: &order[start..start + len], hs };
        return int8_core(&heads_qkv, lo..hi, w.scale, out, gs, is);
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

/// The q, k, v rows of heads `hs` of one patch: head `hs.start + i` at
/// columns `3 D i ..` of `qkv` (`ld` floats per row, head width `d`, `c`
/// channels of the output), the patch's points in sorted order `rows`.
struct HeadsQkv<'a> {
    qkv: &'a [f32],
    ld: usize,
    d: usize,
    c: usize,
    rows: &'a [u32],
    hs: core::ops::Range<usize>,
}

/// [`Core::Int8`] for the heads of `heads_qkv`; queries `queries` (patch
/// positions) write their output rows.
fn int8_core(
    heads_qkv: &HeadsQkv<'_>,
    queries: core::ops::Range<usize>,
    scale: f32,
    out: &SharedMut<'_, f32>,
    s: &mut [f32],
    is: &mut [i8],
) -> Result<()> {
    let HeadsQkv { qkv, ld, d, c, rows, ref hs } = *heads_qkv;
    let (lo, hi) = (queries.start, queries.end);
    let len = rows.len();
    let kern = kernels::kernels();
    let (words, s) = s.split_at_mut(attn_i8::scratch_words(len, d));
    let ob = &mut s[..attn_i8::BLOCK * d];
    for (i, h) in hs.clone().enumerate() {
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
#[path = "attention_tests.rs"]
mod tests;
