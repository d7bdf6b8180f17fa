//! Submanifold sparse convolution (spconv `SubMConv3d`, kernels 1, 3, 5...).
//!
//! `out[p] = sum over offsets o (in row-major kernel order) of W_o in[p + d_o]
//! (neighbours that exist) + bias` (bias last), with the offset convention of
//! [`super::kernel_map`]. Streamed over chunks of [`ROWS`] output points, one
//! task per chunk, so scratch is bounded whatever the kernel size:
//! * per-offset path: for each offset, one GEMM with `W_o` that gathers the
//!   existing neighbours' rows and scatter-adds into the chunk's rows (row
//!   index lists, no copies; the centre offset multiplies the chunk's rows);
//! * im2col path (small `k^3 C_in`, e.g. the 125-offset stem on 2 channels):
//!   gather all offsets of a point into one zero-filled row, one GEMM.
//!
//! Int8 weights ([`ConvData::I8`], per-output-channel scales over the whole
//! `[out, k, k, k, in]` tensor) always take the per-offset path on the int8
//! GEMM: each gathered neighbour row is quantized with its own scale (an
//! im2col row would share one scale across all `k^3` neighbours, which cost
//! about 1 % final label agreement on the tiny model), the products land in
//! a per-worker block and are then written (centre offset) or added (the
//! others, in the same order) to the scattered output rows, which is
//! exactly what an accumulating epilogue would compute.
//!
//! Points are visited in the neighbour provider's preferred order (e.g.
//! lexicographic for [`super::kernel_map::LexNeighbors`]), output rows
//! scattered by the GEMM. Each output row depends only on its own inputs
//! (centre offset first as a write, then the others in kernel order), so
//! results are identical for any chunking, order and thread count.

use super::kernel_map::{Neighbors, NONE};
use crate::error::{Error, Result};
use crate::kernels::{
    self, gemm_i8, gemm_i8_scratch_len, gemm_scratch_len, Epilogue, EpilogueI8, Executor, MatA, PackedI8, PackedMatrix,
    PerWorker, Product, RowsF32, RowsI8, Shape, SharedMut,
};

/// Output points per task.
pub const ROWS: usize = 256;

/// How a checkpoint stores a conv weight.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ConvLayout {
    /// spconv 2.x: `[out, k, k, k, in]`.
    Spconv2,
    /// spconv 1.x: `[k, k, k, in, out]`.
    Spconv1,
}

/// Whether a `(k, c_in)` convolution takes the im2col path.
pub const fn uses_im2col(k: usize, cin: usize) -> bool {
    k * k * k * cin <= 512
}

/// Elements (f32 or f16) of a packed conv weight.
pub const fn packed_len(k: usize, cin: usize, cout: usize) -> usize {
    let k3 = k * k * k;
    if uses_im2col(k, cin) {
        kernels::packed_len(cout, k3 * cin)
    } else {
        k3 * kernels::packed_len(cout, cin)
    }
}

/// Packs a conv weight `src` (layout `layout`) into `out` ([`packed_len`]
/// f32, or f16 rounded to nearest even).
pub fn pack<E: kernels::PanelElem>(src: &[f32], layout: ConvLayout, k: usize, cin: usize, cout: usize, out: &mut [E]) {
    let k3 = k * k * k;
    if uses_im2col(k, cin) {
        match layout {
            ConvLayout::Spconv2 => kernels::pack_nk(src, cout, k3 * cin, k3 * cin, out),
            ConvLayout::Spconv1 => kernels::pack_kn(src, k3 * cin, cout, cout, out),
        }
        return;
    }
    let per = kernels::packed_len(cout, cin);
    for (o, dst) in out.chunks_exact_mut(per).take(k3).enumerate() {
        match layout {
            ConvLayout::Spconv2 => kernels::pack_nk(&src[o * cin..], cout, cin, k3 * cin, dst),
            ConvLayout::Spconv1 => kernels::pack_kn(&src[o * cin * cout..], cin, cout, cout, dst),
        }
    }
}

/// Bytes of a packed int8 conv weight ([`pack_i8`]).
pub const fn packed_i8_len(k: usize, cin: usize, cout: usize) -> usize {
    k * k * k * kernels::packed_i8_len(cout, cin)
}

/// Packs an int8 conv weight `q` (spconv 2 layout `[out, k, k, k, in]`,
/// row-major, values in `[-127, 127]`; its per-output-channel scales apply
/// to every offset) into `out` ([`packed_i8_len`] bytes): one `[cout x cin]`
/// matrix per offset.
pub fn pack_i8(q: &[i8], k: usize, cin: usize, cout: usize, out: &mut [i8]) -> Result<()> {
    let k3 = k * k * k;
    if out.len() < packed_i8_len(k, cin, cout) {
        return Err(Error::ShapeMismatch {
            what: "subm_conv.packed_i8",
            expected: packed_i8_len(k, cin, cout),
            got: out.len(),
        });
    }
    let per = kernels::packed_i8_len(cout, cin);
    for (o, dst) in out.chunks_exact_mut(per).take(k3).enumerate() {
        kernels::pack_weights_i8(q.get(o * cin..).unwrap_or(&[]), cout, cin, k3 * cin, dst)?;
    }
    Ok(())
}

/// A packed conv weight in any weight precision.
#[derive(Clone, Copy, Debug)]
pub enum ConvData<'a> {
    /// [`packed_len`] floats from [`pack`].
    F32(&'a [f32]),
    /// [`packed_len`] halves from [`pack`] (widened by the GEMM tiles).
    F16(&'a [half::f16]),
    /// [`packed_i8_len`] bytes from [`pack_i8`] and `cout` scales.
    I8 {
        /// Packed int8 matrices.
        q: &'a [i8],
        /// Per-output-channel scales.
        scales: &'a [f32],
    },
}

/// A packed convolution.
#[derive(Clone, Copy, Debug)]
pub struct ConvWeights<'a> {
    /// The packed weight.
    pub packed: ConvData<'a>,
    /// `cout` floats, or none.
    pub bias: Option<&'a [f32]>,
    /// Kernel size.
    pub k: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

/// Output width from which the per-offset path copies the gathered rows
/// into one block (so the widest GEMM tiles run) instead of gathering in the
/// GEMM.
pub const COPY_GATHER_FROM: usize = 64;

/// Per-worker f32 scratch of a conv.
pub const fn scratch_f32(k: usize, cin: usize, cout: usize) -> usize {
    let k3 = k * k * k;
    if uses_im2col(k, cin) {
        ROWS * k3 * cin + gemm_scratch_len(k3 * cin)
    } else if cout >= COPY_GATHER_FROM {
        ROWS * cin + gemm_scratch_len(cin)
    } else {
        gemm_scratch_len(cin)
    }
}

/// Per-worker f32 scratch of a conv with int8 weights: the gathered rows
/// (f32 rows, or for [`subm_conv_prequantized`] the quantized rows in the
/// same bytes), their scales and the product block.
pub const fn scratch_f32_int8(k: usize, cin: usize, cout: usize) -> usize {
    let _ = k;
    ROWS * cin + ROWS + ROWS * cout
}

/// Per-worker i8 scratch of a conv with int8 weights.
pub const fn scratch_i8(k: usize, cin: usize) -> usize {
    let _ = k;
    gemm_i8_scratch_len(cin)
}

/// Per-worker u32 scratch of a conv.
pub const fn scratch_u32(k: usize) -> usize {
    ROWS * k * k * k + 3 * ROWS
}

/// The per-worker scratch of a conv: [`scratch_f32`] (int8 weights:
/// [`scratch_f32_int8`]) floats, [`scratch_i8`] bytes (int8 weights only;
/// may be empty for f32 weights) and [`scratch_u32`] u32s per worker.
#[derive(Clone, Copy)]
pub struct Scratch<'s, 'a> {
    /// f32 scratch per worker.
    pub f32s: &'s PerWorker<'a, f32>,
    /// i8 scratch per worker.
    pub i8s: &'s PerWorker<'a, i8>,
    /// u32 scratch per worker.
    pub u32s: &'s PerWorker<'a, u32>,
}

/// The input quantized once for [`subm_conv_prequantized`]: `q` receives
/// `n x cin` bytes, `scales` `n` row scales.
pub struct Prequantized<'a> {
    /// Quantized rows (`n x cin` bytes).
    pub q: &'a mut [i8],
    /// Row scales (`n` floats).
    pub scales: &'a mut [f32],
}

/// An int8 packed conv weight ([`pack_i8`] bytes) and its `cout` scales.
#[derive(Clone, Copy)]
struct PackedConvI8<'a> {
    q: &'a [i8],
    scales: &'a [f32],
}

/// One task's chunk: the input, neighbours, weights, the chunk's points
/// (which own their output rows) and the shared output.
#[derive(Clone, Copy)]
struct Chunk<'c> {
    x: &'c [f32],
    nb: &'c dyn Neighbors,
    w: &'c ConvWeights<'c>,
    pts: &'c [u32],
    out: &'c SharedMut<'c, f32>,
}

/// `out [n x cout] = conv(x [n x cin])` over the neighbour structure `nb`,
/// visiting the points in `nb`'s preferred order (output rows scattered).
/// Scratch ([`Scratch`]): per worker [`scratch_f32`] floats (int8 weights:
/// [`scratch_f32_int8`] floats and [`scratch_i8`] bytes in `i8s`, which may
/// be empty for f32 weights) and [`scratch_u32`] u32s.
pub fn subm_conv(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    conv(x, None, nb, w, out, exec, scratch)
}

/// [`subm_conv`] with int8 weights and the input quantized once: every
/// row of `x` is quantized per row into `pre` (`n x cin` bytes and `n`
/// scales) first, then each offset copies its neighbours' quantized
/// rows instead of re-quantizing their f32 rows. The same bits as
/// [`subm_conv`] (a row always quantizes to the same bytes and scale),
/// with one quantization per point instead of one per (point, offset).
/// f32 weights ignore `pre` and run [`subm_conv`].
pub fn subm_conv_prequantized(
    x: &[f32],
    pre: Prequantized<'_>,
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    conv(x, Some((pre.q, pre.scales)), nb, w, out, exec, scratch)
}

/// The shared body: everything is checked first; with `pre` and int8
/// weights the input is then quantized into it once and the offsets gather
/// the quantized rows (f32 weights ignore `pre`).
fn conv(
    x: &[f32],
    pre: Option<(&mut [i8], &mut [f32])>,
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let Scratch { f32s: fs, i8s: is, u32s: us } = scratch;
    let (k, cin, cout) = (w.k, w.cin, w.cout);
    super::kernel_map::check_kernel(k)?;
    let n = nb.points();
    if nb.kernel() != k {
        return Err(Error::BadConfig { field: "subm_conv", reason: "kernel map and weights disagree on k" });
    }
    let (w_got, w_need, f_need, i_need) = match w.packed {
        ConvData::F32(p) => (p.len(), packed_len(k, cin, cout), scratch_f32(k, cin, cout), 0),
        ConvData::F16(p) => (p.len(), packed_len(k, cin, cout), scratch_f32(k, cin, cout), 0),
        ConvData::I8 { q, scales } => {
            if scales.len() < cout {
                return Err(Error::ShapeMismatch { what: "subm_conv.scales", expected: cout, got: scales.len() });
            }
            (q.len(), packed_i8_len(k, cin, cout), scratch_f32_int8(k, cin, cout), scratch_i8(k, cin))
        }
    };
    for (what, got, need) in [
        ("subm_conv.x", x.len(), n * cin),
        ("subm_conv.out", out.len(), n * cout),
        ("subm_conv.weight", w_got, w_need),
        ("subm_conv.scratch", fs.stride(), f_need),
        ("subm_conv.scratch_i8", is.stride(), i_need),
        ("subm_conv.scratch_u32", us.stride(), scratch_u32(k)),
    ] {
        if got < need {
            return Err(Error::ShapeMismatch { what, expected: need, got });
        }
    }
    if let Some(b) = w.bias {
        if b.len() < cout {
            return Err(Error::ShapeMismatch { what: "subm_conv.bias", expected: cout, got: b.len() });
        }
    }
    let order = nb.preferred_order();
    if order.is_some_and(|o| o.len() != n) {
        return Err(Error::ShapeMismatch { what: "subm_conv.order", expected: n, got: order.map_or(0, |o| o.len()) });
    }
    let pre = match (pre, w.packed) {
        (Some((xq, xs)), ConvData::I8 { .. }) => {
            quantize_input(x, n, cin, xq, xs, exec)?;
            Some((&xq[..n * cin], &xs[..n]))
        }
        _ => None,
    };
    let shared = SharedMut::new(&mut out[..n * cout]);
    let errors = kernels::TaskErrors::new();
    let (fs, is, us) = (fs.slots(), is.slots(), us.slots());
    exec.run(n.div_ceil(ROWS), &|t, worker| {
        let r0 = t * ROWS;
        let rows = ROWS.min(n - r0);
        // SAFETY: the worker's scratch slots are used by this task only.
        let (f, i, u) = unsafe { (fs.slot(worker), is.slot(worker), us.slot(worker)) };
        let (pts, u) = u.split_at_mut(ROWS);
        match order {
            Some(o) => pts[..rows].copy_from_slice(&o[r0..r0 + rows]),
            None => {
                for (r, p) in pts[..rows].iter_mut().enumerate() {
                    *p = (r0 + r) as u32;
                }
            }
        }
        let pts = &pts[..rows];
        // The points of this task (a run of a permutation, by the
        // `Neighbors` contract) own their output rows.
        let ch = Chunk { x, nb, w, pts, out: &shared };
        let r = match (w.packed, uses_im2col(k, cin)) {
            (ConvData::F32(p), true) => chunk_im2col(&ch, p, f, u),
            (ConvData::F32(p), false) => chunk_offsets(&ch, p, f, u),
            (ConvData::F16(p), true) => chunk_im2col(&ch, p, f, u),
            (ConvData::F16(p), false) => chunk_offsets(&ch, p, f, u),
            (ConvData::I8 { q, scales }, _) => chunk_offsets_i8(&ch, pre, PackedConvI8 { q, scales }, f, i, u),
        };
        if let Err(e) = r {
            errors.report(t, e);
        }
    });
    errors.into_result()
}

/// Quantizes the `n` input rows (`cin` wide) per row into `xq` / `xs`
/// (row blocks of [`ROWS`] in parallel; every row's bytes and scale are
/// those `gemm_i8` computes for it).
fn quantize_input(x: &[f32], n: usize, cin: usize, xq: &mut [i8], xs: &mut [f32], exec: &dyn Executor) -> Result<()> {
    for (what, got, need) in [("subm_conv.x_q", xq.len(), n * cin), ("subm_conv.x_scales", xs.len(), n)] {
        if got < need {
            return Err(Error::ShapeMismatch { what, expected: need, got });
        }
    }
    let (q, sc) = (SharedMut::new(&mut xq[..n * cin]), SharedMut::new(&mut xs[..n]));
    let errors = kernels::TaskErrors::new();
    exec.run(n.div_ceil(ROWS), &|t, _| {
        let (r0, m) = (t * ROWS, ROWS.min(n - t * ROWS));
        // SAFETY: rows r0 .. r0 + m of both buffers belong to this task.
        let (qr, sr) = unsafe { (q.part(r0 * cin, m * cin), sc.part(r0, m)) };
        if let Err(e) = kernels::quantize_rows(m, &x[r0 * cin..(r0 + m) * cin], cin, cin, qr, cin, sr) {
            errors.report(t, e);
        }
    });
    errors.into_result()
}

/// One GEMM into the shared output, rows `epi.c_rows`.
fn gemm_into<E: kernels::PanelElem>(
    m: usize,
    a: MatA<'_>,
    w: PackedMatrix<'_, E>,
    out: &SharedMut<'_, f32>,
    cout: usize,
    epi: Epilogue<'_>,
    gs: &mut [f32],
) -> Result<()> {
    // SAFETY: every row in `epi.c_rows` is a point of the calling task, and
    // tasks hold disjoint points, so no other thread writes these rows.
    unsafe {
        let p = Product { m, a, w: w.panels(), epi, shape: Shape::Tall };
        kernels::gemm_ex_raw(kernels::kernels(), p, out.as_ptr(), out.len(), cout, gs)
    }
}

/// The im2col rows of a chunk: row `r` holds the `k^3` neighbours of
/// `pts[r]` (`cin` values each, zeros where a neighbour is absent).
fn im2col_rows(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    pts: &[u32],
    g: &mut [f32],
    u: &mut [u32],
) -> Result<()> {
    let (k, cin) = (w.k, w.cin);
    let k3 = k * k * k;
    let width = k3 * cin;
    let nbrs = &mut u[..pts.len() * k3];
    nb.fill_chunk(pts, nbrs);
    check_neighbours(nbrs, pts, nb.points())?;
    for (r, nbr) in nbrs.chunks_exact(k3).enumerate() {
        let row = &mut g[r * width..(r + 1) * width];
        for (o, &j) in nbr.iter().enumerate() {
            let dst = &mut row[o * cin..(o + 1) * cin];
            if j == NONE {
                dst.fill(0.0);
            } else {
                dst.copy_from_slice(&x[j as usize * cin..(j as usize + 1) * cin]);
            }
        }
    }
    Ok(())
}

/// Every neighbour a [`Neighbors`] source gave is a point (`< n`) or
/// [`NONE`]; a source built from other points (e.g. a `TableNeighbors`
/// with another level's table) is an error, not an out-of-bounds read.
/// The error names the output point (`index`) and the neighbour (`value`).
fn check_neighbours(nbrs: &[u32], pts: &[u32], n: usize) -> Result<()> {
    let k3 = (nbrs.len() / pts.len().max(1)).max(1);
    match nbrs.iter().position(|&j| j != NONE && j as usize >= n) {
        Some(at) => Err(Error::OutOfRange {
            what: "subm_conv neighbour",
            index: pts[at / k3] as usize,
            value: nbrs[at] as usize,
            limit: n,
        }),
        None => Ok(()),
    }
}

/// The im2col path for one chunk: gather every offset of each point into
/// one row of `f`, then one GEMM with the packed weight `packed`.
fn chunk_im2col<E: kernels::PanelElem>(ch: &Chunk<'_>, packed: &[E], f: &mut [f32], u: &mut [u32]) -> Result<()> {
    let Chunk { x, nb, w, pts, out } = *ch;
    let (k, cin, cout) = (w.k, w.cin, w.cout);
    let width = k * k * k * cin;
    let rows = pts.len();
    let (g, gs) = f.split_at_mut(ROWS * width);
    im2col_rows(x, nb, w, pts, g, u)?;
    let pm = PackedMatrix { data: packed, n: cout, k: width };
    let a = MatA { data: &g[..rows * width], ld: width, trans: false, rows: None };
    let epi = Epilogue { bias: w.bias, accumulate: false, c_rows: Some(pts), row_scale: None };
    gemm_into(rows, a, pm, out, cout, epi, gs)
}

/// Writes (`add == false`) or adds the `cout`-wide rows of `t` to the
/// output rows `dst` (`C = v` / `C = C + v`, the GEMM epilogue's operations).
fn scatter_rows(out: &SharedMut<'_, f32>, dst: &[u32], t: &[f32], cout: usize, add: bool) {
    for (&p, src) in dst.iter().zip(t.chunks_exact(cout)) {
        // SAFETY: every row in `dst` is a point of the calling task, and
        // tasks hold disjoint points, so no other thread touches it.
        let row = unsafe { out.part(p as usize * cout, cout) };
        if add {
            for (d, &v) in row.iter_mut().zip(src) {
                *d += v;
            }
        } else {
            row.copy_from_slice(src);
        }
    }
}

/// The pairs of offset `o` in a chunk: `src[..cnt]` neighbour rows of the
/// output points `dst[..cnt]`; returns `cnt`.
fn offset_pairs(nbrs: &[u32], k3: usize, o: usize, pts: &[u32], src: &mut [u32], dst: &mut [u32]) -> usize {
    let mut cnt = 0;
    for (r, &p) in pts.iter().enumerate() {
        let j = nbrs[r * k3 + o];
        if j != NONE {
            src[cnt] = j;
            dst[cnt] = p;
            cnt += 1;
        }
    }
    cnt
}

/// The order the per-offset paths visit the `k3` offsets: the centre
/// (every point is its own neighbour) overwrites the rows first, the others
/// accumulate in kernel order; the bias comes last.
fn offset_order(k3: usize) -> impl Iterator<Item = usize> {
    let center = k3 / 2;
    (center..center + 1).chain(0..center).chain(center + 1..k3)
}

/// `(k3, centre offset, neighbour table, src pairs, dst pairs)` of a chunk.
type ChunkNeighbours<'u> = (usize, usize, &'u [u32], &'u mut [u32], &'u mut [u32]);

/// Splits the task's `u32` scratch into the chunk's neighbour table (filled,
/// `pts.len() x k3`) and the `src` / `dst` pair lists of one offset; returns
/// `(k3, centre offset, nbrs, src, dst)`.
fn chunk_neighbors<'u>(nb: &dyn Neighbors, k: usize, pts: &[u32], u: &'u mut [u32]) -> Result<ChunkNeighbours<'u>> {
    let k3 = k * k * k;
    let (nbrs, rest) = u.split_at_mut(ROWS * k3);
    let (src, dst) = rest.split_at_mut(ROWS);
    nb.fill_chunk(pts, &mut nbrs[..pts.len() * k3]);
    check_neighbours(&nbrs[..pts.len() * k3], pts, nb.points())?;
    Ok((k3, k3 / 2, nbrs, src, dst))
}

/// [`chunk_offsets`] with int8 weights: per offset the neighbour rows are
/// copied into one block, multiplied into `t` and written / added to the
/// output rows in the f32 path's order (centre, the others, bias last).
/// With `pre` (the input's quantized rows and scales, `n x cin` bytes and
/// `n` floats) the neighbours' bytes and scales are gathered instead of
/// their f32 rows, and multiplied as they are.
fn chunk_offsets_i8(
    ch: &Chunk<'_>,
    pre: Option<(&[i8], &[f32])>,
    packed: PackedConvI8<'_>,
    f: &mut [f32],
    is: &mut [i8],
    u: &mut [u32],
) -> Result<()> {
    let Chunk { x, nb, w, pts, out } = *ch;
    let PackedConvI8 { q, scales } = packed;
    let (cin, cout) = (w.cin, w.cout);
    let (k3, center, nbrs, src, dst) = chunk_neighbors(nb, w.k, pts, u)?;
    let (g, f) = f.split_at_mut(ROWS * cin);
    let (gs, t) = f.split_at_mut(ROWS);
    let per = kernels::packed_i8_len(cout, cin);
    for o in offset_order(k3) {
        let cnt = offset_pairs(nbrs, k3, o, pts, src, dst);
        if cnt == 0 {
            continue;
        }
        let pw = PackedI8 { data: q.get(o * per..(o + 1) * per).unwrap_or(&[]), scales, n: cout, k: cin };
        let t = &mut t[..cnt * cout];
        let epi = EpilogueI8::default();
        match pre {
            None => {
                for (r, &j) in src[..cnt].iter().enumerate() {
                    g[r * cin..(r + 1) * cin].copy_from_slice(&x[j as usize * cin..(j as usize + 1) * cin]);
                }
                gemm_i8(RowsF32 { m: cnt, a: &g[..cnt * cin], lda: cin }, &pw, t, cout, epi, is)?;
            }
            Some((xq, xs)) => {
                // The gathered bytes live in the f32 row region (4x their size).
                let gq: &mut [i8] = bytemuck::cast_slice_mut(&mut g[..]);
                for (r, &j) in src[..cnt].iter().enumerate() {
                    let j = j as usize;
                    gq[r * cin..(r + 1) * cin].copy_from_slice(&xq[j * cin..(j + 1) * cin]);
                    gs[r] = xs[j];
                }
                let (gq, gs) = (&gq[..cnt * cin], &gs[..cnt]);
                let rows = RowsI8 { m: cnt, q: gq, ldq: cin, scales: gs };
                kernels::int8::gemm_i8_quantized_in_range(rows, &pw, t, cout, epi, is)?;
            }
        }
        scatter_rows(out, &dst[..cnt], t, cout, o != center);
    }
    add_bias(out, w.bias, pts, cout);
    Ok(())
}

/// `out[p] += bias` for the task's points (the per-offset paths add it last).
fn add_bias(out: &SharedMut<'_, f32>, bias: Option<&[f32]>, pts: &[u32], cout: usize) {
    if let Some(b) = bias {
        for &p in pts {
            // SAFETY: row p belongs to this task.
            let row = unsafe { out.part(p as usize * cout, cout) };
            for (d, s) in row.iter_mut().zip(b) {
                *d += *s;
            }
        }
    }
}

/// The per-offset path for one chunk with f32 / f16 weights: one GEMM per
/// offset (centre first as a write, the others accumulating), bias last.
fn chunk_offsets<E: kernels::PanelElem>(ch: &Chunk<'_>, packed: &[E], gs: &mut [f32], u: &mut [u32]) -> Result<()> {
    let Chunk { x, nb, w, pts, out } = *ch;
    let (cin, cout) = (w.cin, w.cout);
    let (k3, center, nbrs, src, dst) = chunk_neighbors(nb, w.k, pts, u)?;
    let per = kernels::packed_len(cout, cin);
    for o in offset_order(k3) {
        let pm = PackedMatrix { data: &packed[o * per..(o + 1) * per], n: cout, k: cin };
        let cnt = offset_pairs(nbrs, k3, o, pts, src, dst);
        if cnt == 0 {
            continue;
        }
        let epi = Epilogue { bias: None, accumulate: o != center, c_rows: Some(&dst[..cnt]), row_scale: None };
        if cout >= COPY_GATHER_FROM {
            let (g, gs) = gs.split_at_mut(ROWS * cin);
            for (q, &j) in src[..cnt].iter().enumerate() {
                g[q * cin..(q + 1) * cin].copy_from_slice(&x[j as usize * cin..(j as usize + 1) * cin]);
            }
            let a = MatA { data: &g[..cnt * cin], ld: cin, trans: false, rows: None };
            gemm_into(cnt, a, pm, out, cout, epi, gs)?;
        } else {
            let a = MatA { data: x, ld: cin, trans: false, rows: Some(&src[..cnt]) };
            gemm_into(cnt, a, pm, out, cout, epi, gs)?;
        }
    }
    add_bias(out, w.bias, pts, cout);
    Ok(())
}

#[cfg(test)]
#[path = "subm_conv_tests.rs"]
mod tests;
