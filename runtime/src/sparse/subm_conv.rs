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
    PerWorker, Product, Shape, SharedMut,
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

/// `out [n x cout] = conv(x [n x cin])` over the neighbour structure `nb`,
/// visiting the points in `nb`'s preferred order (output rows scattered).
/// Scratch: per worker [`scratch_f32`] floats (int8 weights:
/// [`scratch_f32_int8`] floats and [`scratch_i8`] bytes in `is`; `is` may be
/// empty for f32 weights) and [`scratch_u32`] u32s.
#[allow(clippy::too_many_arguments)]
pub fn subm_conv(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    fs: &PerWorker<'_, f32>,
    is: &PerWorker<'_, i8>,
    us: &PerWorker<'_, u32>,
) -> Result<()> {
    conv(x, None, nb, w, out, exec, fs, is, us)
}

/// [`subm_conv`] with int8 weights and the input quantized once: every
/// row of `x` is quantized per row into `xq` (`n x cin` bytes) and `xs`
/// (`n` scales) first, then each offset copies its neighbours' quantized
/// rows instead of re-quantizing their f32 rows. The same bits as
/// [`subm_conv`] (a row always quantizes to the same bytes and scale),
/// with one quantization per point instead of one per (point, offset).
/// f32 weights ignore `xq` / `xs` and run [`subm_conv`].
#[allow(clippy::too_many_arguments)]
pub fn subm_conv_prequantized(
    x: &[f32],
    xq: &mut [i8],
    xs: &mut [f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    fs: &PerWorker<'_, f32>,
    is: &PerWorker<'_, i8>,
    us: &PerWorker<'_, u32>,
) -> Result<()> {
    conv(x, Some((xq, xs)), nb, w, out, exec, fs, is, us)
}

/// The shared body: everything is checked first; with `pre` and int8
/// weights the input is then quantized into it once and the offsets gather
/// the quantized rows (f32 weights ignore `pre`).
#[allow(clippy::too_many_arguments)]
fn conv(
    x: &[f32],
    pre: Option<(&mut [i8], &mut [f32])>,
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    fs: &PerWorker<'_, f32>,
    is: &PerWorker<'_, i8>,
    us: &PerWorker<'_, u32>,
) -> Result<()> {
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
        let r = match (w.packed, uses_im2col(k, cin)) {
            (ConvData::F32(p), true) => chunk_im2col(x, nb, w, p, pts, &shared, f, u),
            (ConvData::F32(p), false) => chunk_offsets(x, nb, w, p, pts, &shared, f, u),
            (ConvData::F16(p), true) => chunk_im2col(x, nb, w, p, pts, &shared, f, u),
            (ConvData::F16(p), false) => chunk_offsets(x, nb, w, p, pts, &shared, f, u),
            (ConvData::I8 { q, scales }, _) => chunk_offsets_i8(x, pre, nb, w, q, scales, pts, &shared, f, i, u),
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
#[allow(clippy::too_many_arguments)]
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

#[allow(clippy::too_many_arguments)]
fn chunk_im2col<E: kernels::PanelElem>(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    packed: &[E],
    pts: &[u32],
    out: &SharedMut<'_, f32>,
    f: &mut [f32],
    u: &mut [u32],
) -> Result<()> {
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
#[allow(clippy::too_many_arguments)]
fn chunk_offsets_i8(
    x: &[f32],
    pre: Option<(&[i8], &[f32])>,
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    q: &[i8],
    scales: &[f32],
    pts: &[u32],
    out: &SharedMut<'_, f32>,
    f: &mut [f32],
    is: &mut [i8],
    u: &mut [u32],
) -> Result<()> {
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
                gemm_i8(cnt, &g[..cnt * cin], cin, &pw, t, cout, epi, is)?;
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
                kernels::int8::gemm_i8_quantized_in_range(cnt, gq, cin, gs, &pw, t, cout, epi, is)?;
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

#[allow(clippy::too_many_arguments)]
fn chunk_offsets<E: kernels::PanelElem>(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    packed: &[E],
    pts: &[u32],
    out: &SharedMut<'_, f32>,
    gs: &mut [f32],
    u: &mut [u32],
) -> Result<()> {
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
mod tests {
    use super::super::coord_table::CoordTable;
    use super::super::kernel_map::{lex_sort, KernelMap, LexNeighbors, TableNeighbors};
    use super::super::serialize::Keyed;
    use super::*;
    use crate::arena::Arena;
    use crate::kernels::Serial;
    use std::vec::Vec;

    fn rnd(seed: &mut u64) -> f32 {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        ((*seed >> 40) % 2001) as f32 / 1000.0 - 1.0
    }

    /// Dense 3-D convolution over a box, read at the active sites only.
    /// Dense weight D[co][ci][a][b][c] = W[co, a, b, c, ci] (spconv 2 layout),
    /// cross-correlation with padding k/2: out[p] = sum D[.., a, b, c] in[p + (a, b, c) - k/2].
    #[allow(clippy::too_many_arguments)]
    fn dense_reference(
        coords: &[[u32; 3]],
        x: &[f32],
        w2: &[f32],
        bias: Option<&[f32]>,
        k: usize,
        cin: usize,
        cout: usize,
    ) -> Vec<f32> {
        let dims = [12usize, 11, 10];
        let mut grid = vec![0.0f32; dims[0] * dims[1] * dims[2] * cin];
        let at = |p: [i64; 3]| -> Option<usize> {
            if (0..3).all(|a| p[a] >= 0 && (p[a] as usize) < dims[a]) {
                Some(((p[0] as usize * dims[1] + p[1] as usize) * dims[2] + p[2] as usize) * cin)
            } else {
                None
            }
        };
        for (i, c) in coords.iter().enumerate() {
            let g = at([c[0] as i64, c[1] as i64, c[2] as i64]).unwrap();
            grid[g..g + cin].copy_from_slice(&x[i * cin..(i + 1) * cin]);
        }
        let h = (k / 2) as i64;
        let mut out = vec![0.0f32; coords.len() * cout];
        for (i, c) in coords.iter().enumerate() {
            for co in 0..cout {
                let mut s = 0.0f64;
                for a in 0..k {
                    for b in 0..k {
                        for l in 0..k {
                            let p =
                                [c[0] as i64 + a as i64 - h, c[1] as i64 + b as i64 - h, c[2] as i64 + l as i64 - h];
                            if let Some(g) = at(p) {
                                for ci in 0..cin {
                                    let wv = w2[(((co * k + a) * k + b) * k + l) * cin + ci];
                                    s += wv as f64 * grid[g + ci] as f64;
                                }
                            }
                        }
                    }
                }
                out[i * cout + co] = (s + bias.map_or(0.0, |b| b[co] as f64)) as f32;
            }
        }
        out
    }

    #[allow(clippy::too_many_arguments)]
    fn run_conv(
        coords: &[[u32; 3]],
        x: &[f32],
        w2: &[f32],
        layout: ConvLayout,
        bias: Option<&[f32]>,
        k: usize,
        cin: usize,
        cout: usize,
        mode: usize,
    ) -> Vec<f32> {
        run_conv_p(coords, x, w2, layout, bias, k, cin, cout, mode, false)
    }

    /// [`run_conv`] with the weight quantized to int8 (spconv 2 input only) when `int8`.
    #[allow(clippy::too_many_arguments)]
    fn run_conv_p(
        coords: &[[u32; 3]],
        x: &[f32],
        w2: &[f32],
        layout: ConvLayout,
        bias: Option<&[f32]>,
        k: usize,
        cin: usize,
        cout: usize,
        mode: usize,
        int8: bool,
    ) -> Vec<f32> {
        let n = coords.len();
        let mut buf = vec![0u8; (CoordTable::plan(n).bytes() + KernelMap::plan(n, k).bytes()) + 64];
        let mut arena = Arena::new(&mut buf);
        let mut table = CoordTable::new(n, &mut arena).unwrap();
        table.build("c", coords).unwrap();
        let mut packed = vec![0.0; packed_len(k, cin, cout)];
        pack(w2, layout, k, cin, cout, &mut packed);
        let width = k * k * k * cin;
        let (mut q, mut scales) = (vec![0i8; width * cout], vec![0.0f32; cout]);
        let mut packed_q = vec![0i8; packed_i8_len(k, cin, cout)];
        if int8 {
            assert_eq!(layout, ConvLayout::Spconv2);
            kernels::quantize_rows(cout, w2, width, width, &mut q, width, &mut scales).unwrap();
            pack_i8(&q, k, cin, cout, &mut packed_q).unwrap();
        }
        let data = if int8 { ConvData::I8 { q: &packed_q, scales: &scales } } else { ConvData::F32(&packed) };
        let w = ConvWeights { packed: data, bias, k, cin, cout };
        let mut f = vec![0.0; scratch_f32(k, cin, cout).max(scratch_f32_int8(k, cin, cout))];
        let mut i = vec![0i8; if int8 { scratch_i8(k, cin) } else { 0 }];
        let mut u = vec![0u32; scratch_u32(k)];
        let (fs, is, us) = (PerWorker::new(&mut f, 1), PerWorker::new(&mut i, 1), PerWorker::new(&mut u, 1));
        let mut out = vec![f32::NAN; n * cout];
        let (mut keys, mut lex) = (vec![0u64; n], vec![0u32; n]);
        let (mut a, mut b) = (vec![Keyed::default(); n], vec![Keyed::default(); n]);
        lex_sort(coords, &mut keys, &mut lex, &mut a, &mut b).unwrap();
        let merge = LexNeighbors::new(coords, &lex, &keys, k).unwrap();
        let hash = TableNeighbors { table: &table, coords, k };
        match mode {
            0 => subm_conv(x, &hash, &w, &mut out, &Serial, &fs, &is, &us).unwrap(),
            1 => subm_conv(x, &merge, &w, &mut out, &Serial, &fs, &is, &us).unwrap(),
            _ => {
                let mut map = KernelMap::new(n, k, &mut arena).unwrap();
                if mode == 2 {
                    map.build(coords, &table, &Serial).unwrap();
                } else {
                    map.build_from(&merge, &Serial).unwrap();
                }
                subm_conv(x, &map, &w, &mut out, &Serial, &fs, &is, &us).unwrap();
            }
        }
        out
    }

    fn to_spconv1(w2: &[f32], k: usize, cin: usize, cout: usize) -> Vec<f32> {
        let k3 = k * k * k;
        let mut w1 = vec![0.0; w2.len()];
        for co in 0..cout {
            for o in 0..k3 {
                for ci in 0..cin {
                    w1[(o * cin + ci) * cout + co] = w2[(co * k3 + o) * cin + ci];
                }
            }
        }
        w1
    }

    /// The sites of a `dims` box whose `rnd` draw falls below `below`, in
    /// x, y, z order.
    fn random_box(seed: &mut u64, dims: [u32; 3], below: f32) -> Vec<[u32; 3]> {
        let mut coords = Vec::new();
        for x in 0..dims[0] {
            for y in 0..dims[1] {
                for z in 0..dims[2] {
                    if rnd(seed) < below {
                        coords.push([x, y, z]);
                    }
                }
            }
        }
        coords
    }

    #[test]
    fn neighbours_of_other_points_and_bad_kernels_are_errors() {
        // A table of 40 points handed over with the first 10 of them: its
        // neighbours index past `x`; both conv paths (im2col for small cin,
        // per offset for large) refuse instead of reading out of bounds.
        let mut seed = 7u64;
        let coords = random_box(&mut seed, [6, 6, 6], 0.0);
        let n = coords.len();
        assert!(n > 40);
        let mut buf = vec![0u8; CoordTable::plan(n).bytes() + 64];
        let mut arena = Arena::new(&mut buf);
        let mut table = CoordTable::new(n, &mut arena).unwrap();
        table.build("c", &coords).unwrap();
        for (k, cin, cout) in [(3usize, 2usize, 4usize), (3, 64, 8), (2, 2, 4)] {
            let packed = vec![0.0f32; packed_len(k, cin, cout)];
            let w = ConvWeights { packed: ConvData::F32(&packed), bias: None, k, cin, cout };
            let mut f = vec![0.0; scratch_f32(k, cin, cout)];
            let mut u = vec![0u32; scratch_u32(k)];
            let (fs, is, us) = (PerWorker::new(&mut f, 1), PerWorker::new(&mut [], 1), PerWorker::new(&mut u, 1));
            let few = &coords[..10];
            let hash = TableNeighbors { table: &table, coords: few, k };
            let (x, mut out) = (vec![1.0f32; 10 * cin], vec![0.0f32; 10 * cout]);
            let r = subm_conv(&x, &hash, &w, &mut out, &Serial, &fs, &is, &us);
            if k == 2 {
                assert!(matches!(r, Err(Error::BadConfig { field: "kernel size", .. })), "{r:?}");
            } else {
                assert!(matches!(r, Err(Error::OutOfRange { what: "subm_conv neighbour", limit: 10, .. })), "{r:?}");
            }
        }
    }

    #[test]
    fn matches_dense_conv_on_active_sites() {
        let mut seed = 0x1234_5678u64;
        // ~35 % of a 12 x 11 x 10 box active.
        let mut coords = random_box(&mut seed, [12, 11, 10], -0.3);
        // Shuffle so input order is not spatial.
        for i in (1..coords.len()).rev() {
            let j = ((rnd(&mut seed) + 1.0) * 0.5 * i as f32) as usize % (i + 1);
            coords.swap(i, j);
        }
        for &(k, cin, cout, with_bias) in &[
            (3usize, 3usize, 5usize, true),
            (3, 24, 17, true),
            (3, 20, 70, true),
            (5, 2, 16, false),
            (5, 7, 9, true),
            (1, 20, 33, true),
        ] {
            let x: Vec<f32> = (0..coords.len() * cin).map(|_| rnd(&mut seed)).collect();
            let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
            let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
            let bias = with_bias.then_some(&b[..]);
            let want = dense_reference(&coords, &x, &w2, bias, k, cin, cout);
            let w1 = to_spconv1(&w2, k, cin, cout);
            let mut bits: Option<Vec<u32>> = None;
            for mode in 0..4 {
                for (w, layout) in [(&w2, ConvLayout::Spconv2), (&w1, ConvLayout::Spconv1)] {
                    let got = run_conv(&coords, &x, w, layout, bias, k, cin, cout, mode);
                    let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs() / w.abs().max(1.0)).fold(0.0, f32::max);
                    assert!(err < 2e-5, "k {k} cin {cin} cout {cout} mode {mode} {layout:?}: err {err}");
                    // Visiting order and neighbour source never change the bits.
                    let b: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
                    assert_eq!(bits.get_or_insert_with(|| b.clone()), &b);
                }
            }
        }
    }

    #[test]
    fn int8_weights_approximate_the_dense_conv() {
        let mut seed = 0x0bad_5eedu64;
        let coords = random_box(&mut seed, [12, 11, 10], -0.4);
        // Shapes the f32 path runs as im2col (27 x 3 <= 512, 125 x 7) and per offset.
        for &(k, cin, cout) in &[(3usize, 3usize, 5usize), (3, 24, 17), (3, 20, 70), (5, 7, 9)] {
            let x: Vec<f32> = (0..coords.len() * cin).map(|_| rnd(&mut seed)).collect();
            let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
            let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
            let want = dense_reference(&coords, &x, &w2, Some(&b), k, cin, cout);
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let mut bits: Option<Vec<u32>> = None;
            for mode in 0..4 {
                let got = run_conv_p(&coords, &x, &w2, ConvLayout::Spconv2, Some(&b), k, cin, cout, mode, true);
                let (mut err, mut e2, mut s2) = (0.0f32, 0.0f64, 0.0f64);
                for (g, w) in got.iter().zip(&want) {
                    err = err.max((g - w).abs());
                    e2 += ((g - w) as f64).powi(2);
                    s2 += (*w as f64).powi(2);
                }
                let sqnr = 10.0 * (s2 / e2.max(1e-30)).log10();
                assert!(err < 0.03 * scale && sqnr > 30.0, "k {k} cin {cin} cout {cout} mode {mode}: {err} {sqnr} dB");
                let b: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
                assert_eq!(bits.get_or_insert_with(|| b.clone()), &b, "int8 bits depend on the neighbour source");
            }
        }
    }

    #[test]
    fn prequantized_input_gives_the_same_bits() {
        let mut seed = 0x5eed_0fc0_u64;
        let coords = random_box(&mut seed, [14, 12, 10], -0.3);
        let n = coords.len();
        // Several row blocks, a partial last one, two workers.
        assert!(n > 2 * ROWS && !n.is_multiple_of(ROWS), "{n} points");
        for &(k, cin, cout) in &[(3usize, 24usize, 17usize), (3, 32, 32), (5, 7, 9), (3, 1, 4), (3, 0, 5)] {
            let mut x: Vec<f32> = (0..n * cin).map(|_| rnd(&mut seed)).collect();
            // An all-zero row and a NaN row quantize like every other path.
            if cin > 0 {
                x[..cin].fill(0.0);
                x[cin] = f32::NAN;
            }
            let w2: Vec<f32> = (0..cout * k * k * k * cin).map(|_| rnd(&mut seed)).collect();
            let b: Vec<f32> = (0..cout).map(|_| rnd(&mut seed)).collect();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let want = run_conv_p(&coords, &x, &w2, ConvLayout::Spconv2, Some(&b), k, cin, cout, 2, true);
            let got = run_conv_pre(&coords, &x, &w2, Some(&b), k, cin, cout, n).unwrap();
            assert_eq!(bits(&got), bits(&want), "k {k} cin {cin} cout {cout}");
        }
        // Short quantization buffers are typed errors.
        let (k, cin, cout) = (3, 8, 8);
        let x = vec![0.5f32; n * cin];
        let w2 = vec![0.25f32; cout * 27 * cin];
        let r = run_conv_pre(&coords, &x, &w2, None, k, cin, cout, n - 1);
        assert!(matches!(r, Err(Error::ShapeMismatch { what: "subm_conv.x_scales", .. })), "{r:?}");
    }

    /// The int8 conv through [`subm_conv_prequantized`] with `scales_len`
    /// input scales (kernel map from the hash table).
    #[allow(clippy::too_many_arguments)]
    fn run_conv_pre(
        coords: &[[u32; 3]],
        x: &[f32],
        w2: &[f32],
        bias: Option<&[f32]>,
        k: usize,
        cin: usize,
        cout: usize,
        scales_len: usize,
    ) -> Result<Vec<f32>> {
        let n = coords.len();
        let mut buf = vec![0u8; (CoordTable::plan(n).bytes() + KernelMap::plan(n, k).bytes()) + 64];
        let mut arena = Arena::new(&mut buf);
        let mut table = CoordTable::new(n, &mut arena).unwrap();
        table.build("c", coords).unwrap();
        let width = k * k * k * cin;
        let (mut q, mut scales) = (vec![0i8; width * cout], vec![0.0f32; cout]);
        let mut packed_q = vec![0i8; packed_i8_len(k, cin, cout)];
        kernels::quantize_rows(cout, w2, width, width, &mut q, width, &mut scales).unwrap();
        pack_i8(&q, k, cin, cout, &mut packed_q).unwrap();
        let w = ConvWeights { packed: ConvData::I8 { q: &packed_q, scales: &scales }, bias, k, cin, cout };
        const WORKERS: usize = 2;
        let mut f = vec![0.0; scratch_f32_int8(k, cin, cout) * WORKERS];
        let mut i = vec![0i8; scratch_i8(k, cin) * WORKERS];
        let mut u = vec![0u32; scratch_u32(k) * WORKERS];
        let fs = PerWorker::new(&mut f, WORKERS);
        let (is, us) = (PerWorker::new(&mut i, WORKERS), PerWorker::new(&mut u, WORKERS));
        let mut map = KernelMap::new(n, k, &mut arena).unwrap();
        map.build(coords, &table, &Serial).unwrap();
        let (mut xq, mut xs) = (vec![0i8; n * cin], vec![0.0f32; scales_len]);
        let mut out = vec![f32::NAN; n * cout];
        let pool = crate::kernels::ThreadPool::new(WORKERS).unwrap();
        subm_conv_prequantized(x, &mut xq, &mut xs, &map, &w, &mut out, &pool, &fs, &is, &us)?;
        Ok(out)
    }

    #[test]
    fn one_hot_example_of_the_spec() {
        // One-hot input at (11, 20, 30), single weight at [0, 2, 1, 1, 0] (k = 3):
        // output only at (10, 20, 30).
        let coords = [[11u32, 20, 30], [10, 20, 30], [12, 20, 30], [11, 21, 30]];
        let x = [1.0f32, 0.0, 0.0, 0.0];
        let mut w2 = vec![0.0f32; 27];
        w2[(2 * 3 + 1) * 3 + 1] = 1.0;
        let got = run_conv(&coords, &x, &w2, ConvLayout::Spconv2, None, 3, 1, 1, 3);
        assert_eq!(got, vec![0.0, 1.0, 0.0, 0.0]);
    }
}
