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

/// Quantizes one weight row (one output channel) with the runtime's int8
/// quantizer (`kernels::int8::quantize_rows`, the one implementation of the
/// rule, on the kernel table's instruction set: every set gives the portable
/// bits), so a blob's int8 weights equal what the runtime computes from the
/// f32 values at load time: `max = max |x|`, `scale = max / 127`, `q =
/// round_half_even(clamp(x * (127 / max), -127, 127))`. `out` holds
/// `row.len()` codes. Returns the scale; a row with `max < 2^-100` (all
/// zero), a non-finite row or an `out` of another length gets `q = 0` and
/// scale 1 (blobs need positive scales; the dequantized row is zero either
/// way). Rows must be finite (the exporter refuses others before).
pub fn quantize_row_symmetric(row: &[f32], out: &mut [i8]) -> f32 {
    let k = row.len();
    let mut scale = [0.0f32];
    let done =
        out.len() == k && semradiff_runtime::kernels::int8::quantize_rows(1, row, k, k, out, k, &mut scale).is_ok();
    if done && scale[0] > 0.0 && scale[0].is_finite() {
        scale[0]
    } else {
        out.iter_mut().for_each(|q| *q = 0);
        1.0
    }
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
        // Not finite, or `out` of another length: zeros and scale 1, no panic.
        let mut z = [5i8; 2];
        assert_eq!(quantize_row_symmetric(&[f32::NAN, 1.0], &mut z), 1.0);
        assert_eq!(z, [0; 2]);
        let mut z = [5i8; 2];
        assert_eq!(quantize_row_symmetric(&[1.0; 3], &mut z), 1.0);
        assert_eq!(z, [0; 2]);
    }

    /// The blob's codes are the runtime's load-time codes: quantizing a
    /// weight row here and packing the codes gives the bytes (and scale)
    /// `kernels::int8::quantize_weights` packs from the f32 row, on every
    /// kernel set this CPU runs (the runtime's quantizer dispatches).
    #[test]
    fn row_quantization_is_the_runtimes_load_time_quantization() {
        use semradiff_runtime::kernels::int8::{pack_weights_i8, packed_i8_len, quantize_weights};
        let k = 37;
        let row: std::vec::Vec<f32> = (0..k).map(|i| ((i * 7919) % 97) as f32 / 13.0 - 3.3).collect();
        let mut q = std::vec![0i8; k];
        let s = quantize_row_symmetric(&row, &mut q);
        let (mut a, mut b) = (std::vec![0i8; packed_i8_len(1, k)], std::vec![0i8; packed_i8_len(1, k)]);
        let mut s_load = [0.0f32];
        quantize_weights(&row, 1, k, k, &mut a, &mut s_load).unwrap();
        pack_weights_i8(&q, 1, k, k, &mut b).unwrap();
        assert_eq!(a, b, "codes");
        assert_eq!(s.to_bits(), s_load[0].to_bits(), "scale");
    }
}
