//! aarch64 kernels of the int8 attention core (`attn_i8.rs`): `sdot` by
//! element (issued through `asm!`, see `int8_neon.rs`) for the scores and
//! the value sums, NEON f32 for the weights. Bit-exact with the generic
//! path (tests in `attn_i8.rs`, run under qemu-aarch64).
//!
//! # Safety (every function)
//! NEON (and, where enabled, the dot-product extension) must be available;
//! the slices have the padded lengths of `attn_i8.rs` (`qq`: a multiple of
//! 16 bytes covering `4 d4`, `kp`: `scores.len() 4 d4` bytes, `codes`:
//! `lp`, `vp`: `lp 16 v16` bytes, `acc`: `16 v16`; `scores.len()` and `lp`
//! multiples of 16).

use super::attn_i8_weight::{floor, POLY, T_MIN};
use core::arch::aarch64::*;
use core::arch::asm;

/// `acc += sdot(w, a.4b[lane])` with the lane chosen at run time.
macro_rules! sdot_lane {
    ($acc:expr, $w:expr, $a:expr, $lane:expr) => {
        match $lane {
            0 => sdot!($acc, $w, $a, 0),
            1 => sdot!($acc, $w, $a, 1),
            2 => sdot!($acc, $w, $a, 2),
            _ => sdot!($acc, $w, $a, 3),
        }
    };
}

/// The scores of all keys (`scores.len()`, a multiple of 16) and their
/// maximum over the first `full` keys.
#[target_feature(enable = "neon,dotprod")]
pub(crate) unsafe fn scores_dot(qq: &[i8], kp: &[i8], d4: usize, scores: &mut [i32], full: usize) -> i32 {
    debug_assert!(qq.len() >= 4 * d4 && qq.len().is_multiple_of(16) && kp.len() >= scores.len() * 4 * d4);
    let nb = scores.len() / 16;
    let mut vmax = vdupq_n_s32(i32::MIN);
    for kb in 0..nb {
        let mut acc = [vdupq_n_s32(0); 4];
        for j in 0..d4 {
            // SAFETY: block `kb` reads `kp[kb 64 d4 .. (kb + 1) 64 d4]`, the
            // query 16 bytes at a time within `qq`.
            let (a, w) = unsafe {
                let k = kp.as_ptr().add((kb * d4 + j) * 64);
                (vld1q_s8(qq.as_ptr().add(16 * (j / 4))), [0, 16, 32, 48].map(|o| vld1q_s8(k.add(o))))
            };
            for (acc, &w) in acc.iter_mut().zip(&w) {
                sdot_lane!(*acc, w, a, j % 4);
            }
        }
        for (r, &s) in acc.iter().enumerate() {
            // SAFETY: 4 of the block's 16 scores.
            unsafe { vst1q_s32(scores.as_mut_ptr().add(16 * kb + 4 * r), s) };
        }
        if 16 * kb < full {
            vmax = vmaxq_s32(vmax, vmaxq_s32(vmaxq_s32(acc[0], acc[1]), vmaxq_s32(acc[2], acc[3])));
        }
    }
    vmaxvq_s32(vmax)
}

/// 4 weights (`weight` in `attn_i8.rs`) of the scores `s`.
#[inline]
#[target_feature(enable = "neon")]
fn weights4(s: int32x4_t, cv: float32x4_t, mx: (int32x4_t, int32x4_t), p: &[float32x4_t; 4]) -> int32x4_t {
    let e = vcvtq_f32_s32(vsubq_s32(vmaxq_s32(s, mx.1), mx.0));
    let t = vmaxq_f32(vmulq_f32(e, cv), vdupq_n_f32(T_MIN));
    let n = vrndnq_f32(t);
    let f = vsubq_f32(t, n);
    let y = vfmaq_f32(p[0], vfmaq_f32(p[1], vfmaq_f32(p[2], p[3], f), f), f);
    // 2^n from its exponent bits (n an integer in [-9, 0]).
    let two_n = vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(n), vdupq_n_s32(127))));
    vcvtnq_s32_f32(vmulq_f32(y, two_n))
}

/// The 7-bit weights of the first `lp` scores (a multiple of 16) into
/// `codes`; returns their sum.
#[target_feature(enable = "neon")]
pub(crate) unsafe fn weights_neon(scores: &[i32], c: f32, mx: i32, codes: &mut [i8], lp: usize) -> i32 {
    debug_assert!(scores.len() >= lp && codes.len() >= lp && lp.is_multiple_of(16));
    let (cv, m) = (vdupq_n_f32(c), (vdupq_n_s32(mx), vdupq_n_s32(floor(mx))));
    let p = POLY.map(|x| vdupq_n_f32(x));
    let mut z = vdupq_n_s32(0);
    for i in (0..lp).step_by(16) {
        // SAFETY: 16 scores and 16 codes at `i < lp`.
        unsafe {
            let sp = scores.as_ptr().add(i);
            let w = [0, 4, 8, 12].map(|o| weights4(vld1q_s32(sp.add(o)), cv, m, &p));
            z = vaddq_s32(z, vaddq_s32(vaddq_s32(w[0], w[1]), vaddq_s32(w[2], w[3])));
            // 0..=127: the narrowing moves are exact.
            let lo = vcombine_s16(vmovn_s32(w[0]), vmovn_s32(w[1]));
            let hi = vcombine_s16(vmovn_s32(w[2]), vmovn_s32(w[3]));
            vst1q_s8(codes.as_mut_ptr().add(i), vcombine_s8(vmovn_s16(lo), vmovn_s16(hi)));
        }
    }
    vaddvq_s32(z)
}

/// `acc[j] = sum_key codes[key] vq[key][j]` over `lp` keys (a multiple of
/// 16) for `16 v16` channels.
#[target_feature(enable = "neon,dotprod")]
pub(crate) unsafe fn values_dot(codes: &[i8], vp: &[i8], lp: usize, v16: usize, acc: &mut [i32]) {
    debug_assert!(codes.len() >= lp && vp.len() >= lp * 16 * v16 && acc.len() >= 16 * v16);
    for cb in 0..v16 {
        let mut a = [vdupq_n_s32(0); 4];
        for g in 0..lp / 4 {
            // SAFETY: key group `g < lp / 4` reads the codes `16 (g / 4) ..`
            // (16 bytes within `lp`) and the 64-byte value block `g v16 + cb`.
            let (w, v) = unsafe {
                let v = vp.as_ptr().add((g * v16 + cb) * 64);
                (vld1q_s8(codes.as_ptr().add(16 * (g / 4))), [0, 16, 32, 48].map(|o| vld1q_s8(v.add(o))))
            };
            for (a, &v) in a.iter_mut().zip(&v) {
                sdot_lane!(*a, v, w, g % 4);
            }
        }
        for (r, &s) in a.iter().enumerate() {
            // SAFETY: 4 of the block's 16 channels.
            unsafe { vst1q_s32(acc.as_mut_ptr().add(16 * cb + 4 * r), s) };
        }
    }
}
