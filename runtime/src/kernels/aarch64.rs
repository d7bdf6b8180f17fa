//! aarch64 Advanced SIMD (NEON) kernels: the GEMM tile and the softmax exponential.

use super::tile::{Shape, Tile, Tiles};
use super::{PanelElem, NR};
use core::arch::aarch64::*;

/// The NEON sets' tile choice (their `gemm` table entry): 6 x 16 everywhere.
pub(crate) fn tiles_neon<E: PanelElem>(_shape: Shape, _n: usize, _gather: bool, _trans: bool) -> Tiles<E> {
    Tiles { mr: 6, np: 1, wide: tile_neon::<6, E>, one: tile_neon::<6, E>, direct: false }
}

/// NEON tile: `MR` rows x one panel of 16 columns (four q registers per
/// row; f16 panels widened by `fcvtl` / `fcvtl2`).
///
/// # Safety
/// NEON must be available; the pointers in `t` must cover a `[k][MR]` packed A
/// block, one `k x 16` weight panel, `t.mr` rows by `t.nc` columns of C and,
/// when non-null, `t.nc` bias values.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn tile_neon<const MR: usize, E: PanelElem>(t: &Tile<E>) {
    let mut acc = [[vdupq_n_f32(0.0); 4]; MR];
    let (mut ap, mut bp) = (t.ap, t.bp);
    for _ in 0..t.k {
        // SAFETY: one panel row (16 floats) and MR packed A values per k step.
        let b = unsafe {
            if E::HALF {
                let (b0, b1) = widen8(bp as *const u16);
                let (b2, b3) = widen8((bp as *const u16).add(8));
                [b0, b1, b2, b3]
            } else {
                let p = bp as *const f32;
                [vld1q_f32(p), vld1q_f32(p.add(4)), vld1q_f32(p.add(8)), vld1q_f32(p.add(12))]
            }
        };
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: as above.
            let av = vdupq_n_f32(unsafe { *ap.add(i) });
            for (s, bv) in row.iter_mut().zip(b.iter()) {
                *s = vfmaq_f32(*s, av, *bv);
            }
        }
        // SAFETY: advancing within (or one past) the packed blocks.
        unsafe {
            ap = ap.add(MR);
            bp = bp.add(t.brow);
        }
    }
    for (i, row) in acc.iter().enumerate() {
        if i >= t.mr {
            break;
        }
        let mut tmp = [0.0f32; NR];
        for (q, v) in row.iter().enumerate() {
            // SAFETY: tmp holds 16 floats.
            unsafe { vst1q_f32(tmp.as_mut_ptr().add(4 * q), *v) };
        }
        // SAFETY: the row scale (if any) covers rows < mr.
        let scale = if t.row_scale.is_null() { 1.0 } else { unsafe { *t.row_scale.add(i) } };
        for (jj, &s) in tmp.iter().enumerate().take(t.nc) {
            let mut v = if t.row_scale.is_null() { s } else { s * scale };
            // SAFETY: column jj < nc lies inside the bias and row i of C.
            unsafe {
                if !t.bias.is_null() {
                    v += *t.bias.add(jj);
                }
                let dst = t.c_row(i).add(jj);
                *dst = if t.accumulate { *dst + v } else { v };
            }
        }
    }
}

/// 8 IEEE halves at `p` widened exactly to two f32 vectors (`fcvtl`,
/// `fcvtl2`: base AArch64 instructions; the intrinsics need the unstable
/// `f16` type).
///
/// # Safety
/// NEON; `p` covers 8 `u16`.
#[inline(always)]
unsafe fn widen8(p: *const u16) -> (float32x4_t, float32x4_t) {
    // SAFETY: the caller's contract.
    let h = unsafe { vld1q_u16(p) };
    let (lo, hi): (float32x4_t, float32x4_t);
    // SAFETY: two register-to-register conversions; no memory, stack or flags.
    unsafe {
        core::arch::asm!(
            "fcvtl {lo:v}.4s, {h:v}.4h",
            "fcvtl2 {hi:v}.4s, {h:v}.8h",
            h = in(vreg) h,
            lo = out(vreg) lo,
            hi = out(vreg) hi,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    (lo, hi)
}

const EXP_LO: f32 = -87.336_54;
const EXP_HI: f32 = 88.376_26;
const LOG2E: f32 = core::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

#[inline]
#[target_feature(enable = "neon")]
fn exp4(x: float32x4_t) -> float32x4_t {
    let x = vminq_f32(vmaxq_f32(x, vdupq_n_f32(EXP_LO)), vdupq_n_f32(EXP_HI));
    let fx = vrndnq_f32(vmulq_f32(x, vdupq_n_f32(LOG2E)));
    let r = vfmsq_f32(x, fx, vdupq_n_f32(LN2_HI));
    let r = vfmsq_f32(r, fx, vdupq_n_f32(LN2_LO));
    let mut y = vdupq_n_f32(P[0]);
    for &c in &P[1..] {
        y = vfmaq_f32(vdupq_n_f32(c), y, r);
    }
    let r2 = vmulq_f32(r, r);
    y = vaddq_f32(vfmaq_f32(r, y, r2), vdupq_n_f32(1.0));
    let n = vcvtq_s32_f32(fx);
    let pow2 = vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(n, vdupq_n_s32(127))));
    vmulq_f32(y, pow2)
}

/// `x > m ? x : m` per lane: the portable max rule (a NaN `x` is passed
/// over; `vmaxq_f32` would return it).
#[inline]
#[target_feature(enable = "neon")]
fn max_skip_nan(x: float32x4_t, m: float32x4_t) -> float32x4_t {
    vbslq_f32(vcgtq_f32(x, m), x, m)
}

/// Replaces `row` by `exp(row - max(row))` and returns the sum (NEON).
///
/// # Safety
/// NEON must be available.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn exp_shift_sum_neon(row: &mut [f32]) -> f32 {
    let n = row.len();
    let full = n / 4 * 4;
    let mut vmax = vdupq_n_f32(f32::NEG_INFINITY);
    for c in row[..full].chunks_exact(4) {
        // SAFETY: c holds 4 floats.
        vmax = max_skip_nan(unsafe { vld1q_f32(c.as_ptr()) }, vmax);
    }
    let mx = row[full..].iter().fold(vmaxvq_f32(vmax), |a, &b| a.max(b));
    let m = vdupq_n_f32(mx);
    let mut vsum = vdupq_n_f32(0.0);
    for c in row[..full].chunks_exact_mut(4) {
        // SAFETY: c holds 4 floats.
        unsafe {
            let e = exp4(vsubq_f32(vld1q_f32(c.as_ptr()), m));
            vst1q_f32(c.as_mut_ptr(), e);
            vsum = vaddq_f32(vsum, e);
        }
    }
    let mut tail = [f32::NEG_INFINITY; 4];
    let rest = n - full;
    tail[..rest].copy_from_slice(&row[full..]);
    // SAFETY: tail holds 4 floats.
    unsafe {
        let e = exp4(vsubq_f32(vld1q_f32(tail.as_ptr()), m));
        vst1q_f32(tail.as_mut_ptr(), e);
    }
    row[full..].copy_from_slice(&tail[..rest]);
    let mut lanes = [0.0f32; 4];
    // SAFETY: lanes holds 4 floats.
    unsafe { vst1q_f32(lanes.as_mut_ptr(), vsum) };
    let mut sum = 0.0f32;
    for v in lanes.iter().chain(&tail[..rest]) {
        sum += v;
    }
    sum
}

/// Column softmax numerators on NEON (see `softmax::exp_shift_sum_cols`):
/// per 16-column strip the column maxima, then `exp(x - max)` and the sums
/// over rows in order, four 4-lane vectors at a time.
///
/// # Safety
/// NEON must be available; `cols % 16 == 0`, `sums.len() == cols`,
/// `st.len()` a multiple of `cols`.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn exp_cols_neon(st: &mut [f32], cols: usize, sums: &mut [f32]) {
    let rows = st.len() / cols;
    let base = st.as_mut_ptr();
    for j0 in (0..cols).step_by(16) {
        // SAFETY (loads/stores below): row p, columns j0 .. j0 + 16 lie inside st.
        unsafe {
            let mut m = [vdupq_n_f32(f32::NEG_INFINITY); 4];
            for p in 0..rows {
                for (v, mv) in m.iter_mut().enumerate() {
                    *mv = max_skip_nan(vld1q_f32(base.add(p * cols + j0 + 4 * v)), *mv);
                }
            }
            let mut s = [vdupq_n_f32(0.0); 4];
            for p in 0..rows {
                for v in 0..4 {
                    let ptr = base.add(p * cols + j0 + 4 * v);
                    let e = exp4(vsubq_f32(vld1q_f32(ptr), m[v]));
                    vst1q_f32(ptr, e);
                    s[v] = vaddq_f32(s[v], e);
                }
            }
            for (v, sv) in s.iter().enumerate() {
                // SAFETY: sums holds cols floats.
                vst1q_f32(sums.as_mut_ptr().add(j0 + 4 * v), *sv);
            }
        }
    }
}
