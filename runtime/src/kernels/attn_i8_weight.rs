//! The int8 attention core's softmax-weight rule (step 5 of the core in
//! `attn_i8.rs`), shared by the portable reference and every SIMD kernel:
//! the cubic for `127 * 2^f`, the exponent clamp and the score floor.

use super::int8_quant::MAGIC;

/// Coefficients (constant term first) of the cubic for `127 * 2^f` on
/// `f` in `[-0.5, 0.5]` (weighted least squares, max relative error 7.5e-5).
pub const POLY: [f32; 4] = [126.990_87, 88.044_14, 30.811_615, 7.006_801_6];
/// Lower clamp of the base-2 exponent: `127 * 2^-9 < 0.5`, so weights of
/// scores at least 9 octaves below the maximum are exactly 0.
pub const T_MIN: f32 = -9.0;
/// `mx - 2^30`, saturating: the lowest score [`weight`] distinguishes
/// (lower ones, and the padded keys' `i32::MIN`, count as this far below).
#[inline]
pub(crate) fn floor(mx: i32) -> i32 {
    mx.saturating_sub(1 << 30)
}

/// Step 5 for one score, given `c` and the maximum `mx` (the reference
/// every SIMD path matches): the 7-bit softmax weight.
#[inline]
pub(crate) fn weight(s: i32, c: f32, mx: i32) -> i8 {
    let e = s.max(floor(mx)) - mx;
    let t = ((e as f32) * c).max(T_MIN);
    let n = (t + MAGIC) - MAGIC;
    let f = t - n;
    let p = libm::fmaf(libm::fmaf(libm::fmaf(POLY[3], f, POLY[2]), f, POLY[1]), f, POLY[0]);
    // n is an integer in [-9, 0]: 2^n from its exponent bits, exact.
    let y = p * f32::from_bits(((n as i32 + 127) as u32) << 23);
    ((y + MAGIC) - MAGIC) as i32 as i8
}
