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
}
