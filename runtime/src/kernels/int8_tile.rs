//! The int8 GEMM tile ABI: what the driver ([`super::int8`]) hands a tile
//! kernel ([`TileI8`]), a tile family ([`TilesI8`], one table entry's
//! answer) and the portable tile. A leaf module: the driver and the
//! architecture files (`int8_x86.rs`, `int8_amx.rs`, `int8_neon.rs`) depend
//! on it, not on each other.

use super::int8_quant::{KG_I8, NR_I8};

/// Raw arguments of one tile call: rows `[0, mr)` of the quantized row block
/// times `NP` panels starting at `w`, writing `nc` columns of `C`.
pub(crate) struct TileI8 {
    /// Reduction groups of 4 (`ceil(k / 4)`).
    pub k4: usize,
    /// Quantized row block: row `i < MR` (the tile's own row count) at
    /// `a + i lda`, zero padded to a multiple of 16 steps; the AVX2 tile
    /// finds `|q|` at `a + i lda + lda / 2`.
    pub a: *const i8,
    /// Distance between rows of the block (a multiple of 16).
    pub lda: usize,
    /// First weight panel.
    pub w: *const i8,
    /// Distance between panels (`panel_bytes(k)`).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub wps: usize,
    /// C at the tile's top-left element.
    pub c: *mut f32,
    pub ldc: usize,
    /// Valid rows (`<= MR`).
    pub mr: usize,
    /// Valid columns (`<= NP 16`).
    pub nc: usize,
    /// Row scales of the tile's rows (`mr` floats).
    pub sa: *const f32,
    /// Weight scales at the tile's first column (`nc` floats).
    pub sw: *const f32,
    /// Bias at the tile's first column (`nc` floats), or null.
    pub bias: *const f32,
    pub accumulate: bool,
}

/// A tile kernel. Safety: every pointer in `TileI8` covers what it describes.
pub(crate) type TileFnI8 = unsafe fn(&TileI8);

impl TileI8 {
    /// The scalar epilogue of one element (the reference operation order).
    ///
    /// # Safety
    /// `i < mr`, `jj < nc`; the tile's C, scale and bias pointers are valid.
    #[inline(always)]
    pub(crate) unsafe fn store1(&self, i: usize, jj: usize, acc: i32) {
        // SAFETY: the caller's contract.
        unsafe {
            let mut v = (acc as f32 * *self.sa.add(i)) * *self.sw.add(jj);
            if !self.bias.is_null() {
                v += *self.bias.add(jj);
            }
            let dst = self.c.add(i * self.ldc + jj);
            *dst = if self.accumulate { *dst + v } else { v };
        }
    }
}

/// A tile family: row tile, panels per wide call, wide tile, one-panel tile,
/// and how the driver fills the row block for it.
#[derive(Clone, Copy)]
pub(crate) struct TilesI8 {
    /// Rows per tile call.
    pub mr: usize,
    /// The block rows also hold `|q|` after `q` (AVX2).
    pub abs: bool,
    /// Panels (of 16 columns) per call of `wide`.
    pub np: usize,
    /// The `mr x 16 np` tile.
    pub wide: TileFnI8,
    /// The `mr x 16` tile (the last panels).
    pub one: TileFnI8,
    /// The block rows hold `q + 128` (VNNI's unsigned operand; pad 128).
    pub offset: bool,
    /// The tiles are AMX tiles: the driver configures the tile state for the call.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub amx: bool,
}

/// A table entry: the tile family for a reduction of `k` steps.
pub(crate) type TilesI8Chooser = fn(k: usize) -> TilesI8;

/// The portable tile family: [`GENERIC_MR`] x 16.
pub(crate) fn tiles_generic(_k: usize) -> TilesI8 {
    TilesI8 { mr: GENERIC_MR, abs: false, np: 1, wide: tile_generic, one: tile_generic, offset: false, amx: false }
}

/// Rows of the portable tile.
const GENERIC_MR: usize = 4;

/// Portable tile: [`GENERIC_MR`] rows x one panel.
///
/// # Safety
/// The pointers in `t` must cover `t.mr` block rows of `4 k4` bytes (`t.lda`
/// apart), one panel of `k4` 64-byte blocks, `t.mr` rows by `t.nc` columns
/// of C and `t.nc` scales (and bias values when non-null).
unsafe fn tile_generic(t: &TileI8) {
    const MR: usize = GENERIC_MR;
    let mut acc = [[0i32; NR_I8]; MR];
    // SAFETY: the caller's contract (panel extent).
    let w = unsafe { core::slice::from_raw_parts(t.w, t.k4 * KG_I8 * NR_I8) };
    for (i, row) in acc.iter_mut().enumerate().take(t.mr) {
        // SAFETY: the caller's contract (block row i < mr).
        let a = unsafe { core::slice::from_raw_parts(t.a.add(i * t.lda), t.k4 * KG_I8) };
        for (ar, wb) in a.chunks_exact(KG_I8).zip(w.chunks_exact(KG_I8 * NR_I8)) {
            for (s, wc) in row.iter_mut().zip(wb.chunks_exact(KG_I8)) {
                let mut d = 0i32;
                for (&x, &y) in ar.iter().zip(wc) {
                    d += x as i32 * y as i32;
                }
                *s += d;
            }
        }
    }
    for (i, row) in acc.iter().enumerate().take(t.mr) {
        for (jj, &s) in row.iter().enumerate().take(t.nc) {
            // SAFETY: i < mr, jj < nc.
            unsafe { t.store1(i, jj, s) };
        }
    }
}
