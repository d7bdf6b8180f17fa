//! x86_64 AMX-INT8 tile (`tdpbssd`): a 32-row x 32-column (or 32 x 16) block
//! of C from eight tile registers: `tmm0..3` C (2 row tiles x 2 panels),
//! `tmm4, tmm5` the quantized rows (16 rows x 64 steps each), `tmm6, tmm7` the
//! weight panels (16 groups of 4 steps x 16 columns each, the packed layout
//! of `int8.rs` as it is). Signed x signed, so no offset and no column sums;
//! the i32 sums are exact, and the epilogue is the VNNI tile's
//! ([`super::int8_x86::epilogue_512`]), so the bits equal every other path.
//!
//! Used only for reductions that are a multiple of 64 (whole tiles) and at
//! least 128 long (the driver sends other shapes to the VNNI tile). The tile configuration is
//! loaded once per GEMM call ([`TileScope`]) and released at its end. Linux
//! makes a process ask for the AMX state first (`cpu.rs`, once, in the probe).

use super::int8_quant::NR_I8;
use super::int8_tile::{TileI8, TilesI8};
use super::int8_x86::epilogue_512;
use core::arch::asm;
use core::arch::x86_64::*;

/// Rows of one AMX tile (and of the quantized row block per row tile).
pub(crate) const TILE_ROWS: usize = 16;
/// Reduction steps per tile (64 bytes per tile row).
pub(crate) const TILE_K: usize = 64;
/// Rows per AMX GEMM tile call (two row tiles).
pub(crate) const MR_AMX: usize = 2 * TILE_ROWS;

/// The AMX set's int8 tile family (its `int8.gemm` entry): 32 x 32 AMX
/// tiles for reductions that are a multiple of 64 and at least 128; the
/// VNNI tiles for the others (whole tiles only, and below 128 steps the
/// VNNI tile is faster: kernels bench, the tile store and the f32 epilogue
/// outweigh one tile product).
pub(crate) fn tiles_amx(k: usize) -> TilesI8 {
    if !k.is_multiple_of(64) || k < 128 {
        return super::int8_x86::tiles_vnni(k);
    }
    TilesI8 { mr: MR_AMX, abs: false, np: 2, wide: tile_amx::<2>, one: tile_amx::<1>, offset: false, amx: true }
}

/// The 64-byte tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
#[repr(C, align(64))]
struct Config([u8; 64]);

const CONFIG: Config = {
    let mut c = [0u8; 64];
    c[0] = 1;
    let mut t = 0;
    while t < 8 {
        c[16 + 2 * t] = 64; // bytes per row (u16, little endian)
        c[48 + t] = TILE_ROWS as u8;
        t += 1;
    }
    Config(c)
};

/// Loads the tile configuration on this thread; dropping it releases the
/// tiles (the thread's AMX state is then clean again).
pub(crate) struct TileScope(());

impl TileScope {
    /// # Safety
    /// AMX-TILE must be available and, on Linux, permitted for this process
    /// (the probe in `cpu.rs` got the permission).
    pub(crate) unsafe fn new() -> TileScope {
        // SAFETY: the caller's contract; CONFIG is a valid palette-1
        // configuration, 64-byte aligned.
        unsafe { asm!("ldtilecfg [{}]", in(reg) CONFIG.0.as_ptr(), options(nostack, readonly)) };
        TileScope(())
    }
}

impl Drop for TileScope {
    fn drop(&mut self) {
        // SAFETY: a TileScope exists only after `new` succeeded on a machine
        // with AMX-TILE; `tilerelease` has no operands.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }
}

/// AMX tile: `MR_AMX` rows x `NP` (1 or 2) panels.
///
/// # Safety
/// AMX-TILE, AMX-INT8 and AVX-512F/BW must be available, a [`TileScope`]
/// live on this thread; `t.k4` is a multiple of 16; `t` describes `MR_AMX`
/// block rows of `4 t.k4` signed bytes (`t.lda` apart; rows past `t.mr`
/// readable), `NP` panels `t.wps` bytes apart, `t.mr` rows by `t.nc` columns
/// of C and `t.nc` scales (and bias values when non-null).
// (No `amx-*` target features: they are not stable; the assembler takes
// the AMX mnemonics in `asm!` without them.)
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn tile_amx<const NP: usize>(t: &TileI8) {
    let mut buf = [[0i32; 2 * NR_I8]; MR_AMX];
    let a1 = t.lda * TILE_ROWS;
    // SAFETY (whole block): the caller's contract bounds every load: per
    // reduction tile 16 rows x 64 bytes of each row tile (at `a`, `a + 16
    // lda`, stride `lda`) and 16 x 64 contiguous bytes of each panel; the
    // stores go to `buf` (32 rows of 128 bytes).
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for kb in 0..t.k4 / (TILE_K / 4) {
            let a = t.a.add(kb * TILE_K);
            let w = t.w.add(kb * TILE_K * TILE_ROWS);
            asm!(
                "tileloadd tmm4, [{a} + {lda}*1]",
                "tileloadd tmm5, [{a1} + {lda}*1]",
                "tileloadd tmm6, [{w} + {s64}*1]",
                "tdpbssd tmm0, tmm4, tmm6",
                "tdpbssd tmm2, tmm5, tmm6",
                a = in(reg) a,
                a1 = in(reg) a.add(a1),
                lda = in(reg) t.lda,
                w = in(reg) w,
                s64 = in(reg) 64usize,
                options(nostack, readonly),
            );
            if NP == 2 {
                asm!(
                    "tileloadd tmm7, [{w} + {s64}*1]",
                    "tdpbssd tmm1, tmm4, tmm7",
                    "tdpbssd tmm3, tmm5, tmm7",
                    w = in(reg) w.add(t.wps),
                    s64 = in(reg) 64usize,
                    options(nostack, readonly),
                );
            }
        }
        let c = buf.as_mut_ptr().cast::<i32>();
        let ld = 2 * NR_I8 * 4;
        asm!(
            "tilestored [{c0} + {ld}*1], tmm0",
            "tilestored [{c2} + {ld}*1], tmm2",
            c0 = in(reg) c,
            c2 = in(reg) c.add(TILE_ROWS * 2 * NR_I8),
            ld = in(reg) ld,
            options(nostack),
        );
        if NP == 2 {
            asm!(
                "tilestored [{c1} + {ld}*1], tmm1",
                "tilestored [{c3} + {ld}*1], tmm3",
                c1 = in(reg) c.add(NR_I8),
                c3 = in(reg) c.add(TILE_ROWS * 2 * NR_I8 + NR_I8),
                ld = in(reg) ld,
                options(nostack),
            );
        }
        let acc: [[__m512i; NP]; MR_AMX] =
            core::array::from_fn(|i| core::array::from_fn(|q| _mm512_loadu_si512(buf[i][q * NR_I8..].as_ptr().cast())));
        epilogue_512::<MR_AMX, NP>(t, &acc);
    }
}

/// `acc[i][j] = sum_key codes[i][key] vq[key][j]` for 16 queries and 16
/// channels: one `tdpbssd` per 64 keys (the weights are 0..=127, so signed).
///
/// # Safety
/// AMX-INT8 usable and a [`TileScope`] live; `codes` 16 x `lp` bytes, `vp`
/// `lp / 4` rows of 64 bytes (one 16-channel block), `acc` 16 x 16 words;
/// `lp` a multiple of 64.
pub(crate) unsafe fn values_tiles(codes: &[i8], vp: &[i8], lp: usize, acc: &mut [i32]) {
    debug_assert!(codes.len() >= 16 * lp && vp.len() >= 16 * lp && acc.len() >= 256 && lp.is_multiple_of(64));
    // SAFETY (whole block): per 64 keys, 16 rows of 64 bytes of `codes`
    // (`lp` apart) and 16 x 64 contiguous bytes of `vp`; 16 x 64 bytes out.
    unsafe {
        asm!("tilezero tmm1", options(nostack, nomem));
        for kc in 0..lp / 64 {
            asm!(
                "tileloadd tmm5, [{a} + {lda}*1]",
                "tileloadd tmm7, [{v} + {s64}*1]",
                "tdpbssd tmm1, tmm5, tmm7",
                a = in(reg) codes.as_ptr().add(kc * 64),
                lda = in(reg) lp,
                v = in(reg) vp.as_ptr().add(kc * 1024),
                s64 = in(reg) 64usize,
                options(nostack, readonly),
            );
        }
        asm!("tilestored [{c} + {s64}*1], tmm1", c = in(reg) acc.as_mut_ptr(), s64 = in(reg) 64usize, options(nostack));
    }
}
