//! Portable kernels: the reference every SIMD kernel is tested against, and
//! the path on targets without one (e.g. Cortex-M).

use super::tile::{Shape, Tile, Tiles};
use super::{PanelElem, NR};

/// The portable tile choice (the generic `gemm` table entry): 4 x 16.
pub(crate) fn tiles<E: PanelElem>(_shape: Shape, _n: usize, _gather: bool, _trans: bool) -> Tiles<E> {
    Tiles { mr: 4, np: 1, wide: tile::<4, E>, one: tile::<4, E>, direct: false }
}

/// Generic GEMM tile: `MR` rows x one panel of [`NR`] columns.
///
/// # Safety
/// The pointers in `t` must cover a `[k][MR]` packed A block, one `k x NR`
/// weight panel of f32 or f16 elements (steps `t.brow` apart), `t.mr` rows by `t.nc` columns of C (row stride `t.ldc`) and,
/// when non-null, `t.nc` bias values.
pub(crate) unsafe fn tile<const MR: usize, E: PanelElem>(t: &Tile<E>) {
    let mut acc = [[0.0f32; NR]; MR];
    // SAFETY: the caller guarantees the packed A block holds `k MR` floats.
    let a = unsafe { core::slice::from_raw_parts(t.ap, t.k * MR) };
    for (p, ap) in a.chunks_exact(MR).enumerate() {
        // SAFETY: reduction step p of the panel holds NR floats at `p brow`.
        let bp = unsafe { core::slice::from_raw_parts(t.bp.add(p * t.brow), NR) };
        for (row, &av) in acc.iter_mut().zip(ap) {
            for (s, &bv) in row.iter_mut().zip(bp) {
                *s += av * bv.to_f32();
            }
        }
    }
    for (i, row) in acc.iter().enumerate().take(t.mr) {
        // SAFETY: the row scale (if any) covers rows < mr.
        let scale = if t.row_scale.is_null() { 1.0 } else { unsafe { *t.row_scale.add(i) } };
        for (jj, &s) in row.iter().enumerate().take(t.nc) {
            let mut v = if t.row_scale.is_null() { s } else { s * scale };
            if !t.bias.is_null() {
                // SAFETY: the bias covers `nc` columns.
                v += unsafe { *t.bias.add(jj) };
            }
            // SAFETY: row `i < mr`, column `jj < nc` lies inside C.
            unsafe {
                let dst = t.c_row(i).add(jj);
                *dst = if t.accumulate { *dst + v } else { v };
            }
        }
    }
}
