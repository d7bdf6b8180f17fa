//! aarch64 int8 kernels: activation quantization, the NEON tile (`smull` /
//! `smlal` / `sadalp`) and the dot-product tile (`sdot`). Bit-exact with the
//! generic path (`int8_tests.rs`, run under qemu-aarch64 whose default CPU
//! has dotprod).
//!
//! The `vdot*` intrinsics are unstable up to (at least) Rust 1.95
//! (`stdarch_neon_dotprod`), so the dot-product tile issues `sdot` through
//! `asm!` inside a `#[target_feature(enable = "dotprod")]` function,
//! installed only in the NEON dotprod table (which the CPU probe, `cpu.rs`,
//! hands out only where the CPU has dotprod).

use super::int8_quant::{row_q, RowQ};
use super::int8_tile::{TileI8, TilesI8};
use core::arch::aarch64::*;
use core::arch::asm;

/// The NEON set's int8 tile family (its `int8.gemm` entry): 2 x 16.
pub(crate) fn tiles_neon(_k: usize) -> TilesI8 {
    TilesI8 { mr: 2, abs: false, np: 1, wide: tile_neon, one: tile_neon, offset: false, amx: false }
}

/// The dot-product set's int8 tile family: 4 x 16 (`sdot`).
pub(crate) fn tiles_dot(_k: usize) -> TilesI8 {
    TilesI8 { mr: 4, abs: false, np: 1, wide: tile_dot, one: tile_dot, offset: false, amx: false }
}

/// Quantizes one row (see `int8::quantize_row`; no VNNI offset here): the
/// integer maximum of `bits(|x|)`, the shared row rule, then
/// [`quantize_neon`].
///
/// # Safety
/// NEON must be available.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn quantize_row_neon(row: &[f32], out: &mut [i8]) -> f32 {
    match row_q(max_abs_bits_neon(row)) {
        RowQ::Zero => {
            out.fill(0);
            0.0
        }
        RowQ::NonFinite => {
            out.fill(0);
            f32::NAN
        }
        RowQ::Scaled { scale, inv } => {
            // SAFETY: NEON (this function's contract).
            unsafe { quantize_neon(row, inv, out) };
            scale
        }
    }
}

/// Largest `bits(|x|)` of `row` (see `int8::max_abs_bits`).
#[inline]
#[target_feature(enable = "neon")]
fn max_abs_bits_neon(row: &[f32]) -> u32 {
    let mask = vdupq_n_u32(0x7fff_ffff);
    let mut m = vdupq_n_u32(0);
    let mut chunks = row.chunks_exact(4);
    for c in &mut chunks {
        // SAFETY: c holds 4 floats.
        let v = unsafe { vld1q_u32(c.as_ptr().cast()) };
        m = vmaxq_u32(m, vandq_u32(v, mask));
    }
    chunks.remainder().iter().map(|v| v.to_bits() & 0x7fff_ffff).fold(vmaxvq_u32(m), u32::max)
}

/// `out[i] = rne(clamp(row[i] inv, -127, 127))` (`row` finite, `inv`
/// finite; `out.len() == row.len()`); 16 values per step, scalar tail.
///
/// # Safety
/// NEON must be available.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn quantize_neon(row: &[f32], inv: f32, out: &mut [i8]) {
    let n = row.len().min(out.len());
    let (vi, lo, hi) = (vdupq_n_f32(inv), vdupq_n_f32(-127.0), vdupq_n_f32(127.0));
    let full = n / 16 * 16;
    let (src, dst) = (row.as_ptr(), out.as_mut_ptr());
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 <= n: 16 floats of `row`, 16 bytes of `out`.
        unsafe {
            let mut q = [vdupq_n_s32(0); 4];
            for (j, qj) in q.iter_mut().enumerate() {
                let v = vmulq_f32(vld1q_f32(src.add(i + 4 * j)), vi);
                // Clamp, then fcvtns: round to nearest, ties to even.
                *qj = vcvtnq_s32_f32(vminq_f32(vmaxq_f32(v, lo), hi));
            }
            // |q| <= 127: the narrowing moves are exact.
            let h0 = vcombine_s16(vmovn_s32(q[0]), vmovn_s32(q[1]));
            let h1 = vcombine_s16(vmovn_s32(q[2]), vmovn_s32(q[3]));
            vst1q_s8(dst.add(i), vcombine_s8(vmovn_s16(h0), vmovn_s16(h1)));
        }
        i += 16;
    }
    for (q, &x) in out[full..n].iter_mut().zip(&row[full..n]) {
        *q = super::int8_quant::q1(x, inv);
    }
}

const NEON_MR: usize = 2;

/// NEON tile: 2 rows x one panel of 16 columns.
///
/// A q register of weights holds 4 columns x 4 steps; `smull` of its low
/// (high) half with the row's 4 bytes repeated gives the 8 products of
/// columns 0-1 (2-3), `smlal` adds those of the next step (each i16 lane then
/// holds two products, at most `2 127^2 = 32258 < 32767`: no overflow, since
/// -128 never occurs), `sadalp` adds adjacent lanes into i32. Each
/// accumulator holds 2 columns x 2 partial sums; `addp` joins them at the end.
///
/// # Safety
/// NEON must be available; `t` describes 2 block rows of `4 k4` bytes
/// rounded up to 16 (`t.lda` apart), one panel (`k4` 64-byte blocks), `t.mr <= 2` rows by `t.nc <= 16` columns
/// of C and `t.nc` scales (and bias values when non-null).
#[target_feature(enable = "neon")]
pub(crate) unsafe fn tile_neon(t: &TileI8) {
    const MR: usize = NEON_MR;
    let mut acc = [[vdupq_n_s32(0); 8]; MR];
    let (mut ap, mut wp) = (t.a, t.w);
    // SAFETY (loop and tail): per pair of steps 128 weight bytes and 8 bytes
    // of each row; the odd last step reads one weight block and 4 bytes of
    // each row.
    unsafe {
        for _ in 0..t.k4 / 2 {
            let w0 = [vld1q_s8(wp), vld1q_s8(wp.add(16)), vld1q_s8(wp.add(32)), vld1q_s8(wp.add(48))];
            let w1 = [vld1q_s8(wp.add(64)), vld1q_s8(wp.add(80)), vld1q_s8(wp.add(96)), vld1q_s8(wp.add(112))];
            for (i, row) in acc.iter_mut().enumerate() {
                let r = ap.add(i * t.lda);
                let a0 = vreinterpret_s8_s32(vdup_n_s32(r.cast::<i32>().read_unaligned()));
                let a1 = vreinterpret_s8_s32(vdup_n_s32(r.add(4).cast::<i32>().read_unaligned()));
                for g in 0..4 {
                    let lo = vmlal_s8(vmull_s8(vget_low_s8(w0[g]), a0), vget_low_s8(w1[g]), a1);
                    let hi = vmlal_s8(vmull_s8(vget_high_s8(w0[g]), a0), vget_high_s8(w1[g]), a1);
                    row[2 * g] = vpadalq_s16(row[2 * g], lo);
                    row[2 * g + 1] = vpadalq_s16(row[2 * g + 1], hi);
                }
            }
            ap = ap.add(8);
            wp = wp.add(128);
        }
        if t.k4 % 2 == 1 {
            let w0 = [vld1q_s8(wp), vld1q_s8(wp.add(16)), vld1q_s8(wp.add(32)), vld1q_s8(wp.add(48))];
            for (i, row) in acc.iter_mut().enumerate() {
                let a0 = vreinterpret_s8_s32(vdup_n_s32(ap.add(i * t.lda).cast::<i32>().read_unaligned()));
                for g in 0..4 {
                    row[2 * g] = vpadalq_s16(row[2 * g], vmull_s8(vget_low_s8(w0[g]), a0));
                    row[2 * g + 1] = vpadalq_s16(row[2 * g + 1], vmull_s8(vget_high_s8(w0[g]), a0));
                }
            }
        }
    }
    let mut sums = [[vdupq_n_s32(0); 4]; MR];
    for (s, a) in sums.iter_mut().zip(&acc) {
        for (g, v) in s.iter_mut().enumerate() {
            *v = vpaddq_s32(a[2 * g], a[2 * g + 1]);
        }
    }
    // SAFETY: the caller's contract.
    unsafe { epilogue_neon::<MR>(t, &sums) };
}

/// `acc += dot4(w lane j, a.4b[LANE])` for the four i32 lanes `j`: one `sdot`
/// (by element).
macro_rules! sdot {
    ($acc:expr, $w:expr, $a:expr, $lane:literal) => {
        // SAFETY: `sdot` only reads and writes the named vector registers;
        // the enclosing function enables `dotprod` and runs only where the
        // CPU has it.
        unsafe {
            asm!(
                concat!("sdot {acc:v}.4s, {w:v}.16b, {a:v}.4b[", $lane, "]"),
                acc = inout(vreg) $acc,
                w = in(vreg) $w,
                a = in(vreg) $a,
                options(pure, nomem, nostack, preserves_flags)
            )
        }
    };
}

const DOT_MR: usize = 4;

/// One reduction step (weight block `$lane` after `wp`) against lane
/// `$lane` of each row's 16-byte group.
macro_rules! dot_step {
    ($acc:ident, $a:ident, $wp:ident, $lane:literal) => {{
        // SAFETY: the 64-byte weight block `$lane` after `$wp` exists (the
        // caller checks the step count).
        let w = unsafe {
            let p = $wp.add(64 * $lane);
            [vld1q_s8(p), vld1q_s8(p.add(16)), vld1q_s8(p.add(32)), vld1q_s8(p.add(48))]
        };
        for (row, &a) in $acc.iter_mut().zip($a.iter()) {
            for (s, &wg) in row.iter_mut().zip(w.iter()) {
                sdot!(*s, wg, a, $lane);
            }
        }
    }};
}

/// Dot-product tile: 4 rows x one panel of 16 columns. `sdot` adds four `i8 x i8` products into each
/// i32 lane (exact), so no intermediate width limits apply.
///
/// # Safety
/// NEON and the dot-product extension must be available; `t` describes 4
/// block rows of `4 k4` bytes rounded up to 16 (`t.lda` apart), one panel (`k4` 64-byte blocks),
/// `t.mr <= 4` rows by `t.nc <= 16` columns of C and `t.nc` scales (and
/// bias values when non-null).
#[target_feature(enable = "neon,dotprod")]
pub(crate) unsafe fn tile_dot(t: &TileI8) {
    const MR: usize = DOT_MR;
    let mut acc = [[vdupq_n_s32(0); 4]; MR];
    let (mut ap, mut wp) = (t.a, t.w);
    let (full, rest) = (t.k4 / 4, t.k4 % 4);
    let lda = t.lda;
    for _ in 0..full {
        // SAFETY: 16 bytes of each row per group of four steps.
        let a = unsafe { [vld1q_s8(ap), vld1q_s8(ap.add(lda)), vld1q_s8(ap.add(2 * lda)), vld1q_s8(ap.add(3 * lda))] };
        dot_step!(acc, a, wp, 0);
        dot_step!(acc, a, wp, 1);
        dot_step!(acc, a, wp, 2);
        dot_step!(acc, a, wp, 3);
        // SAFETY: advancing within (or one past) the block and the panel.
        unsafe {
            ap = ap.add(16);
            wp = wp.add(256);
        }
    }
    if rest > 0 {
        // SAFETY: the last 16 bytes of each row (zero padded to 16 steps);
        // only the first `rest` weight blocks exist and are read.
        let a = unsafe { [vld1q_s8(ap), vld1q_s8(ap.add(lda)), vld1q_s8(ap.add(2 * lda)), vld1q_s8(ap.add(3 * lda))] };
        dot_step!(acc, a, wp, 0);
        if rest > 1 {
            dot_step!(acc, a, wp, 1);
        }
        if rest > 2 {
            dot_step!(acc, a, wp, 2);
        }
    }
    // SAFETY: the caller's contract.
    unsafe { epilogue_neon::<MR>(t, &acc) };
}

/// Stores `acc[i][g]` (columns `4 g .. 4 g + 4`) of rows `< t.mr`: whole
/// vectors where 4 columns are valid, the scalar reference for the rest.
///
/// # Safety
/// NEON; `t` describes rows `< t.mr`, columns `< t.nc` of C, scales and bias.
#[inline(always)]
unsafe fn epilogue_neon<const MR: usize>(t: &TileI8, acc: &[[int32x4_t; 4]; MR]) {
    // SAFETY (whole function): the caller's contract; vector accesses cover
    // columns `4 g .. 4 g + 4 <= nc` only.
    unsafe {
        for (i, row) in acc.iter().enumerate().take(t.mr) {
            let sa = vdupq_n_f32(*t.sa.add(i));
            let crow = t.c.add(i * t.ldc);
            for (g, &v) in row.iter().enumerate() {
                let col = 4 * g;
                if col + 4 <= t.nc {
                    let mut f = vmulq_f32(vmulq_f32(vcvtq_f32_s32(v), sa), vld1q_f32(t.sw.add(col)));
                    if !t.bias.is_null() {
                        f = vaddq_f32(f, vld1q_f32(t.bias.add(col)));
                    }
                    let dst = crow.add(col);
                    if t.accumulate {
                        f = vaddq_f32(vld1q_f32(dst), f);
                    }
                    vst1q_f32(dst, f);
                } else if col < t.nc {
                    let mut lanes = [0i32; 4];
                    vst1q_s32(lanes.as_mut_ptr(), v);
                    for (jj, &s) in lanes.iter().enumerate().take(t.nc - col) {
                        t.store1(i, col + jj, s);
                    }
                }
            }
        }
    }
}
