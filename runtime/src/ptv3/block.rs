//! One PTv3 transformer block (ptv3.md, "Block"), pre- or post-norm:
//!
//! ```text
//! x = x + LN_cpe(Linear_cpe(SubMConv3x3x3_cpe(x)))
//! x = x + Proj(Attention(LN1(x)))        (post-norm: x = LN1(x + Proj(Attention(x))))
//! x = x + FC2(GELU(FC1(LN2(x))))         (post-norm: x = LN2(x + FC2(GELU(FC1(x)))))
//! ```
//!
//! `x` is updated in place; `y` (`n x C`) holds the conv and attention
//! outputs; `conv_in` (`n x C`, when given) is the cpe convolution's input
//! instead of `x`; everything else is per-worker scratch
//! ([`scratch_len`], and [`scratch_i8_len`] bytes for int8 layers). Every
//! matrix product goes through `nn::linear::gemm_any`, so a layer runs on
//! the GEMM of its stored precision.

use super::layout::{BlockW, LowSpan};
use super::timing::{Op, Timer};
use crate::error::Result;
use crate::kernels::{gemm_i8_scratch_len, gemm_scratch_len, Executor, PerWorker, RowsF32, SharedMut};
use crate::nn::activation::gelu_inplace;
use crate::nn::attention::{self, AttentionWeights, Core, QkvData};
use crate::nn::linear::{gemm_any, par_rows, GemmScratch, Scratch, ROWS};
use crate::nn::norm::layer_norm_inplace;
use crate::sparse::kernel_map::Neighbors;
use crate::sparse::subm_conv;

/// What every block of a forward pass shares.
pub(crate) struct Ctx<'r> {
    pub exec: &'r dyn Executor,
    /// The f32 weight region.
    pub w: &'r [f32],
    /// The int8 weight region (empty in f32).
    pub wi: &'r [i8],
    pub fs: &'r PerWorker<'r, f32>,
    pub is: &'r PerWorker<'r, i8>,
    pub us: &'r PerWorker<'r, u32>,
    pub pre_norm: bool,
    /// The attention core in int8 ([`super::Precision::Int8Attention`]).
    pub int8_core: bool,
}

impl<'r> Ctx<'r> {
    /// The convolutions' per-worker scratch (f32, i8, u32).
    pub fn conv_scratch(&self) -> subm_conv::Scratch<'r, 'r> {
        subm_conv::Scratch { f32s: self.fs, i8s: self.is, u32s: self.us }
    }

    /// The linear layers' and the attention's per-worker scratch (f32, i8).
    pub fn layer_scratch(&self) -> Scratch<'r, 'r> {
        Scratch { f32s: self.fs, i8s: self.is }
    }
}

/// Per-worker f32 scratch of a block with `c` channels, `heads`, MLP width
/// `hidden` and at most `p` points per patch (`int8`: int8 cpe conv;
/// `int8_core`: the int8 attention core).
pub(crate) const fn scratch_len(c: usize, heads: usize, hidden: usize, p: usize, int8: bool, int8_core: bool) -> usize {
    let conv = if int8 { subm_conv::scratch_f32_int8(3, c, c) } else { subm_conv::scratch_f32(3, c, c) };
    let cpe = ROWS * c + gemm_scratch_len(c);
    let attn = attention::scratch_len(c, heads, p, int8_core);
    let mlp = ROWS * c + ROWS * hidden + gemm_scratch_len(if hidden > c { hidden } else { c });
    max(max(conv, cpe), max(attn, mlp))
}

/// Per-worker i8 scratch bytes of an int8 block (`emb` = the `emb_proj`
/// input width, 0 without one; `p` points per patch at most).
pub(crate) const fn scratch_i8_len(
    c: usize,
    heads: usize,
    hidden: usize,
    emb: usize,
    p: usize,
    int8_core: bool,
) -> usize {
    let conv = subm_conv::scratch_i8(3, c);
    let lin = gemm_i8_scratch_len(max(max(c, hidden), emb));
    max(max(conv, lin), attention::scratch_i8_len(c, heads, p, int8_core))
}

const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// `rows[i] += e` for every `e.len()`-wide row.
fn add_to_rows(rows: &mut [f32], e: &[f32]) {
    for row in rows.chunks_exact_mut(e.len()) {
        for (v, d) in row.iter_mut().zip(e) {
            *v += *d;
        }
    }
}

/// One block's inputs and buffers for [`run`] (C = the block's channels).
pub(crate) struct BlockIo<'b> {
    /// Features `n x C`, updated in place.
    pub x: &'b mut [f32],
    /// The conv and attention outputs (`n x C`).
    pub y: &'b mut [f32],
    /// The cpe convolution's input (`n x C`) instead of `x`: the skip
    /// branch in Pointcept's first decoder block; `None` elsewhere.
    pub conv_in: Option<&'b mut [f32]>,
    /// Stage II's `emb_proj(SiLU(emb))` (C values), first added to every row
    /// of `x` and of the convolution's input (docs/model-format.md).
    pub emb: Option<&'b [f32]>,
    /// Points.
    pub n: usize,
    /// The level's neighbours (kernel map).
    pub nb: &'b dyn Neighbors,
    /// Argsort of the block's serialization order (`n`).
    pub order: &'b [u32],
    /// The int8 cpe convolution's input quantized once per row (`n x C`
    /// bytes, `n` scales; unused in f32).
    pub conv_q: (&'b mut [i8], &'b mut [f32]),
}

/// Runs block `b` on `io.x` (see [`BlockIo`] for the buffers).
pub(crate) fn run(ctx: &Ctx<'_>, b: &BlockW, io: BlockIo<'_>, timer: &mut Timer) -> Result<()> {
    let BlockIo { x, y, conv_in, emb, n, nb, order, conv_q } = io;
    let (w, wi) = (ctx.w, ctx.wi);
    let c = b.channels;
    let (x, y) = (&mut x[..n * c], &mut y[..n * c]);
    let mut conv_in = conv_in.map(|h| &mut h[..n * c]);
    if let Some(e) = emb {
        add_to_rows(x, &e[..c]);
        if let Some(h) = conv_in.as_deref_mut() {
            add_to_rows(h, &e[..c]);
        }
    }
    // 1. Conditional positional encoding.
    let conv = super::views::conv_weights(w, wi, &b.cpe_conv);
    let conv_in: &[f32] = match conv_in {
        Some(h) => h,
        None => x,
    };
    let (cq, cqs) = conv_q;
    let pre = subm_conv::Prequantized { q: cq, scales: cqs };
    subm_conv::subm_conv_prequantized(conv_in, pre, nb, &conv, y, ctx.exec, ctx.conv_scratch())?;
    timer.lap(Op::Conv);
    let cpe = super::views::linear(w, wi, &b.cpe_lin);
    let (lnw, lnb) = (b.cpe_ln.a.of(w), b.cpe_ln.b.of(w));
    {
        let xs = SharedMut::new(x);
        let y: &[f32] = y;
        let (fss, iss) = (ctx.fs.slots(), ctx.is.slots());
        par_rows(ctx.exec, n, ROWS, &|r0, m, worker| {
            // SAFETY: rows r0..r0+m belong to this task; own scratch slots.
            let (xr, s, is) = unsafe { (xs.part(r0 * c, m * c), fss.slot(worker), iss.slot(worker)) };
            let (t, gs) = s.split_at_mut(ROWS * c);
            let t = &mut t[..m * c];
            gemm_any(
                RowsF32 { m, a: &y[r0 * c..(r0 + m) * c], lda: c },
                &cpe,
                t,
                c,
                false,
                &mut GemmScratch { f32s: gs, i8s: is },
            )?;
            layer_norm_inplace(t, c, lnw, lnb);
            for (d, v) in xr.iter_mut().zip(t.iter()) {
                *d += *v;
            }
            Ok(())
        })?;
    }
    timer.lap(Op::CpeLinear);
    // 2. Serialized attention.
    let (n1w, n1b) = (b.norm1.a.of(w), b.norm1.b.of(w));
    let qkv = match b.qkv.q {
        Some(LowSpan::I8(q)) => QkvData::I8 { q: q.of(wi), scales: b.qkv.w.of(w) },
        Some(LowSpan::F16(h)) => QkvData::F16(super::views::halves(wi, &h)),
        None => QkvData::F32(b.qkv.w.of(w)),
    };
    let core = if ctx.int8_core { Core::Int8 } else { Core::F32 };
    let aw =
        AttentionWeights { qkv, qkv_bias: b.qkv.b.map(|s| s.of(w)), channels: c, heads: b.heads, scale: b.scale, core };
    let norm = if ctx.pre_norm { Some((n1w, n1b)) } else { None };
    let input = attention::AttentionInput { x, n, norm, order, patch: b.patch };
    attention::attention(ctx.exec, input, &aw, y, ctx.layer_scratch())?;
    let proj = super::views::linear(w, wi, &b.proj);
    {
        let xs = SharedMut::new(&mut *x);
        let y: &[f32] = y;
        let pre = ctx.pre_norm;
        let (fss, iss) = (ctx.fs.slots(), ctx.is.slots());
        par_rows(ctx.exec, n, ROWS, &|r0, m, worker| {
            // SAFETY: rows r0..r0+m belong to this task; own scratch slots.
            let (xr, s, is) = unsafe { (xs.part(r0 * c, m * c), fss.slot(worker), iss.slot(worker)) };
            gemm_any(
                RowsF32 { m, a: &y[r0 * c..(r0 + m) * c], lda: c },
                &proj,
                xr,
                c,
                true,
                &mut GemmScratch { f32s: s, i8s: is },
            )?;
            if !pre {
                layer_norm_inplace(xr, c, n1w, n1b);
            }
            Ok(())
        })?;
    }
    timer.lap(Op::Attention);
    // 3. MLP.
    let (n2w, n2b) = (b.norm2.a.of(w), b.norm2.b.of(w));
    let fc1 = super::views::linear(w, wi, &b.fc1);
    let fc2 = super::views::linear(w, wi, &b.fc2);
    let hidden = b.fc1.out;
    let xs = SharedMut::new(x);
    let pre = ctx.pre_norm;
    let (fss, iss) = (ctx.fs.slots(), ctx.is.slots());
    let r = par_rows(ctx.exec, n, ROWS, &|r0, m, worker| {
        // SAFETY: rows r0..r0+m belong to this task; own scratch slots.
        let (xr, s, is) = unsafe { (xs.part(r0 * c, m * c), fss.slot(worker), iss.slot(worker)) };
        let (h, s) = s.split_at_mut(ROWS * c);
        let (hid, gs) = s.split_at_mut(ROWS * hidden);
        let (h, hid) = (&mut h[..m * c], &mut hid[..m * hidden]);
        h.copy_from_slice(xr);
        if pre {
            layer_norm_inplace(h, c, n2w, n2b);
        }
        let mut gs = GemmScratch { f32s: gs, i8s: is };
        gemm_any(RowsF32 { m, a: h, lda: c }, &fc1, hid, hidden, false, &mut gs)?;
        gelu_inplace(hid);
        gemm_any(RowsF32 { m, a: hid, lda: hidden }, &fc2, xr, c, true, &mut gs)?;
        if !pre {
            layer_norm_inplace(xr, c, n2w, n2b);
        }
        Ok(())
    });
    timer.lap(Op::Mlp);
    r
}
