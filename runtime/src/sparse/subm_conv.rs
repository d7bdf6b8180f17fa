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
//! Points are visited in the neighbour provider's preferred order (e.g.
//! lexicographic for [`super::kernel_map::LexNeighbors`]), output rows
//! scattered by the GEMM. Each output row depends only on its own inputs
//! (centre offset first as a write, then the others in kernel order), so
//! results are identical for any chunking, order and thread count.

use super::kernel_map::{Neighbors, NONE};
use crate::error::{Error, Result};
use crate::kernels::{self, gemm_scratch_len, Epilogue, Executor, MatA, PackedMatrix, PerWorker, Shape, SharedMut};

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

/// Floats of a packed conv weight.
pub const fn packed_len(k: usize, cin: usize, cout: usize) -> usize {
    let k3 = k * k * k;
    if uses_im2col(k, cin) {
        kernels::packed_len(cout, k3 * cin)
    } else {
        k3 * kernels::packed_len(cout, cin)
    }
}

/// Packs a conv weight `src` (layout `layout`) into `out` (`packed_len` floats).
pub fn pack(src: &[f32], layout: ConvLayout, k: usize, cin: usize, cout: usize, out: &mut [f32]) {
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

/// A packed convolution.
#[derive(Clone, Copy, Debug)]
pub struct ConvWeights<'a> {
    /// [`packed_len`] floats from [`pack`].
    pub packed: &'a [f32],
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

/// Per-worker u32 scratch of a conv.
pub const fn scratch_u32(k: usize) -> usize {
    ROWS * k * k * k + 3 * ROWS
}

/// `out [n x cout] = conv(x [n x cin])` over the neighbour structure `nb`,
/// visiting the points in `nb`'s preferred order (output rows scattered).
/// Scratch: per worker [`scratch_f32`] floats and [`scratch_u32`] u32s.
pub fn subm_conv(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    out: &mut [f32],
    exec: &dyn Executor,
    fs: &PerWorker<'_, f32>,
    us: &PerWorker<'_, u32>,
) -> Result<()> {
    let (k, cin, cout) = (w.k, w.cin, w.cout);
    let n = nb.points();
    if nb.kernel() != k {
        return Err(Error::BadConfig { field: "subm_conv", reason: "kernel map and weights disagree on k" });
    }
    for (what, got, need) in [
        ("subm_conv.x", x.len(), n * cin),
        ("subm_conv.out", out.len(), n * cout),
        ("subm_conv.weight", w.packed.len(), packed_len(k, cin, cout)),
        ("subm_conv.scratch", fs.stride(), scratch_f32(k, cin, cout)),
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
    let shared = SharedMut::new(&mut out[..n * cout]);
    let failed = core::sync::atomic::AtomicBool::new(false);
    exec.run(n.div_ceil(ROWS), &|t, worker| {
        let r0 = t * ROWS;
        let rows = ROWS.min(n - r0);
        // SAFETY: the worker's scratch slots are used by this task only.
        let (f, u) = unsafe { (fs.slot(worker), us.slot(worker)) };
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
        let r = if uses_im2col(k, cin) {
            chunk_im2col(x, nb, w, pts, &shared, f, u)
        } else {
            chunk_offsets(x, nb, w, pts, &shared, f, u)
        };
        if r.is_err() {
            failed.store(true, core::sync::atomic::Ordering::Relaxed);
        }
    });
    if failed.load(core::sync::atomic::Ordering::Relaxed) {
        return Err(Error::ShapeMismatch { what: "subm_conv.chunk", expected: 0, got: 0 });
    }
    Ok(())
}

/// One GEMM into the shared output, rows `epi.c_rows`.
#[allow(clippy::too_many_arguments)]
fn gemm_into(
    m: usize,
    a: MatA<'_>,
    w: PackedMatrix<'_>,
    out: &SharedMut<'_, f32>,
    cout: usize,
    epi: Epilogue<'_>,
    gs: &mut [f32],
) -> Result<()> {
    // SAFETY: every row in `epi.c_rows` is a point of the calling task, and
    // tasks hold disjoint points, so no other thread writes these rows.
    unsafe {
        kernels::gemm_ex_raw(kernels::isa(), Shape::Tall, m, a, w.panels(), out.as_ptr(), out.len(), cout, epi, gs)
    }
}

fn chunk_im2col(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    pts: &[u32],
    out: &SharedMut<'_, f32>,
    f: &mut [f32],
    u: &mut [u32],
) -> Result<()> {
    let (k, cin, cout) = (w.k, w.cin, w.cout);
    let k3 = k * k * k;
    let width = k3 * cin;
    let rows = pts.len();
    let (g, gs) = f.split_at_mut(ROWS * width);
    let nbrs = &mut u[..rows * k3];
    nb.fill_chunk(pts, nbrs);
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
    let pm = PackedMatrix { data: w.packed, n: cout, k: width };
    let a = MatA { data: &g[..rows * width], ld: width, trans: false, rows: None };
    let epi = Epilogue { bias: w.bias, accumulate: false, c_rows: Some(pts), row_scale: None };
    gemm_into(rows, a, pm, out, cout, epi, gs)
}

fn chunk_offsets(
    x: &[f32],
    nb: &dyn Neighbors,
    w: &ConvWeights<'_>,
    pts: &[u32],
    out: &SharedMut<'_, f32>,
    gs: &mut [f32],
    u: &mut [u32],
) -> Result<()> {
    let (k, cin, cout) = (w.k, w.cin, w.cout);
    let k3 = k * k * k;
    let center = k3 / 2;
    let rows = pts.len();
    let (nbrs, rest) = u.split_at_mut(ROWS * k3);
    let (src, dst) = rest.split_at_mut(ROWS);
    nb.fill_chunk(pts, &mut nbrs[..rows * k3]);
    let per = kernels::packed_len(cout, cin);
    // The centre offset (every point is its own neighbour) overwrites the rows
    // first; the other offsets accumulate in kernel order, the bias comes last.
    let order = (center..center + 1).chain(0..center).chain(center + 1..k3);
    for o in order {
        let pm = PackedMatrix { data: &w.packed[o * per..(o + 1) * per], n: cout, k: cin };
        let mut cnt = 0;
        for r in 0..rows {
            let j = nbrs[r * k3 + o];
            if j != NONE {
                src[cnt] = j;
                dst[cnt] = pts[r];
                cnt += 1;
            }
        }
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
    if let Some(b) = w.bias {
        for &p in pts {
            // SAFETY: row p belongs to this task.
            let row = unsafe { out.part(p as usize * cout, cout) };
            for (d, s) in row.iter_mut().zip(b) {
                *d += *s;
            }
        }
    }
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
        let n = coords.len();
        let mut buf = vec![0u8; (CoordTable::plan(n).bytes() + KernelMap::plan(n, k).bytes()) + 64];
        let mut arena = Arena::new(&mut buf);
        let mut table = CoordTable::new(n, &mut arena).unwrap();
        table.build("c", coords).unwrap();
        let mut packed = vec![0.0; packed_len(k, cin, cout)];
        pack(w2, layout, k, cin, cout, &mut packed);
        let w = ConvWeights { packed: &packed, bias, k, cin, cout };
        let mut f = vec![0.0; scratch_f32(k, cin, cout)];
        let mut u = vec![0u32; scratch_u32(k)];
        let (fs, us) = (PerWorker::new(&mut f, 1), PerWorker::new(&mut u, 1));
        let mut out = vec![f32::NAN; n * cout];
        let (mut keys, mut lex) = (vec![0u64; n], vec![0u32; n]);
        let (mut a, mut b) = (vec![Keyed::default(); n], vec![Keyed::default(); n]);
        lex_sort(coords, &mut keys, &mut lex, &mut a, &mut b).unwrap();
        let merge = LexNeighbors::new(coords, &lex, &keys, k).unwrap();
        let hash = TableNeighbors { table: &table, coords, k };
        match mode {
            0 => subm_conv(x, &hash, &w, &mut out, &Serial, &fs, &us).unwrap(),
            1 => subm_conv(x, &merge, &w, &mut out, &Serial, &fs, &us).unwrap(),
            _ => {
                let mut map = KernelMap::new(n, k, &mut arena).unwrap();
                if mode == 2 {
                    map.build(coords, &table, &Serial).unwrap();
                } else {
                    map.build_from(&merge, &Serial).unwrap();
                }
                subm_conv(x, &map, &w, &mut out, &Serial, &fs, &us).unwrap();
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

    #[test]
    fn matches_dense_conv_on_active_sites() {
        let mut seed = 0x1234_5678u64;
        // ~35 % of a 12 x 11 x 10 box active.
        let mut coords = Vec::new();
        for x in 0..12u32 {
            for y in 0..11u32 {
                for z in 0..10u32 {
                    if rnd(&mut seed) < -0.3 {
                        coords.push([x, y, z]);
                    }
                }
            }
        }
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
