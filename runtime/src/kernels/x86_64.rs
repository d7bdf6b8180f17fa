//! x86_64 kernels: AVX-512F and AVX2+FMA GEMM tiles and the softmax exponential.
//!
//! Installed in the AVX2 and AVX-512 rows of the kernel table
//! (`fill_avx2` / `fill_avx512` of each op family); tested against the
//! generic kernels per table (the families' conformance tests).

use super::tile::{Shape, Tile, Tiles};
use super::{PanelElem, NR};
use core::arch::x86_64::*;

/// The AVX-512 sets' tile choice (their `gemm` table entry).
pub(crate) fn tiles_avx512<E: PanelElem>(shape: Shape, n: usize, gather: bool, trans: bool) -> Tiles<E> {
    use self::tile_avx512 as t;
    // Measured on an AVX-512 Xeon (kernels bench): 12 x 32 for most
    // products, 8 x 48 for the per-head qkv (n = 48), 6 x 64 for the
    // few-row attention product; gathered rows (one pointer register
    // each) use 8-row tiles.
    if gather {
        if n == 3 * NR {
            Tiles { mr: 8, np: 3, wide: t::<8, 3, true, false, E>, one: t::<8, 1, true, false, E>, direct: true }
        } else {
            Tiles { mr: 8, np: 2, wide: t::<8, 2, true, false, E>, one: t::<8, 1, true, false, E>, direct: true }
        }
    } else if trans {
        if n <= NR {
            Tiles { mr: 16, np: 1, wide: t::<16, 1, false, true, E>, one: t::<16, 1, false, true, E>, direct: true }
        } else {
            Tiles { mr: 6, np: 4, wide: t::<6, 4, false, true, E>, one: t::<6, 1, false, true, E>, direct: true }
        }
    } else if shape == Shape::Short && n > NR {
        Tiles { mr: 6, np: 4, wide: t::<6, 4, false, false, E>, one: t::<6, 1, false, false, E>, direct: true }
    } else if n <= NR {
        Tiles { mr: 12, np: 1, wide: t::<12, 1, false, false, E>, one: t::<12, 1, false, false, E>, direct: true }
    } else if n == 3 * NR {
        Tiles { mr: 8, np: 3, wide: t::<8, 3, false, false, E>, one: t::<8, 1, false, false, E>, direct: true }
    } else {
        Tiles { mr: 12, np: 2, wide: t::<12, 2, false, false, E>, one: t::<12, 1, false, false, E>, direct: true }
    }
}

/// AVX-512 tile: `MR` rows x `NP` panels of 16 columns, one zmm per panel
/// row (f16 panels widened by `vcvtph2ps` as they load).
///
/// # Safety
/// AVX-512F must be available; the pointers in `t` must cover rows `< t.mr`
/// of A (strides `a_rs`, `a_cs`), `NP` panels of `k` steps of 16 elements (`t.brow` apart, panels `t.bpanel` apart), `t.mr` rows
/// by `t.nc` columns of C and, when non-null, `t.nc` bias values.
#[target_feature(enable = "avx512f")]
#[allow(clippy::needless_range_loop)] // const-bounded index loops keep `acc` in registers
pub(crate) unsafe fn tile_avx512<
    const MR: usize,
    const NP: usize,
    const GATHER: bool,
    const TRANS: bool,
    E: PanelElem,
>(
    t: &Tile<E>,
) {
    // Rows past `mr` re-read the last valid row; their results are not stored.
    // Contiguous rows are written as base + i a_rs so the compiler can use
    // scaled addressing instead of one register per row; a full transposed
    // tile gets constant offsets (its own copy of the loop).
    let last = t.mr.max(1) - 1;
    // SAFETY (all row pointers): rows < mr of A lie inside the caller's A.
    let acc = if TRANS && t.mr == MR {
        unsafe { kloop::<MR, NP, E>(t, core::array::from_fn(|i| t.ap.add(i))) }
    } else if GATHER {
        unsafe { kloop::<MR, NP, E>(t, core::array::from_fn(|i| t.a_row(i))) }
    } else if TRANS {
        unsafe { kloop::<MR, NP, E>(t, core::array::from_fn(|i| t.ap.add(i.min(last)))) }
    } else {
        unsafe { kloop::<MR, NP, E>(t, core::array::from_fn(|i| t.ap.add(i.min(last) * t.a_rs))) }
    };
    // Only tiny, fully unrolled loops touch `acc`, so it stays in registers.
    let full = t.mr == MR && t.nc == NP * NR && t.c_idx.is_null() && t.row_scale.is_null();
    if full {
        // SAFETY: a full contiguous tile: rows < MR, columns < NP 16 of C.
        unsafe { store_full::<MR, NP, E>(t, &acc) };
        return;
    }
    let mut tile = [[[0.0f32; NR]; NP]; MR];
    for i in 0..MR {
        for q in 0..NP {
            // SAFETY: tile[i][q] holds 16 floats.
            unsafe { _mm512_storeu_ps(tile[i][q].as_mut_ptr(), acc[i][q]) };
        }
    }
    // SAFETY: the tile's C description covers rows < mr, columns < nc.
    unsafe { store_partial(t, &tile) };
}

/// The reduction loop of a tile: `acc[i][q] = sum_p A(i, p) W(p, panel q)`.
///
/// # Safety
/// AVX-512F; `rows[i]` start valid A rows (stepping `t.a_cs`), `t.bp` valid
/// panels (see [`tile_avx512`]).
#[inline(always)]
unsafe fn kloop<const MR: usize, const NP: usize, E: PanelElem>(
    t: &Tile<E>,
    mut rows: [*const f32; MR],
) -> [[__m512; NP]; MR] {
    // SAFETY (whole function): the caller's contract.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); NP]; MR];
        let mut bp = t.bp;
        for _ in 0..t.k {
            let mut bv = [_mm512_setzero_ps(); NP];
            for (q, b) in bv.iter_mut().enumerate() {
                *b = load16(bp.add(q * t.bpanel));
            }
            for (row, a) in acc.iter_mut().zip(rows.iter()) {
                let av = _mm512_set1_ps(**a);
                for (s, b) in row.iter_mut().zip(bv.iter()) {
                    *s = _mm512_fmadd_ps(av, *b, *s);
                }
            }
            for a in rows.iter_mut() {
                *a = a.add(t.a_cs);
            }
            bp = bp.add(t.brow);
        }
        acc
    }
}

/// 16 panel elements from `p` as f32 (f16 widened exactly).
///
/// # Safety
/// AVX-512F; `p` covers 16 elements.
#[inline(always)]
unsafe fn load16<E: PanelElem>(p: *const E) -> __m512 {
    // SAFETY: the caller's contract; `E` is f16 exactly when HALF.
    unsafe {
        if E::HALF {
            _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
        } else {
            _mm512_loadu_ps(p as *const f32)
        }
    }
}

/// Epilogue of a full, contiguous tile without row scale, from registers.
///
/// # Safety
/// AVX-512F; `t` describes `MR` rows by `NP 16` columns of C (and bias).
#[inline(always)]
#[allow(clippy::needless_range_loop)] // const-bounded index loops: fully unrolled, `acc` stays in registers
unsafe fn store_full<const MR: usize, const NP: usize, E>(t: &Tile<E>, acc: &[[__m512; NP]; MR]) {
    // SAFETY (whole function): the caller's contract.
    unsafe {
        let mut bias = [_mm512_setzero_ps(); NP];
        if !t.bias.is_null() {
            for (q, b) in bias.iter_mut().enumerate() {
                *b = _mm512_loadu_ps(t.bias.add(q * NR));
            }
        }
        match (t.bias.is_null(), t.accumulate) {
            (true, false) => {
                for i in 0..MR {
                    for q in 0..NP {
                        _mm512_storeu_ps(t.c.add(i * t.ldc + q * NR), acc[i][q]);
                    }
                }
            }
            (false, false) => {
                for i in 0..MR {
                    for q in 0..NP {
                        _mm512_storeu_ps(t.c.add(i * t.ldc + q * NR), _mm512_add_ps(acc[i][q], bias[q]));
                    }
                }
            }
            (true, true) => {
                for i in 0..MR {
                    for q in 0..NP {
                        let d = t.c.add(i * t.ldc + q * NR);
                        _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), acc[i][q]));
                    }
                }
            }
            (false, true) => {
                for i in 0..MR {
                    for q in 0..NP {
                        let d = t.c.add(i * t.ldc + q * NR);
                        _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), _mm512_add_ps(acc[i][q], bias[q])));
                    }
                }
            }
        }
    }
}

/// General epilogue (partial rows or columns, scattered rows, row scale)
/// from a stack copy of the accumulators; same operations as `store_full`.
///
/// # Safety
/// AVX-512F; `t` describes rows `< t.mr`, columns `< t.nc` of C (and bias,
/// row scale).
#[target_feature(enable = "avx512f")]
unsafe fn store_partial<const MR: usize, const NP: usize, E>(t: &Tile<E>, tile: &[[[f32; NR]; NP]; MR]) {
    for (i, row) in tile.iter().enumerate().take(t.mr) {
        // SAFETY: row i < mr of C; the row scale (if any) covers rows < mr.
        let (crow, scale) = unsafe { (t.c_row(i), if t.row_scale.is_null() { 1.0 } else { *t.row_scale.add(i) }) };
        for (q, part) in row.iter().enumerate() {
            let col = q * NR;
            if col >= t.nc {
                break;
            }
            let nv = t.nc - col;
            let mask: __mmask16 = if nv >= 16 { 0xffff } else { (1u16 << nv) - 1 };
            // SAFETY: part holds 16 floats; masked lanes are never touched,
            // unmasked ones lie inside the bias (nc values) and row i of C.
            unsafe {
                let mut v = _mm512_loadu_ps(part.as_ptr());
                if !t.row_scale.is_null() {
                    v = _mm512_mul_ps(v, _mm512_set1_ps(scale));
                }
                if !t.bias.is_null() {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mask, t.bias.add(col)));
                }
                let dst = crow.add(col);
                if t.accumulate {
                    v = _mm512_add_ps(_mm512_maskz_loadu_ps(mask, dst), v);
                }
                _mm512_mask_storeu_ps(dst, mask, v);
            }
        }
    }
}

/// Products with at most this many output columns read `A` in place on
/// AVX2: packing `MR` rows into `[k][MR]` costs about as much as one
/// panel's FMAs, which pays only when the block is reused over many panels
/// (attention's `S^T = K Q^T` has 3 or 4, its `P V` one).
const AVX2_DIRECT_MAX_N: usize = 4 * NR;

/// The AVX2 set's tile choice (its `gemm` table entry): 6 x 16 everywhere;
/// `A` read in place (strided or transposed) for products of a transposed
/// `A` or of at most [`AVX2_DIRECT_MAX_N`] columns without gathered rows,
/// packed first otherwise. Both read the same values in the same order: the
/// choice never changes a bit.
pub(crate) fn tiles_avx2<E: PanelElem>(_shape: Shape, n: usize, gather: bool, trans: bool) -> Tiles<E> {
    // Gathered rows (the sparse convolution) stay packed: the in-place
    // gathered tile is tested but its backbone timing was not settled.
    let t = if trans {
        tile_avx2_direct::<6, false, true, E>
    } else if n > AVX2_DIRECT_MAX_N || gather {
        return Tiles { mr: 6, np: 1, wide: tile_avx2::<6, E>, one: tile_avx2::<6, E>, direct: false };
    } else {
        tile_avx2_direct::<6, false, false, E>
    };
    Tiles { mr: 6, np: 1, wide: t, one: t, direct: true }
}

/// 16 panel elements at `p` as two 8-lane f32 vectors (f16 widened
/// exactly by F16C).
///
/// # Safety
/// AVX2 and F16C; `p` covers 16 elements.
#[inline(always)]
unsafe fn load16_avx2<E: PanelElem>(p: *const E) -> (__m256, __m256) {
    // SAFETY: the caller's contract; `E` is f16 exactly when HALF.
    unsafe {
        if E::HALF {
            (
                _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)),
                _mm256_cvtph_ps(_mm_loadu_si128(p.add(8) as *const __m128i)),
            )
        } else {
            (_mm256_loadu_ps(p as *const f32), _mm256_loadu_ps((p as *const f32).add(8)))
        }
    }
}

/// AVX2 tile: `MR` rows x one panel of 16 columns from a packed `[k][MR]`
/// A block (two ymm per row; f16 panels widened by F16C `vcvtph2ps`).
///
/// # Safety
/// AVX2, FMA and F16C must be available; pointer contract as [`tile_avx512`] with one panel.
#[target_feature(enable = "avx2,fma,f16c")]
pub(crate) unsafe fn tile_avx2<const MR: usize, E: PanelElem>(t: &Tile<E>) {
    let mut acc = [[_mm256_setzero_ps(); 2]; MR];
    let (mut ap, mut bp) = (t.ap, t.bp);
    for _ in 0..t.k {
        // SAFETY: one panel row (16 elements) and MR packed A values per k step.
        let (b0, b1) = unsafe { load16_avx2(bp) };
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: as above.
            let av = _mm256_set1_ps(unsafe { *ap.add(i) });
            row[0] = _mm256_fmadd_ps(av, b0, row[0]);
            row[1] = _mm256_fmadd_ps(av, b1, row[1]);
        }
        // SAFETY: advancing within (or one past) the packed blocks.
        unsafe {
            ap = ap.add(MR);
            bp = bp.add(t.brow);
        }
    }
    // SAFETY: the tile's C description covers rows < mr, columns < nc.
    unsafe { store_avx2(t, &acc) };
}

/// AVX2 tile reading `A` in place: rows `ap + i a_rs` stepping `a_cs`
/// (`TRANS`: `A` stored transposed, `a_rs = 1`), or gathered rows
/// (`GATHER`: row `i` at `ap + a_idx[i] a_rs`); rows past `mr` re-read the
/// last valid row (their results are not stored). The same FMA sequence
/// per element as [`tile_avx2`].
///
/// # Safety
/// AVX2, FMA and F16C must be available; pointer contract as
/// [`tile_avx512`] with one panel.
#[target_feature(enable = "avx2,fma,f16c")]
#[allow(clippy::needless_range_loop)] // const-bounded index loops keep `acc` in registers
pub(crate) unsafe fn tile_avx2_direct<const MR: usize, const GATHER: bool, const TRANS: bool, E: PanelElem>(
    t: &Tile<E>,
) {
    let last = t.mr.max(1) - 1;
    // SAFETY (all row pointers): rows < mr of A lie inside the caller's A.
    let rows: [*const f32; MR] = if TRANS && t.mr == MR {
        core::array::from_fn(|i| unsafe { t.ap.add(i) })
    } else if GATHER {
        core::array::from_fn(|i| unsafe { t.a_row(i) })
    } else {
        core::array::from_fn(|i| unsafe { t.ap.add(i.min(last) * t.a_rs) })
    };
    let mut acc = [[_mm256_setzero_ps(); 2]; MR];
    let mut bp = t.bp;
    let mut off = 0;
    for _ in 0..t.k {
        // SAFETY: one panel row (16 elements) per k step; A element
        // (i, p) at rows[i] + p a_cs inside A.
        unsafe {
            let (b0, b1) = load16_avx2(bp);
            for i in 0..MR {
                let av = _mm256_set1_ps(*rows[i].add(off));
                acc[i][0] = _mm256_fmadd_ps(av, b0, acc[i][0]);
                acc[i][1] = _mm256_fmadd_ps(av, b1, acc[i][1]);
            }
            bp = bp.add(t.brow);
        }
        off += t.a_cs;
    }
    // SAFETY: the tile's C description covers rows < mr, columns < nc.
    unsafe { store_avx2(t, &acc) };
}

/// Epilogue of an AVX2 tile, two 8-lane vectors per row: `v = acc (*
/// row_scale) (+ bias)`, then `C = v` or `C = C + v` (the operations of
/// the scalar epilogue, lane by lane); columns past `nc` masked.
///
/// # Safety
/// AVX2; `t` describes rows `< t.mr`, columns `< t.nc` of C (and bias, row scale).
#[inline(always)]
#[allow(clippy::needless_range_loop)] // const-bounded index loops: fully unrolled, `acc` stays in registers
unsafe fn store_avx2<const MR: usize, E>(t: &Tile<E>, acc: &[[__m256; 2]; MR]) {
    // Only this unrolled copy touches `acc` (a loop bounded by `mr` would
    // keep the accumulators in memory, stored at every reduction step).
    let mut tile = [[0.0f32; NR]; MR];
    for i in 0..MR {
        // SAFETY: tile[i] holds 16 floats; AVX2 (the caller's contract).
        unsafe {
            _mm256_storeu_ps(tile[i].as_mut_ptr(), acc[i][0]);
            _mm256_storeu_ps(tile[i].as_mut_ptr().add(8), acc[i][1]);
        }
    }
    // SAFETY: the caller's contract.
    unsafe { store_rows_avx2(t, &tile) };
}

/// The rows of [`store_avx2`] from a stack copy of the accumulators.
///
/// # Safety
/// As [`store_avx2`].
#[target_feature(enable = "avx2,fma")]
unsafe fn store_rows_avx2<const MR: usize, E>(t: &Tile<E>, tile: &[[f32; NR]; MR]) {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let full = t.nc >= NR;
    for (i, row) in tile.iter().enumerate().take(t.mr) {
        // SAFETY: row i < mr of C; the row scale (if any) covers rows < mr;
        // masked lanes (columns >= nc) are neither read nor written.
        unsafe {
            let crow = t.c_row(i);
            let scale = if t.row_scale.is_null() { None } else { Some(_mm256_set1_ps(*t.row_scale.add(i))) };
            for h in 0..2 {
                let col = 8 * h;
                if col >= t.nc {
                    break;
                }
                // Lane j is set when column col + j < nc.
                let m = _mm256_cmpgt_epi32(_mm256_set1_epi32((t.nc - col) as i32), lanes);
                let mut v = _mm256_loadu_ps(row.as_ptr().add(col));
                if let Some(sc) = scale {
                    v = _mm256_mul_ps(v, sc);
                }
                if !t.bias.is_null() {
                    let b =
                        if full { _mm256_loadu_ps(t.bias.add(col)) } else { _mm256_maskload_ps(t.bias.add(col), m) };
                    v = _mm256_add_ps(v, b);
                }
                let dst = crow.add(col);
                if full {
                    if t.accumulate {
                        v = _mm256_add_ps(_mm256_loadu_ps(dst), v);
                    }
                    _mm256_storeu_ps(dst, v);
                } else {
                    if t.accumulate {
                        v = _mm256_add_ps(_mm256_maskload_ps(dst, m), v);
                    }
                    _mm256_maskstore_ps(dst, m, v);
                }
            }
        }
    }
}

// Cephes single-precision exp: range reduction by ln 2 in two parts, degree-7
// polynomial; relative error below 2e-7 on [-87.3, 88.3] (tested in softmax.rs).
const EXP_LO: f32 = -87.336_54;
const EXP_HI: f32 = 88.376_26;
const LOG2E: f32 = core::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

// The AVX-512 exponential's input range: below `EXP512_LO` the result is
// 0 (as `scalef` gives from -104 on), above `EXP512_HI` infinity (as from
// 88.73 on). The clamp keeps the two-step reduction exact: without it an
// input of -2e31 (a finite score 1e31 below the row maximum) or -inf left a
// huge or NaN remainder, and the polynomial turned it into NaN where libm
// gives 0 (issue 16).
const EXP512_LO: f32 = -110.0;
const EXP512_HI: f32 = 89.0;

/// `exp(x)`: `x` clamped to [-110, 89] (NaN kept: the clamp's operands are
/// ordered so that `max`/`min` return the NaN), `n = round(x log2 e)`,
/// `r = x - n ln 2` in two FMA steps, degree-7 polynomial for `e^r`, then
/// `scalef` (`* 2^n`), which saturates to infinity / zero (subnormals on the
/// way) and propagates NaN. Inside the clamp range this is bit for bit the
/// unclamped computation.
#[inline]
#[target_feature(enable = "avx512f")]
fn exp512(x: __m512) -> __m512 {
    // MAXPS / MINPS return the second operand when either is NaN.
    let x = _mm512_min_ps(_mm512_set1_ps(EXP512_HI), _mm512_max_ps(_mm512_set1_ps(EXP512_LO), x));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
        x,
        _mm512_set1_ps(LOG2E),
    ));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
    let mut y = _mm512_set1_ps(P[0]);
    for &c in &P[1..] {
        y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
    }
    let r2 = _mm512_mul_ps(r, r);
    y = _mm512_add_ps(_mm512_fmadd_ps(y, r2, r), _mm512_set1_ps(1.0));
    _mm512_scalef_ps(y, n)
}

/// Replaces `row` by `exp(row - max(row))` and returns the sum (AVX-512).
///
/// # Safety
/// AVX-512F must be available.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp_shift_sum_avx512(row: &mut [f32]) -> f32 {
    let n = row.len();
    let ptr = row.as_mut_ptr();
    let full = n / 16 * 16;
    let tail: __mmask16 = ((1u32 << (n - full)) - 1) as u16;
    let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
    let mut i = 0;
    // SAFETY (all loads and stores below): offsets < full are whole vectors
    // inside `row`; the tail is masked to the `n - full` remaining elements.
    while i < full {
        // The new value first: MAXPS returns the second operand when one is
        // NaN, so a NaN element is passed over, as the portable `v > max`.
        vmax = _mm512_max_ps(unsafe { _mm512_loadu_ps(ptr.add(i)) }, vmax);
        i += 16;
    }
    let t = unsafe { _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), tail, ptr.add(full)) };
    vmax = _mm512_max_ps(t, vmax);
    let m = _mm512_set1_ps(_mm512_reduce_max_ps(vmax));
    let mut vsum = _mm512_setzero_ps();
    i = 0;
    while i < full {
        let e = exp512(_mm512_sub_ps(unsafe { _mm512_loadu_ps(ptr.add(i)) }, m));
        unsafe { _mm512_storeu_ps(ptr.add(i), e) };
        vsum = _mm512_add_ps(vsum, e);
        i += 16;
    }
    if tail != 0 {
        let e = exp512(_mm512_sub_ps(unsafe { _mm512_maskz_loadu_ps(tail, ptr.add(full)) }, m));
        unsafe { _mm512_mask_storeu_ps(ptr.add(full), tail, e) };
        vsum = _mm512_add_ps(vsum, _mm512_maskz_mov_ps(tail, e));
    }
    _mm512_reduce_add_ps(vsum)
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp256(x: __m256) -> __m256 {
    // MAXPS / MINPS return the second operand when either is NaN: `x` last,
    // so a NaN stays NaN (as libm's exp) instead of becoming EXP_LO.
    let x = _mm256_min_ps(_mm256_set1_ps(EXP_HI), _mm256_max_ps(_mm256_set1_ps(EXP_LO), x));
    let fx =
        _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(x, _mm256_set1_ps(LOG2E)));
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_HI), x);
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_LO), r);
    let mut y = _mm256_set1_ps(P[0]);
    for &c in &P[1..] {
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
    }
    let r2 = _mm256_mul_ps(r, r);
    y = _mm256_add_ps(_mm256_fmadd_ps(y, r2, r), _mm256_set1_ps(1.0));
    let n = _mm256_cvtps_epi32(fx);
    let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n, _mm256_set1_epi32(127))));
    _mm256_mul_ps(y, pow2)
}

/// Replaces `row` by `exp(row - max(row))` and returns the sum (AVX2).
///
/// # Safety
/// AVX2 and FMA must be available.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn exp_shift_sum_avx2(row: &mut [f32]) -> f32 {
    let n = row.len();
    let full = n / 8 * 8;
    let mut vmax = _mm256_set1_ps(f32::NEG_INFINITY);
    for c in row[..full].chunks_exact(8) {
        // SAFETY: c holds 8 floats.
        // The new value first: a NaN element is passed over (see exp_shift_sum_avx512).
        vmax = _mm256_max_ps(unsafe { _mm256_loadu_ps(c.as_ptr()) }, vmax);
    }
    let mut lanes = [0.0f32; 8];
    // SAFETY: lanes holds 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), vmax) };
    let mx = lanes.iter().chain(&row[full..]).fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let m = _mm256_set1_ps(mx);
    let mut vsum = _mm256_setzero_ps();
    for c in row[..full].chunks_exact_mut(8) {
        // SAFETY: c holds 8 floats.
        unsafe {
            let e = exp256(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), m));
            _mm256_storeu_ps(c.as_mut_ptr(), e);
            vsum = _mm256_add_ps(vsum, e);
        }
    }
    let mut tail = [f32::NEG_INFINITY; 8];
    let rest = n - full;
    tail[..rest].copy_from_slice(&row[full..]);
    // SAFETY: tail holds 8 floats; lanes past `rest` give exp(-inf - m) -> clamped tiny
    // values, which are masked out of the sum below.
    unsafe {
        let e = exp256(_mm256_sub_ps(_mm256_loadu_ps(tail.as_ptr()), m));
        _mm256_storeu_ps(tail.as_mut_ptr(), e);
        _mm256_storeu_ps(lanes.as_mut_ptr(), vsum);
    }
    row[full..].copy_from_slice(&tail[..rest]);
    let mut sum = 0.0f32;
    for v in lanes.iter().chain(&tail[..rest]) {
        sum += v;
    }
    sum
}

/// Column softmax numerators on AVX2 (see `softmax::exp_shift_sum_cols`):
/// per 16-column strip the column maxima, then `exp(x - max)` and the sums
/// over rows in order, two 8-lane vectors at a time.
///
/// # Safety
/// AVX2 and FMA must be available; `cols % 16 == 0`, `sums.len() == cols`,
/// `st.len()` a multiple of `cols`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn exp_cols_avx2(st: &mut [f32], cols: usize, sums: &mut [f32]) {
    let rows = st.len() / cols;
    let base = st.as_mut_ptr();
    for j0 in (0..cols).step_by(16) {
        // SAFETY (loads/stores below): row p, columns j0 .. j0 + 16 lie inside st.
        unsafe {
            let mut m = [_mm256_set1_ps(f32::NEG_INFINITY); 2];
            for p in 0..rows {
                for (v, mv) in m.iter_mut().enumerate() {
                    // New value first: a NaN is passed over, as the portable `v > max`.
                    *mv = _mm256_max_ps(_mm256_loadu_ps(base.add(p * cols + j0 + 8 * v)), *mv);
                }
            }
            let mut s = [_mm256_setzero_ps(); 2];
            for p in 0..rows {
                for v in 0..2 {
                    let ptr = base.add(p * cols + j0 + 8 * v);
                    let e = exp256(_mm256_sub_ps(_mm256_loadu_ps(ptr), m[v]));
                    _mm256_storeu_ps(ptr, e);
                    s[v] = _mm256_add_ps(s[v], e);
                }
            }
            for (v, sv) in s.iter().enumerate() {
                // SAFETY: sums holds cols floats.
                _mm256_storeu_ps(sums.as_mut_ptr().add(j0 + 8 * v), *sv);
            }
        }
    }
}

/// Column softmax numerators (see `softmax::exp_shift_sum_cols`): rows are
/// swept once per pass, `V` vectors (16 columns each) at a time, rows summed
/// in order.
///
/// # Safety
/// AVX-512F must be available; `cols % 16 == 0`, `sums.len() == cols`,
/// `st.len()` a multiple of `cols`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp_cols_avx512(st: &mut [f32], cols: usize, sums: &mut [f32]) {
    let mut j0 = 0;
    while j0 < cols {
        // SAFETY: the caller's contract; each call covers columns j0.. of every row.
        unsafe {
            match (cols - j0) / 16 {
                1 => exp_cols_v::<1>(st, cols, j0, sums),
                2 => exp_cols_v::<2>(st, cols, j0, sums),
                3 => exp_cols_v::<3>(st, cols, j0, sums),
                _ => exp_cols_v::<4>(st, cols, j0, sums),
            }
        }
        j0 += 64.min(cols - j0);
    }
}

#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn exp_cols_v<const V: usize>(st: &mut [f32], cols: usize, j0: usize, sums: &mut [f32]) {
    let rows = st.len() / cols;
    let base = st.as_mut_ptr();
    let mut m = [_mm512_set1_ps(f32::NEG_INFINITY); V];
    // SAFETY (loads/stores below): row p, columns j0 .. j0 + 16 V lie inside st.
    for p in 0..rows {
        for (v, mv) in m.iter_mut().enumerate() {
            // New value first: a NaN is passed over, as the portable `v > max`.
            *mv = _mm512_max_ps(unsafe { _mm512_loadu_ps(base.add(p * cols + j0 + 16 * v)) }, *mv);
        }
    }
    let mut s = [_mm512_setzero_ps(); V];
    for p in 0..rows {
        for v in 0..V {
            unsafe {
                let ptr = base.add(p * cols + j0 + 16 * v);
                let e = exp512(_mm512_sub_ps(_mm512_loadu_ps(ptr), m[v]));
                _mm512_storeu_ps(ptr, e);
                s[v] = _mm512_add_ps(s[v], e);
            }
        }
    }
    for (v, sv) in s.iter().enumerate() {
        // SAFETY: sums holds cols floats.
        unsafe { _mm512_storeu_ps(sums.as_mut_ptr().add(j0 + 16 * v), *sv) };
    }
}

// GELU(x) = x Phi(x) with Phi from erfc: for z = |x| / sqrt 2,
// erfc(z) = t exp(-z^2 + P(t)), t = 1 / (1 + z / 2), P a degree-9 Chebyshev
// fit (fractional error < 1.2e-7 for every z >= 0; Numerical Recipes'
// `erfcc`), Phi = 1 - erfc / 2 for x >= 0 and erfc / 2 below.
const ERFC_P: [f32; 10] = [
    0.170_872_77,
    -0.822_152_23,
    1.488_515_9,
    -1.135_204,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_7,
    -1.265_512_2,
];

#[inline]
#[target_feature(enable = "avx512f")]
fn gelu512(x: __m512) -> __m512 {
    let z = _mm512_mul_ps(_mm512_abs_ps(x), _mm512_set1_ps(core::f32::consts::FRAC_1_SQRT_2));
    let t = _mm512_div_ps(_mm512_set1_ps(1.0), _mm512_fmadd_ps(z, _mm512_set1_ps(0.5), _mm512_set1_ps(1.0)));
    let mut p = _mm512_set1_ps(ERFC_P[0]);
    for &c in &ERFC_P[1..] {
        p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(c));
    }
    let half_erfc = _mm512_mul_ps(_mm512_mul_ps(t, _mm512_set1_ps(0.5)), exp512(_mm512_fnmadd_ps(z, z, p)));
    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_setzero_ps());
    let phi = _mm512_mask_blend_ps(neg, _mm512_sub_ps(_mm512_set1_ps(1.0), half_erfc), half_erfc);
    _mm512_mul_ps(x, phi)
}

/// Exact-erf GELU in place (AVX-512).
///
/// # Safety
/// AVX-512F must be available.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_avx512(x: &mut [f32]) {
    let n = x.len();
    let full = n / 16 * 16;
    let p = x.as_mut_ptr();
    let mut i = 0;
    // SAFETY: whole vectors below `full`, then a masked tail, all inside x.
    unsafe {
        while i < full {
            _mm512_storeu_ps(p.add(i), gelu512(_mm512_loadu_ps(p.add(i))));
            i += 16;
        }
        let tail: __mmask16 = ((1u32 << (n - full)) - 1) as u16;
        if tail != 0 {
            let v = gelu512(_mm512_maskz_loadu_ps(tail, p.add(full)));
            _mm512_mask_storeu_ps(p.add(full), tail, v);
        }
    }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn gelu256(x: __m256) -> __m256 {
    let abs = _mm256_andnot_ps(_mm256_set1_ps(-0.0), x);
    let z = _mm256_mul_ps(abs, _mm256_set1_ps(core::f32::consts::FRAC_1_SQRT_2));
    let t = _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_fmadd_ps(z, _mm256_set1_ps(0.5), _mm256_set1_ps(1.0)));
    let mut p = _mm256_set1_ps(ERFC_P[0]);
    for &c in &ERFC_P[1..] {
        p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(c));
    }
    let half_erfc = _mm256_mul_ps(_mm256_mul_ps(t, _mm256_set1_ps(0.5)), exp256(_mm256_fnmadd_ps(z, z, p)));
    let neg = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_setzero_ps());
    let phi = _mm256_blendv_ps(_mm256_sub_ps(_mm256_set1_ps(1.0), half_erfc), half_erfc, neg);
    _mm256_mul_ps(x, phi)
}

/// Exact-erf GELU in place (AVX2 + FMA).
///
/// # Safety
/// AVX2 and FMA must be available.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn gelu_avx2(x: &mut [f32]) {
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        // SAFETY: c holds 8 floats.
        unsafe { _mm256_storeu_ps(c.as_mut_ptr(), gelu256(_mm256_loadu_ps(c.as_ptr()))) };
    }
    let rest = chunks.into_remainder();
    let mut tmp = [0.0f32; 8];
    tmp[..rest.len()].copy_from_slice(rest);
    // SAFETY: tmp holds 8 floats.
    unsafe { _mm256_storeu_ps(tmp.as_mut_ptr(), gelu256(_mm256_loadu_ps(tmp.as_ptr()))) };
    let k = rest.len();
    rest.copy_from_slice(&tmp[..k]);
}
