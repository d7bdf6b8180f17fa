//! The one f32 GEMM entry: `C [m x n] = A [m x k] W^T (+ bias) (+ C)`, with
//! `W [n x k]` packed by [`super::pack_nk`] (PyTorch `[out, in]` weights).
//!
//! [`gemm_ex`] generalises the operands: `A` row-major, transposed or
//! gathered through a row index list; `W` any [`Panels`] view (e.g. a
//! row-major `[k x n]` buffer read in place); `C` rows optionally scattered
//! through an index list and scaled per row. The sparse convolution (gather
//! -> GEMM -> scatter-add) and the attention (`S^T = K Q^T`, `O = P V / sum`)
//! are single calls without copies.
//!
//! The tiles come from the kernel table ([`GemmKernels`], one tile chooser
//! per panel element type; the tile ABI is in `tile.rs`). The AVX-512
//! tiles read `A` in place; the other tiles pack `MR` rows of `A` into
//! `[k][MR]` (zero padded) first. Single-threaded: callers split rows into
//! tasks. Tile choice depends only on the shapes, never on the thread count.

pub use super::tile::Shape;
use super::tile::{Tile, TileChooser, Tiles};
use super::{kernels, Kernels, PackedMatrix, PanelElem, NR};
use crate::error::{Error, Result};

/// The f32 GEMM entries of the kernel table: the tile chooser for f32
/// panels and the one for IEEE-half panels (every tile widens half exactly,
/// so both give the same bits for the same values).
#[derive(Clone, Copy, Debug)]
pub struct GemmKernels {
    pub(crate) f32: TileChooser<f32>,
    pub(crate) f16: TileChooser<half::f16>,
}

/// The portable entries (4 x 16 tiles).
pub(crate) const PORTABLE: GemmKernels =
    GemmKernels { f32: super::generic::tiles::<f32>, f16: super::generic::tiles::<half::f16> };

/// Installs the AVX2 + FMA + F16C tiles.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut GemmKernels) {
    k.f32 = super::x86_64::tiles_avx2::<f32>;
    k.f16 = super::x86_64::tiles_avx2::<half::f16>;
}

/// Installs the AVX-512F tiles (shape-dependent, measured choices).
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut GemmKernels) {
    k.f32 = super::x86_64::tiles_avx512::<f32>;
    k.f16 = super::x86_64::tiles_avx512::<half::f16>;
}

/// Installs the NEON tiles.
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon(k: &mut GemmKernels) {
    k.f32 = super::aarch64::tiles_neon::<f32>;
    k.f16 = super::aarch64::tiles_neon::<half::f16>;
}

/// What happens after the product: `C = (A W^T + bias) [+ C_old]`, and
/// where its rows go.
#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue<'a> {
    /// Per-output-column bias (`n` floats).
    pub bias: Option<&'a [f32]>,
    /// Add the product to the existing `C` instead of overwriting it.
    pub accumulate: bool,
    /// Scatter: result row `i` goes to row `c_rows[i]` of `C` (else row `i`).
    pub c_rows: Option<&'a [u32]>,
    /// Row scale: result row `i` is multiplied by `row_scale[i]` before the
    /// bias (softmax normalisation).
    pub row_scale: Option<&'a [f32]>,
}

/// The left operand `A [m x k]`: element `(i, p)` at `data[r(i) ld + p]`
/// (row-major, `r(i) = rows[i]` when gathering, else `i`) or, when `trans`,
/// at `data[p ld + i]` (stored transposed; no gather).
#[derive(Clone, Copy, Debug)]
pub struct MatA<'a> {
    /// The elements.
    pub data: &'a [f32],
    /// Leading dimension (row stride of the storage).
    pub ld: usize,
    /// Storage holds `A^T` (`k` rows of `m`).
    pub trans: bool,
    /// Gather: row `i` of A is storage row `rows[i]` (row-major only).
    pub rows: Option<&'a [u32]>,
}

/// The right operand as column panels of [`NR`] output columns: element
/// `W[j][p]` (column `j` of the result, reduction index `p`) at
/// `data[(j / 16) panel_stride + p row_stride + j % 16]`. A [`PackedMatrix`]
/// has `row_stride = 16`, `panel_stride = 16 k`; a row-major `[k x n]` buffer
/// with `n % 16 == 0` is a view with `row_stride = n`, `panel_stride = 16`.
/// Elements are f32 or f16 ([`PanelElem`]; f16 is widened exactly on load).
#[derive(Clone, Copy, Debug)]
pub struct Panels<'a, E: PanelElem = f32> {
    /// The elements.
    pub data: &'a [E],
    /// Output columns.
    pub n: usize,
    /// Reduction length.
    pub k: usize,
    /// Distance between reduction steps within a panel (>= 16).
    pub row_stride: usize,
    /// Distance between panels.
    pub panel_stride: usize,
}

impl<'a, E: PanelElem> PackedMatrix<'a, E> {
    /// The panel view of a packed matrix.
    pub fn panels(&self) -> Panels<'a, E> {
        Panels { data: self.data, n: self.n, k: self.k, row_stride: NR, panel_stride: NR * self.k }
    }
}

/// Largest row tile of any packing kernel (sizes the `A` packing scratch).
pub const MR_MAX: usize = 8;

/// Scratch floats [`gemm`] needs for reduction length `k`.
pub const fn gemm_scratch_len(k: usize) -> usize {
    MR_MAX * k
}

/// The row-major f32 left operand `A [m x k]` of [`gemm`] and
/// [`super::gemm_i8`]: `m` rows of `k` floats (`k` is the weight's
/// reduction length), row `i` at `a[i lda .. i lda + k]`.
#[derive(Clone, Copy, Debug)]
pub struct RowsF32<'a> {
    /// Rows.
    pub m: usize,
    /// The values (at least `(m - 1) lda + k`).
    pub a: &'a [f32],
    /// Floats from one row's start to the next (`>= k`).
    pub lda: usize,
}

/// `C = A W^T (+ bias) (+ C)` for the `a.m` rows of `a` with a packed
/// weight matrix `w` (`n x k`, f32 or f16); `c` row `i` at `i ldc` (`n`
/// floats). `scratch` holds [`gemm_scratch_len`]`(k)` floats. Errors (never
/// panics) when a slice is too short for the stated shapes.
pub fn gemm<E: PanelElem>(
    a: RowsF32<'_>,
    w: &PackedMatrix<'_, E>,
    c: &mut [f32],
    ldc: usize,
    epi: Epilogue<'_>,
    scratch: &mut [f32],
) -> Result<()> {
    gemm_on(kernels(), a, w, c, ldc, epi, scratch)
}

/// [`gemm`] with the tiles of a chosen table (e.g. one of
/// [`super::runnable_tables`], or `KernelSet::Avx2.table()`).
pub fn gemm_on<E: PanelElem>(
    kern: &Kernels,
    a: RowsF32<'_>,
    w: &PackedMatrix<'_, E>,
    c: &mut [f32],
    ldc: usize,
    epi: Epilogue<'_>,
    scratch: &mut [f32],
) -> Result<()> {
    let RowsF32 { m, a, lda } = a;
    let a = MatA { data: a, ld: lda, trans: false, rows: None };
    let p = Product { m, a, w: w.panels(), epi, shape: Shape::Tall };
    gemm_ex(kern, p, c, ldc, scratch)
}

/// One product `C = A W^T (+ bias) (+ C)` of `m` rows: everything of a
/// GEMM call but the output and the scratch.
#[derive(Clone, Copy, Debug)]
pub struct Product<'a, E: PanelElem = f32> {
    /// Rows of `A` (and of the result).
    pub m: usize,
    /// The left operand `A [m x k]`.
    pub a: MatA<'a>,
    /// The right operand `W [n x k]` as panels (f32 or f16).
    pub w: Panels<'a, E>,
    /// Bias, accumulation, scattered or scaled rows.
    pub epi: Epilogue<'a>,
    /// Tile family ([`Shape::Tall`] unless few rows and a wide output).
    pub shape: Shape,
}

/// The general entry: any [`MatA`], any [`Panels`] view, a tile family
/// (all in `p`), the tiles of table `kern` (usually [`kernels()`]); `c`
/// row `i` of the result at `i ldc` (or `c_rows[i] ldc`).
pub fn gemm_ex<E: PanelElem>(
    kern: &Kernels,
    p: Product<'_, E>,
    c: &mut [f32],
    ldc: usize,
    scratch: &mut [f32],
) -> Result<()> {
    // SAFETY: `c` is an exclusive borrow of `c.len()` floats.
    unsafe { gemm_ex_raw(kern, p, c.as_mut_ptr(), c.len(), ldc, scratch) }
}

/// [`gemm_ex`] writing through a raw `C` of `c_len` floats, for tasks that
/// share one output buffer.
///
/// # Safety
/// `c .. c + c_len` must be valid for reads and writes, and no other thread
/// may access the elements this call writes (rows `c_rows[i]` or `i`,
/// columns `0 .. n` at stride `ldc`) while it runs.
pub unsafe fn gemm_ex_raw<E: PanelElem>(
    kern: &Kernels,
    p: Product<'_, E>,
    c: *mut f32,
    c_len: usize,
    ldc: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let Product { m, a, w, epi, shape } = p;
    let (n, k) = (w.n, w.k);
    if m == 0 || n == 0 {
        return Ok(());
    }
    let a_rows = index_span("gemm.a_rows", a.rows, m)?;
    let c_rows = index_span("gemm.c_rows", epi.c_rows, m)?;
    if a.trans && a.rows.is_some() {
        return Err(Error::BadConfig { field: "gemm.a_rows", reason: "cannot gather a transposed A" });
    }
    if k > 0 {
        let (need, ok) = if a.trans { ((k - 1) * a.ld + m, a.ld >= m) } else { ((a_rows - 1) * a.ld + k, a.ld >= k) };
        check("gemm.a", a.data.len(), need, ok)?;
        let panels = n.div_ceil(NR);
        let last = (panels - 1) * w.panel_stride + (k - 1) * w.row_stride + NR;
        check("gemm.w", w.data.len(), last, w.row_stride >= NR)?;
    }
    check("gemm.c", c_len, (c_rows - 1) * ldc + n, ldc >= n)?;
    if let Some(r) = epi.row_scale {
        check("gemm.row_scale", r.len(), m, true)?;
    }
    check("gemm.scratch", scratch.len(), gemm_scratch_len(k), true)?;
    if let Some(b) = epi.bias {
        check("gemm.bias", b.len(), n, true)?;
    }
    let t = E::tiles(&kern.gemm)(shape, n, a.rows.is_some(), a.trans);
    // SAFETY: the checks above bound every access; the caller guarantees
    // exclusivity of the written elements.
    unsafe { drive(p, c, ldc, scratch, t) };
    Ok(())
}

/// Rows of storage an (optionally indexed) operand of `m` rows touches.
fn index_span(what: &'static str, rows: Option<&[u32]>, m: usize) -> Result<usize> {
    match rows {
        None => Ok(m),
        Some(r) if r.len() < m => Err(Error::ShapeMismatch { what, expected: m, got: r.len() }),
        Some(r) => Ok(r[..m].iter().map(|&i| i as usize + 1).max().unwrap_or(1)),
    }
}

fn check(what: &'static str, got: usize, expected: usize, stride_ok: bool) -> Result<()> {
    if got < expected || !stride_ok {
        return Err(Error::ShapeMismatch { what, expected, got });
    }
    Ok(())
}

/// # Safety
/// `c` covers every element the shapes address (checked by `gemm_ex_raw`)
/// and is not written by anyone else meanwhile.
unsafe fn drive<E: PanelElem>(p: Product<'_, E>, c: *mut f32, ldc: usize, scratch: &mut [f32], t: Tiles<E>) {
    let Product { m, a, w, epi, .. } = p;
    let (n, k) = (w.n, w.k);
    let panels = n.div_ceil(NR);
    let ap = &mut scratch[..if t.direct { 0 } else { t.mr * k }];
    let (a_rs, a_cs) = if !t.direct {
        (1, t.mr)
    } else if a.trans {
        (1, a.ld)
    } else {
        (a.ld, 1)
    };
    let mut r0 = 0;
    while r0 < m {
        let mr = t.mr.min(m - r0);
        let (a_ptr, a_idx) = if !t.direct {
            pack_a(&a, r0, mr, k, t.mr, ap);
            (ap.as_ptr(), core::ptr::null())
        } else if let Some(rows) = a.rows {
            (a.data.as_ptr(), rows[r0..].as_ptr())
        } else {
            // In bounds whenever k > 0 (checked by `gemm_ex`); never read when k == 0.
            (a.data.as_ptr().wrapping_add(r0 * a_rs), core::ptr::null())
        };
        let (c_base, c_idx) = match epi.c_rows {
            Some(rows) => (c, rows[r0..].as_ptr()),
            None => (c.wrapping_add(r0 * ldc), core::ptr::null()),
        };
        let row_scale = epi.row_scale.map_or(core::ptr::null(), |r| r[r0..].as_ptr());
        let mut jp = 0;
        while jp < panels {
            let np = if jp + t.np <= panels { t.np } else { 1 };
            let f = if np == t.np { t.wide } else { t.one };
            let col = jp * NR;
            let nc = (np * NR).min(n - col);
            let tile = Tile {
                k,
                ap: a_ptr,
                a_rs,
                a_cs,
                a_idx,
                bp: if k == 0 { w.data.as_ptr() } else { w.data[jp * w.panel_stride..].as_ptr() },
                brow: w.row_stride,
                bpanel: w.panel_stride,
                c: c_base.wrapping_add(col),
                ldc,
                c_idx,
                mr,
                nc,
                bias: epi.bias.map_or(core::ptr::null(), |b| b[col..].as_ptr()),
                row_scale,
                accumulate: epi.accumulate,
            };
            // SAFETY: `gemm_ex` checked that `a`, `c`, `w` and the bias cover
            // the stated shapes: the tile reads `np <= panels - jp` panels of
            // `k` steps from `bp`, rows `< mr` of A (packed or in place), and touches
            // rows `< mr`, columns `< nc` of `c` (inside `(m-1) ldc + n`).
            unsafe { f(&tile) };
            jp += np;
        }
        r0 += t.mr;
    }
}

/// `dst[p MR + i] = A(r0 + i, p)` for `i < mr`, zero for `mr <= i < MR`.
fn pack_a(a: &MatA<'_>, r0: usize, mr: usize, k: usize, mr_tile: usize, dst: &mut [f32]) {
    let row = |i: usize| a.rows.map_or(i, |r| r[i] as usize);
    if a.trans {
        for p in 0..k {
            let src = &a.data[p * a.ld + r0..p * a.ld + r0 + mr];
            let d = &mut dst[p * mr_tile..p * mr_tile + mr_tile];
            d[..mr].copy_from_slice(src);
            d[mr..].fill(0.0);
        }
        return;
    }
    for i in 0..mr_tile {
        if i < mr {
            let r = row(r0 + i);
            let src = &a.data[r * a.ld..r * a.ld + k];
            for (p, &v) in src.iter().enumerate() {
                dst[p * mr_tile + i] = v;
            }
        } else {
            for p in 0..k {
                dst[p * mr_tile + i] = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{pack_nk, packed_len};
    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    /// The oracle: plain sequential sums.
    fn naive(m: usize, n: usize, k: usize, a: &[f32], w: &[f32], bias: Option<&[f32]>, c0: Option<&[f32]>) -> Vec<f32> {
        let mut out = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f32;
                for p in 0..k {
                    s += a[i * k + p] * w[j * k + p];
                }
                if let Some(b) = bias {
                    s += b[j];
                }
                if let Some(c) = c0 {
                    s += c[i * n + j];
                }
                out[i * n + j] = s;
            }
        }
        out
    }

    fn run(m: usize, n: usize, k: usize, seed: u32, with_bias: bool, acc: bool) -> (Vec<f32>, Vec<f32>) {
        run_on(kernels(), m, n, k, seed, with_bias, acc)
    }

    fn run_on(
        kern: &Kernels,
        m: usize,
        n: usize,
        k: usize,
        seed: u32,
        with_bias: bool,
        acc: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut x = seed.wrapping_mul(2654435761) | 1;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x % 2001) as f32 / 1000.0 - 1.0
        };
        let a: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
        let w: Vec<f32> = (0..n * k).map(|_| rnd()).collect();
        let bias: Vec<f32> = (0..n).map(|_| rnd()).collect();
        let c0: Vec<f32> = (0..m * n).map(|_| rnd()).collect();
        let mut packed = vec![0.0; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed);
        let pm = PackedMatrix { data: &packed, n, k };
        let mut c = c0.clone();
        let mut scratch = vec![0.0; gemm_scratch_len(k)];
        let epi = Epilogue { bias: with_bias.then_some(&bias[..]), accumulate: acc, c_rows: None, row_scale: None };
        gemm_on(kern, RowsF32 { m, a: &a, lda: k }, &pm, &mut c, n, epi, &mut scratch).unwrap();
        let want = naive(m, n, k, &a, &w, with_bias.then_some(&bias[..]), acc.then_some(&c0[..]));
        (c, want)
    }

    fn close(got: &[f32], want: &[f32], k: usize) -> bool {
        let tol = 1e-6 * (k as f32 + 4.0) * 4.0;
        got.iter().zip(want).all(|(g, w)| (g - w).abs() <= tol * w.abs().max(1.0))
    }

    #[test]
    fn shapes_around_tile_edges() {
        for &(m, n, k) in &[(1, 1, 1), (13, 17, 3), (29, 16, 40), (15, 33, 7), (28, 48, 16), (3, 100, 0), (57, 64, 130)]
        {
            for &(b, acc) in &[(false, false), (true, false), (true, true), (false, true)] {
                let (got, want) = run(m, n, k, (m * 31 + n * 7 + k) as u32, b, acc);
                assert!(close(&got, &want, k), "{m}x{n}x{k} bias {b} acc {acc}");
            }
        }
    }

    #[test]
    fn rows_do_not_depend_on_their_tile() {
        // Row i of a big product equals the same row computed alone.
        let (m, n, k) = (45, 40, 33);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 11 % 97) as f32 - 48.0) / 9.0).collect();
        let mut packed = vec![0.0; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed);
        let pm = PackedMatrix { data: &packed, n, k };
        let mut scratch = vec![0.0; gemm_scratch_len(k)];
        let mut all = vec![0.0; m * n];
        gemm(RowsF32 { m, a: &a, lda: k }, &pm, &mut all, n, Epilogue::default(), &mut scratch).unwrap();
        for i in 0..m {
            let mut one = vec![0.0; n];
            gemm(RowsF32 { m: 1, a: &a[i * k..], lda: k }, &pm, &mut one, n, Epilogue::default(), &mut scratch)
                .unwrap();
            assert_eq!(&all[i * n..i * n + n], &one[..]);
        }
    }

    #[test]
    fn transposed_a_and_row_major_views() {
        // C [m x n] = A B with A stored transposed ([k x m]) and B row-major
        // [k x n] used directly as a panel view; every ISA and shape.
        for &(m, n, k) in &[(16usize, 64usize, 100usize), (5, 32, 17), (16, 48, 1), (9, 16, 33)] {
            let at: Vec<f32> = (0..k * m).map(|i| ((i * 29 % 53) as f32 - 26.0) / 13.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 17 % 41) as f32 - 20.0) / 11.0).collect();
            let mut want = vec![0.0f32; m * n];
            for i in 0..m {
                for j in 0..n {
                    want[i * n + j] = (0..k).map(|p| at[p * m + i] * b[p * n + j]).fold(0.0, |s, x| s + x);
                }
            }
            let w = Panels { data: &b, n, k, row_stride: n, panel_stride: NR };
            for kern in crate::kernels::runnable_tables("gemm") {
                for shape in [Shape::Tall, Shape::Short] {
                    let mut c = vec![0.0; m * n];
                    let mut s = vec![0.0; gemm_scratch_len(k)];
                    let a = MatA { data: &at, ld: m, trans: true, rows: None };
                    gemm_ex(kern, Product { m, a, w, epi: Epilogue::default(), shape }, &mut c, n, &mut s).unwrap();
                    assert!(close(&c, &want, k), "{:?} {shape:?} {m}x{n}x{k}", kern.set);
                }
            }
        }
    }

    #[test]
    fn gathered_rows_and_scattered_outputs() {
        let (rows_a, n, k, m) = (40usize, 37usize, 21usize, 29usize);
        let a: Vec<f32> = (0..rows_a * k).map(|i| ((i * 31 % 47) as f32 - 23.0) / 11.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 7 % 29) as f32 - 14.0) / 9.0).collect();
        let mut packed = vec![0.0; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed);
        let pm = PackedMatrix { data: &packed, n, k };
        let a_rows: Vec<u32> = (0..m as u32).map(|i| (i * 13 + 5) % rows_a as u32).collect();
        let c_rows: Vec<u32> = (0..m as u32).map(|i| (i * 17 + 3) % 31 * 2).collect(); // distinct, < 62
        let c0: Vec<f32> = (0..62 * n).map(|i| (i % 5) as f32).collect();
        for kern in crate::kernels::runnable_tables("gemm") {
            let mut c = c0.clone();
            let mut s = vec![0.0; gemm_scratch_len(k)];
            let am = MatA { data: &a, ld: k, trans: false, rows: Some(&a_rows) };
            let epi = Epilogue { bias: None, accumulate: true, c_rows: Some(&c_rows), row_scale: None };
            gemm_ex(kern, Product { m, a: am, w: pm.panels(), epi, shape: Shape::Tall }, &mut c, n, &mut s).unwrap();
            let mut want = c0.clone();
            for i in 0..m {
                for j in 0..n {
                    let dot = (0..k).fold(0.0f32, |acc, p| acc + a[a_rows[i] as usize * k + p] * w[j * k + p]);
                    want[c_rows[i] as usize * n + j] += dot;
                }
            }
            assert!(close(&c, &want, k), "{:?}", kern.set);
        }
        // Row scale (softmax normalisation), with a transposed A and a 16-lane
        // panel view whose rows are wider than n (attention's P V).
        let (mq, len, d) = (23usize, 50usize, 8usize);
        let st: Vec<f32> = (0..len * 32).map(|i| ((i * 13 % 17) as f32) / 17.0).collect();
        let v: Vec<f32> = (0..len * 3 * d + NR).map(|i| ((i * 5 % 11) as f32 - 5.0) / 3.0).collect();
        let scale: Vec<f32> = (0..mq).map(|i| 1.0 / (i as f32 + 1.5)).collect();
        let rows: Vec<u32> = (0..mq as u32).map(|i| (i * 7) % 29).collect();
        for kern in crate::kernels::runnable_tables("gemm") {
            let mut out = vec![0.0f32; 29 * 24];
            let a = MatA { data: &st, ld: 32, trans: true, rows: None };
            let w = Panels { data: &v[2 * d..], n: d, k: len, row_stride: 3 * d, panel_stride: NR };
            let epi = Epilogue { bias: None, accumulate: false, c_rows: Some(&rows), row_scale: Some(&scale) };
            let mut s = vec![0.0; gemm_scratch_len(len)];
            let p = Product { m: mq, a, w, epi, shape: Shape::Tall };
            // SAFETY: `out` is exclusively borrowed for the call.
            unsafe { gemm_ex_raw(kern, p, out.as_mut_ptr().add(8), out.len() - 8, 24, &mut s) }.unwrap();
            for q in 0..mq {
                for j in 0..d {
                    let dot = (0..len).fold(0.0f32, |acc, p| acc + st[p * 32 + q] * v[p * 3 * d + 2 * d + j]);
                    let got = out[rows[q] as usize * 24 + 8 + j];
                    assert!((got - dot * scale[q]).abs() < 1e-4, "{:?} q {q} j {j}", kern.set);
                }
            }
        }
        // An index past the data is an error, not a read out of bounds.
        let bad = [rows_a as u32];
        let am = MatA { data: &a, ld: k, trans: false, rows: Some(&bad) };
        let mut c = vec![0.0; n];
        let mut s = vec![0.0; gemm_scratch_len(k)];
        let p = Product { m: 1, a: am, w: pm.panels(), epi: Epilogue::default(), shape: Shape::Tall };
        assert!(gemm_ex(kernels(), p, &mut c, n, &mut s).is_err());
    }

    #[test]
    fn f16_panels_give_the_bits_of_their_f32_values() {
        // Weights rounded to f16 (normals, subnormals, signed zeros, the
        // largest half), packed once as f16 and once widened to f32: every
        // ISA and tile family (12 x 32, 8 x 48, 12 x 16, gathered 8-row
        // tiles, scattered and accumulating epilogues) gives the same bits.
        use half::f16;
        let specials = [6.1e-5f32, 5.96e-8, -3.0e-6, 0.0, -0.0, 65504.0, -1.0e-3];
        for &(m, n, k, gather) in &[
            (30usize, 64usize, 40usize, false),
            (17, 48, 32, false),
            (13, 16, 7, false),
            (29, 37, 21, true),
            (25, 48, 64, true),
            (3, 5, 1, false),
        ] {
            let rows_a = m + 11;
            let a: Vec<f32> = (0..rows_a * k).map(|i| ((i * 31 % 47) as f32 - 23.0) / 11.0).collect();
            let w: Vec<f32> =
                (0..n * k)
                    .map(|i| {
                        if i % 13 == 0 {
                            specials[i / 13 % specials.len()]
                        } else {
                            ((i * 7 % 29) as f32 - 14.0) / 9.3
                        }
                    })
                    .collect();
            let wh: Vec<f32> = w.iter().map(|&v| f16::from_f32(v).to_f32()).collect();
            let mut p32 = vec![0.0f32; packed_len(n, k)];
            pack_nk(&wh, n, k, k, &mut p32);
            let mut p16 = vec![f16::ZERO; packed_len(n, k)];
            pack_nk(&w, n, k, k, &mut p16);
            assert!(p16.iter().zip(&p32).all(|(h, f)| h.to_f32().to_bits() == f.to_bits()));
            let bias: Vec<f32> = (0..n).map(|j| j as f32 / 7.0 - 2.0).collect();
            let a_rows: Vec<u32> = (0..m as u32).map(|i| (i * 13 + 5) % rows_a as u32).collect();
            let c_rows: Vec<u32> = (0..m as u32).map(|i| (i * 17 + 3) % m as u32).collect();
            let distinct = {
                let mut r = c_rows.clone();
                r.sort_unstable();
                r.dedup();
                r.len() == m
            };
            for kern in crate::kernels::runnable_tables("gemm") {
                let run_with = |p: Panels<'_, f32>, q: Panels<'_, f16>| {
                    let am = MatA { data: &a, ld: k, trans: false, rows: gather.then_some(&a_rows[..]) };
                    let epi = Epilogue {
                        bias: Some(&bias),
                        accumulate: gather,
                        c_rows: (gather && distinct).then_some(&c_rows[..]),
                        row_scale: None,
                    };
                    let c0: Vec<f32> = (0..m * n).map(|i| (i % 5) as f32 - 2.0).collect();
                    let (mut c1, mut c2) = (c0.clone(), c0);
                    let mut s = vec![0.0; gemm_scratch_len(k)];
                    gemm_ex(kern, Product { m, a: am, w: p, epi, shape: Shape::Tall }, &mut c1, n, &mut s).unwrap();
                    gemm_ex(kern, Product { m, a: am, w: q, epi, shape: Shape::Tall }, &mut c2, n, &mut s).unwrap();
                    (c1, c2)
                };
                let pm32 = PackedMatrix { data: &p32[..], n, k };
                let pm16 = PackedMatrix { data: &p16[..], n, k };
                let (c32, c16) = run_with(pm32.panels(), pm16.panels());
                assert!(
                    c32.iter().zip(&c16).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{:?} {m}x{n}x{k} {gather}",
                    kern.set
                );
                if !gather {
                    let mut c = vec![0.0; m * n];
                    let mut s = vec![0.0; gemm_scratch_len(k)];
                    gemm_on(kern, RowsF32 { m, a: &a, lda: k }, &pm16, &mut c, n, Epilogue::default(), &mut s).unwrap();
                    let want = naive(m, n, k, &a, &wh, None, None);
                    assert!(close(&c, &want, k), "{:?} {m}x{n}x{k} vs oracle", kern.set);
                }
            }
        }
    }

    #[test]
    fn short_slices_are_errors() {
        let pm = PackedMatrix { data: &[0.0; 16], n: 1, k: 1 };
        let mut c = [0.0; 1];
        let mut s = [0.0; MR_MAX];
        assert!(gemm(RowsF32 { m: 2, a: &[1.0], lda: 1 }, &pm, &mut c, 1, Epilogue::default(), &mut s).is_err());
    }

    /// The AVX2 tiles that read `A` in place (strided, transposed,
    /// gathered) give the bits of the packing tile on the same product,
    /// with every epilogue (bias, accumulate, scattered and scaled rows,
    /// partial row and column tiles) and f16 panels.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_in_place_tiles_give_the_packed_tiles_bits() {
        use super::super::x86_64::{tile_avx2, tile_avx2_direct};
        use half::f16;
        if !(std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("f16c"))
        {
            std::eprintln!("no AVX2 + FMA + F16C on this CPU: nothing to compare");
            return;
        }
        fn both<E: PanelElem>(p: Product<'_, E>, c0: &[f32], ldc: usize, direct: Tiles<E>) -> (Vec<f32>, Vec<f32>) {
            let packed = Tiles { mr: 6, np: 1, wide: tile_avx2::<6, E>, one: tile_avx2::<6, E>, direct: false };
            let mut s = vec![0.0; gemm_scratch_len(p.w.k)];
            let (mut c1, mut c2) = (c0.to_vec(), c0.to_vec());
            // SAFETY: the shapes below fit the buffers (as gemm_ex checks for
            // its own calls), each `c` exclusively borrowed.
            unsafe {
                drive(p, c1.as_mut_ptr(), ldc, &mut s, packed);
                drive(p, c2.as_mut_ptr(), ldc, &mut s, direct);
            }
            (c1, c2)
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for &(m, n, k) in &[(1usize, 5usize, 1usize), (13, 16, 7), (29, 37, 21), (64, 64, 16), (17, 9, 130)] {
            let rows_a = m + 7;
            let a: Vec<f32> = (0..rows_a * k).map(|i| ((i * 31 % 47) as f32 - 23.0) / 11.0).collect();
            let w: Vec<f32> = (0..n * k).map(|i| ((i * 7 % 29) as f32 - 14.0) / 9.3).collect();
            let mut p32 = vec![0.0f32; packed_len(n, k)];
            pack_nk(&w, n, k, k, &mut p32);
            let mut p16 = vec![f16::ZERO; packed_len(n, k)];
            pack_nk(&w, n, k, k, &mut p16);
            let bias: Vec<f32> = (0..n).map(|j| j as f32 / 7.0 - 2.0).collect();
            let scale: Vec<f32> = (0..m).map(|i| 1.0 / (i as f32 + 1.5)).collect();
            let a_rows: Vec<u32> = (0..m as u32).map(|i| (i * 13 + 5) % rows_a as u32).collect();
            let c_rows: Vec<u32> = (0..m as u32).rev().collect();
            let c0: Vec<f32> = (0..m * n).map(|i| (i % 5) as f32 - 2.0).collect();
            // A stored transposed ([k x m], ld m + 3).
            let at: Vec<f32> = (0..k * (m + 3)).map(|i| ((i * 29 % 53) as f32 - 26.0) / 13.0).collect();
            for (bias_on, acc, scatter, scaled) in [
                (false, false, false, false),
                (true, false, true, false),
                (true, true, false, true),
                (false, true, true, true),
            ] {
                let epi = Epilogue {
                    bias: bias_on.then_some(&bias[..]),
                    accumulate: acc,
                    c_rows: scatter.then_some(&c_rows[..]),
                    row_scale: scaled.then_some(&scale[..]),
                };
                let plain = MatA { data: &a, ld: k, trans: false, rows: None };
                let gathered = MatA { rows: Some(&a_rows), ..plain };
                let trans = MatA { data: &at, ld: m + 3, trans: true, rows: None };
                for (am, label) in [(plain, "in place"), (gathered, "gathered"), (trans, "transposed")] {
                    let pm32 = PackedMatrix { data: &p32[..], n, k };
                    let pm16 = PackedMatrix { data: &p16[..], n, k };
                    let d32 = match (am.rows.is_some(), am.trans) {
                        (true, _) => tile_avx2_direct::<6, true, false, f32>,
                        (_, true) => tile_avx2_direct::<6, false, true, f32>,
                        _ => tile_avx2_direct::<6, false, false, f32>,
                    };
                    let d16 = match (am.rows.is_some(), am.trans) {
                        (true, _) => tile_avx2_direct::<6, true, false, f16>,
                        (_, true) => tile_avx2_direct::<6, false, true, f16>,
                        _ => tile_avx2_direct::<6, false, false, f16>,
                    };
                    let p = Product { m, a: am, w: pm32.panels(), epi, shape: Shape::Tall };
                    let (want, got) = both(p, &c0, n, Tiles { mr: 6, np: 1, wide: d32, one: d32, direct: true });
                    assert_eq!(bits(&got), bits(&want), "{label} {m}x{n}x{k} {epi:?}");
                    if !acc && !scaled && !bias_on && !scatter && !am.trans && am.rows.is_none() {
                        let oracle = naive(m, n, k, &a, &w, None, None);
                        assert!(close(&got, &oracle, k), "{label} {m}x{n}x{k} vs oracle");
                    }
                    let p = Product { m, a: am, w: pm16.panels(), epi, shape: Shape::Tall };
                    let (want, got) = both(p, &c0, n, Tiles { mr: 6, np: 1, wide: d16, one: d16, direct: true });
                    assert_eq!(bits(&got), bits(&want), "{label} f16 {m}x{n}x{k}");
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn simd_matches_generic_oracle(m in 1usize..70, n in 1usize..70, k in 0usize..70, seed in 0u32..1000, b: bool, acc: bool) {
            let (got, want) = run(m, n, k, seed, b, acc);
            prop_assert!(close(&got, &want, k));
            for other in crate::kernels::runnable_tables("gemm proptest") {
                let (g2, _) = run_on(other, m, n, k, seed, b, acc);
                prop_assert!(close(&g2, &want, k));
            }
        }
    }
}
