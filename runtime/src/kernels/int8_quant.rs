//! The int8 scheme's quantizers and weight packing (the rules and the
//! packed layout are documented on [`super::int8`]): per-row symmetric
//! quantization, the weights' per-output-channel quantization and packing.

use crate::error::{BadValue, Error, Result};

/// Output columns per packed panel.
pub const NR_I8: usize = 16;
/// Reduction steps per packed group.
pub const KG_I8: usize = 4;
/// Largest supported reduction length: keeps every i32 sum exact.
pub const K_MAX_I8: usize = 1 << 17;
/// Bytes of one packed panel (16 columns) for reduction length `k`.
pub const fn panel_bytes(k: usize) -> usize {
    k.div_ceil(KG_I8) * KG_I8 * NR_I8 + NR_I8 * 4
}

/// Bytes (`i8` elements) a packed `n x k` int8 weight matrix occupies.
pub const fn packed_i8_len(n: usize, k: usize) -> usize {
    n.div_ceil(NR_I8) * panel_bytes(k)
}

// ------------------------------------------------------------ quantization

/// Bits of `2^-100`: rows whose largest magnitude is below quantize to zero
/// (keeps `127 / max` finite and `max / 127` normal).
const TINY_BITS: u32 = 0x0d80_0000;
/// Bits of +infinity: maxima at or above it (infinity, NaN) are non-finite.
const INF_BITS: u32 = 0x7f80_0000;
/// `1.5 * 2^23`: adding and subtracting it rounds `|x| <= 2^22` to an
/// integer, ties to even (IEEE default rounding).
pub(crate) const MAGIC: f32 = 12_582_912.0;

/// How a row quantizes, from the bits of its largest magnitude.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum RowQ {
    /// All `q = 0`, scale 0.
    Zero,
    /// All `q = 0`, scale NaN (the row holds NaN or infinity).
    NonFinite,
    /// `q = rne(clamp(x inv))`; `scale = max / 127`, `inv = 127 / max`.
    Scaled { scale: f32, inv: f32 },
}

#[inline]
pub(crate) fn row_q(max_bits: u32) -> RowQ {
    if max_bits >= INF_BITS {
        RowQ::NonFinite
    } else if max_bits < TINY_BITS {
        RowQ::Zero
    } else {
        let max = f32::from_bits(max_bits);
        RowQ::Scaled { scale: max / 127.0, inv: 127.0 / max }
    }
}

/// Largest `bits(|x|)` of a row (integer maximum: exact, order-free).
pub(crate) fn max_abs_bits(row: &[f32]) -> u32 {
    row.iter().fold(0u32, |m, v| m.max(v.to_bits() & 0x7fff_ffff))
}

/// One quantized value: `rne(clamp(x inv, -127, 127))` (`x inv` finite).
#[inline(always)]
pub(crate) fn q1(x: f32, inv: f32) -> i8 {
    let v = (x * inv).clamp(-127.0, 127.0);
    ((v + MAGIC) - MAGIC) as i32 as i8
}

/// Quantizes `row` into `out` (same length) with the portable code;
/// returns the row scale. With `offset`, stores `q ^ 0x80` (= `q + 128` as
/// u8, the VNNI kernel's unsigned operand). Every table's `quantize` entry
/// gives these bits.
pub(crate) fn quantize_row_generic(row: &[f32], out: &mut [i8], offset: bool) -> f32 {
    let off = if offset { i8::MIN } else { 0 };
    match row_q(max_abs_bits(row)) {
        RowQ::Zero => {
            out.fill(off);
            0.0
        }
        RowQ::NonFinite => {
            out.fill(off);
            f32::NAN
        }
        RowQ::Scaled { scale, inv } => {
            for (q, &x) in out.iter_mut().zip(row) {
                *q = q1(x, inv) ^ off;
            }
            scale
        }
    }
}

/// `rows * ld` style extent `(rows - 1) ld + width` without overflow.
pub(crate) fn extent(rows: usize, ld: usize, width: usize) -> Option<usize> {
    rows.checked_sub(1)?.checked_mul(ld)?.checked_add(width)
}

pub(crate) fn check(what: &'static str, got: usize, expected: Option<usize>, stride_ok: bool) -> Result<()> {
    match expected {
        Some(e) if got >= e && stride_ok => Ok(()),
        _ => Err(Error::ShapeMismatch { what, expected: expected.unwrap_or(usize::MAX), got }),
    }
}

pub(crate) fn check_k(k: usize) -> Result<()> {
    if k > K_MAX_I8 {
        return Err(Error::BadConfig { field: "int8.k", reason: "reduction length above K_MAX_I8 = 131072" });
    }
    Ok(())
}

// ------------------------------------------------------------ weight packing

/// Writes row `j` (values `row(p)`, `p < k`) of a packed matrix and its sum.
fn pack_row(out: &mut [i8], j: usize, k: usize, row: impl Fn(usize) -> i8) {
    let pb = panel_bytes(k);
    let panel = &mut out[(j / NR_I8) * pb..(j / NR_I8 + 1) * pb];
    let jj = j % NR_I8;
    let mut sum = 0i32;
    for p in 0..k {
        let v = row(p);
        sum += v as i32;
        panel[(p / KG_I8) * KG_I8 * NR_I8 + jj * KG_I8 + p % KG_I8] = v;
    }
    let s0 = pb - NR_I8 * 4 + jj * 4;
    for (d, b) in panel[s0..s0 + 4].iter_mut().zip(sum.to_ne_bytes()) {
        *d = b as i8;
    }
}

/// Quantizes `W [n x k]` (row `j` at `w[j ldw..]`, f32) per output row and
/// packs it: `packed` holds [`packed_i8_len`]`(n, k)` bytes, `scales` `n`
/// floats. Pad entries become zero. NaN or infinity in `W` is an error.
pub fn quantize_weights(
    w: &[f32],
    n: usize,
    k: usize,
    ldw: usize,
    packed: &mut [i8],
    scales: &mut [f32],
) -> Result<()> {
    check_k(k)?;
    check("int8.packed", packed.len(), Some(packed_i8_len(n, k)), true)?;
    check("int8.w_scales", scales.len(), Some(n), true)?;
    if n == 0 {
        return Ok(());
    }
    if k > 0 {
        check("int8.w", w.len(), extent(n, ldw, k), ldw >= k)?;
    }
    packed[..packed_i8_len(n, k)].fill(0);
    for j in 0..n {
        let row = if k == 0 { &[][..] } else { &w[j * ldw..j * ldw + k] };
        let inv = match row_q(max_abs_bits(row)) {
            RowQ::NonFinite => {
                let p = row.iter().position(|v| !v.is_finite()).unwrap_or(0);
                let kind = if row[p].is_nan() { BadValue::NaN } else { BadValue::Infinite };
                return Err(Error::BadValue { what: "int8.w", index: j * ldw + p, kind });
            }
            RowQ::Zero => {
                scales[j] = 0.0;
                0.0
            }
            RowQ::Scaled { scale, inv } => {
                scales[j] = scale;
                inv
            }
        };
        pack_row(packed, j, k, |p| q1(row[p], inv));
    }
    Ok(())
}

/// Packs already quantized weights `w_q [n x k]` (row `j` at `w_q[j ldw..]`,
/// values in `[-127, 127]`; e.g. from a weight blob) into `packed`
/// ([`packed_i8_len`]`(n, k)` bytes). `-128` is an error (the kernels rely on
/// the symmetric range).
pub fn pack_weights_i8(w_q: &[i8], n: usize, k: usize, ldw: usize, packed: &mut [i8]) -> Result<()> {
    check_k(k)?;
    check("int8.packed", packed.len(), Some(packed_i8_len(n, k)), true)?;
    if n == 0 {
        return Ok(());
    }
    if k > 0 {
        check("int8.w_q", w_q.len(), extent(n, ldw, k), ldw >= k)?;
        if (0..n).any(|j| w_q[j * ldw..j * ldw + k].contains(&i8::MIN)) {
            return Err(Error::BadConfig { field: "int8.w_q", reason: "-128 is outside the symmetric range" });
        }
    }
    packed[..packed_i8_len(n, k)].fill(0);
    for j in 0..n {
        pack_row(packed, j, k, |p| w_q[j * ldw + p]);
    }
    Ok(())
}
