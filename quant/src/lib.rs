//! # semradiff-quant
//!
//! Quantization math and the versioned, zero-copy weight blob format
//! ([`blob`], specified in `docs/blob-format.md`). This crate is `no_std`;
//! the blob writer needs feature `std`.
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_docs)]

pub mod blob;
pub mod crc32;

/// Symmetric int8 scale for values whose largest magnitude is `max_abs`:
/// `q = round(x / scale)` in [-127, 127]. A zero or non-finite range gives scale 1.
pub fn symmetric_scale(max_abs: f32) -> f32 {
    if max_abs.is_finite() && max_abs > 0.0 {
        max_abs / 127.0
    } else {
        1.0
    }
}

/// Quantizes one value with a symmetric scale (round half away from zero, saturating).
pub fn quantize(x: f32, scale: f32) -> i8 {
    let v = x / scale;
    let r = if v >= 0.0 { v + 0.5 } else { v - 0.5 };
    // `as` saturates and maps NaN to 0.
    (r as i32).clamp(-127, 127) as i8
}

/// Quantizes one weight row (one output channel) the way the runtime's
/// int8 kernels quantize at load time (`kernels::int8::quantize_weights`):
/// `max = max |x|`, `scale = max / 127`, `q = round_half_even(clamp(x *
/// (127 / max), -127, 127))`, so a blob's int8 weights equal what the
/// runtime would compute from the f32 values. Returns the scale; a row with
/// `max < 2^-100` (all zero) gets `q = 0` and scale 1 (blobs need positive
/// scales; the dequantized row is zero either way). Rows must be finite.
pub fn quantize_row_symmetric(row: &[f32], out: &mut [i8]) -> f32 {
    const TINY: f32 = 7.888_609e-31; // 2^-100
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds half to even
    let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if max.is_nan() || max < TINY {
        out.iter_mut().for_each(|q| *q = 0);
        return 1.0;
    }
    let inv = 127.0 / max;
    for (q, &x) in out.iter_mut().zip(row) {
        let v = (x * inv).clamp(-127.0, 127.0);
        *q = ((v + MAGIC) - MAGIC) as i32 as i8;
    }
    max / 127.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_error_is_half_a_step() {
        let s = symmetric_scale(2.0);
        for i in -200..=200 {
            let x = i as f32 / 100.0;
            let back = quantize(x, s) as f32 * s;
            assert!((back - x).abs() <= s / 2.0 + 1e-6, "{x} -> {back}");
        }
        assert_eq!(quantize(100.0, s), 127);
        assert_eq!(quantize(-100.0, s), -127);
        assert_eq!(quantize(f32::NAN, s), 0);
        assert_eq!(symmetric_scale(0.0), 1.0);
    }

    #[test]
    fn row_quantization_rounds_half_to_even_like_the_kernels() {
        // max = 127: inv = 1 exactly, so the halves below are exact ties.
        let row = [127.0f32, -1.5, 2.5, 3.5, 0.0, -127.0];
        let mut q = [0i8; 6];
        let s = quantize_row_symmetric(&row, &mut q);
        assert_eq!(s, 1.0);
        assert_eq!(q, [127, -2, 2, 4, 0, -127]); // -1.5 -> -2, 2.5 -> 2, 3.5 -> 4
        let mut z = [5i8; 3];
        assert_eq!(quantize_row_symmetric(&[0.0; 3], &mut z), 1.0);
        assert_eq!(z, [0; 3]);
    }
}
