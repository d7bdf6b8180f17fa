//! x86_64 int8 kernels: activation quantization (AVX2), the AVX2 tile
//! (`vpmaddubsw` with the sign trick) and the AVX-512 VNNI tile (`vpdpbusd`
//! with the `+128` offset). Bit-exact with the generic path (`int8_tests.rs`).
//!
//! Every tile reads the quantized row block row-major (row `i` at
//! `a + i lda`) and the packed weights as documented on `int8.rs`; the i32 accumulators are
//! exact, and the f32 epilogue runs the reference operations in the reference
//! order (`(acc * a_scale) * w_scale`, `+ bias`, `C +`; no FMA).

use super::int8_quant::{row_q, RowQ, NR_I8};
use super::int8_tile::{TileI8, TilesI8};
use core::arch::x86_64::*;

/// The AVX2 set's int8 tile family (its `int8.gemm` entry): 4 x 16, the
/// block rows holding `q` then `|q|`.
pub(crate) fn tiles_avx2(_k: usize) -> TilesI8 {
    TilesI8 { mr: 4, abs: true, np: 1, wide: tile_avx2::<4>, one: tile_avx2::<4>, offset: false, amx: false }
}

/// The AVX-512 VNNI sets' int8 tile family: 12 x 32 (`q + 128` rows).
pub(crate) fn tiles_vnni(_k: usize) -> TilesI8 {
    TilesI8 { mr: 12, abs: false, np: 2, wide: tile_vnni::<12, 2>, one: tile_vnni::<12, 1>, offset: true, amx: false }
}

/// Quantizes one row (see `int8::quantize_row`): the integer maximum of
/// `bits(|x|)`, the shared row rule, then [`quantize_avx2`].
///
/// # Safety
/// AVX2 must be available.
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn quantize_row_avx2(row: &[f32], out: &mut [i8], off: i8) -> f32 {
    match row_q(max_abs_bits_avx2(row)) {
        RowQ::Zero => {
            out.fill(off);
            0.0
        }
        RowQ::NonFinite => {
            out.fill(off);
            f32::NAN
        }
        RowQ::Scaled { scale, inv } => {
            // SAFETY: AVX2 (this function's contract).
            unsafe { quantize_avx2(row, inv, out, off) };
            scale
        }
    }
}

/// [`quantize_row_avx2`] with 16-lane AVX-512 loops (the VNNI path's
/// quantizer; same operations, same bits).
///
/// # Safety
/// AVX-512F must be available.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn quantize_row_avx512(row: &[f32], out: &mut [i8], off: i8) -> f32 {
    let n = row.len().min(out.len());
    let mask = _mm512_set1_epi32(0x7fff_ffff);
    let mut m = [_mm512_setzero_si512(); 2];
    let mut wide = row[..n].chunks_exact(32);
    for c in &mut wide {
        for (j, mj) in m.iter_mut().enumerate() {
            // SAFETY: c holds 32 floats; 16 of them from 16 j.
            let v = unsafe { _mm512_loadu_si512(c.as_ptr().add(16 * j).cast()) };
            *mj = _mm512_max_epu32(*mj, _mm512_and_si512(v, mask));
        }
    }
    let rest = wide.remainder();
    let tail: __mmask16 = ((1u32 << rest.len().min(16)) - 1) as u16;
    // SAFETY: the masked lanes (rest.len() < 32, first 16) lie inside `rest`.
    let v = unsafe { _mm512_maskz_loadu_epi32(tail, rest.as_ptr().cast()) };
    let mut v0 = _mm512_max_epu32(_mm512_max_epu32(m[0], m[1]), _mm512_and_si512(v, mask));
    if rest.len() > 16 {
        let tail2: __mmask16 = ((1u32 << (rest.len() - 16)) - 1) as u16;
        // SAFETY: lanes 16 .. rest.len() of `rest`.
        let v = unsafe { _mm512_maskz_loadu_epi32(tail2, rest.as_ptr().add(16).cast()) };
        v0 = _mm512_max_epu32(v0, _mm512_and_si512(v, mask));
    }
    let (scale, inv) = match row_q(_mm512_reduce_max_epu32(v0)) {
        RowQ::Zero => {
            out.fill(off);
            return 0.0;
        }
        RowQ::NonFinite => {
            out.fill(off);
            return f32::NAN;
        }
        RowQ::Scaled { scale, inv } => (scale, inv),
    };
    let (vi, lo, hi) = (_mm512_set1_ps(inv), _mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
    let offv = _mm_set1_epi8(off);
    let (src, dst) = (row.as_ptr(), out.as_mut_ptr());
    let mut i = 0;
    while i < n {
        let left = n - i;
        let k: __mmask16 = if left >= 16 { 0xffff } else { ((1u32 << left) - 1) as u16 };
        // SAFETY: the lanes of mask `k` are values i .. min(i + 16, n) of
        // `row` (masked-off lanes are not accessed); a whole vector stores 16
        // bytes at i + 16 <= n, a partial one goes through `tmp`.
        unsafe {
            let v = _mm512_mul_ps(_mm512_maskz_loadu_ps(k, src.add(i)), vi);
            // Clamp, round to nearest even (default MXCSR), narrow (exact:
            // |q| <= 127).
            let q = _mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(v, lo), hi));
            let b = _mm_xor_si128(_mm512_cvtsepi32_epi8(q), offv);
            if left >= 16 {
                _mm_storeu_si128(dst.add(i).cast(), b);
            } else {
                let mut tmp = [0i8; 16];
                _mm_storeu_si128(tmp.as_mut_ptr().cast(), b);
                out[i..n].copy_from_slice(&tmp[..left]);
            }
        }
        i += 16;
    }
    scale
}

/// Largest `bits(|x|)` of `row` (see `int8::max_abs_bits`): 32 values per
/// step in four accumulators, then 8, then a scalar tail.
#[inline]
#[target_feature(enable = "avx2")]
fn max_abs_bits_avx2(row: &[f32]) -> u32 {
    let mask = _mm256_set1_epi32(0x7fff_ffff);
    let mut m = [_mm256_setzero_si256(); 4];
    let mut wide = row.chunks_exact(32);
    for c in &mut wide {
        for (j, mj) in m.iter_mut().enumerate() {
            // SAFETY: c holds 32 floats; 8 of them from 8 j (unaligned load).
            let v = unsafe { _mm256_loadu_si256(c.as_ptr().add(8 * j).cast()) };
            *mj = _mm256_max_epu32(*mj, _mm256_and_si256(v, mask));
        }
    }
    let mut v = _mm256_max_epu32(_mm256_max_epu32(m[0], m[1]), _mm256_max_epu32(m[2], m[3]));
    let mut narrow = wide.remainder().chunks_exact(8);
    for c in &mut narrow {
        // SAFETY: c holds 8 floats.
        let x = unsafe { _mm256_loadu_si256(c.as_ptr().cast()) };
        v = _mm256_max_epu32(v, _mm256_and_si256(x, mask));
    }
    v = _mm256_max_epu32(v, _mm256_permute2x128_si256::<1>(v, v));
    v = _mm256_max_epu32(v, _mm256_shuffle_epi32::<0b0100_1110>(v));
    v = _mm256_max_epu32(v, _mm256_shuffle_epi32::<0b1011_0001>(v));
    let tail = narrow.remainder().iter().map(|x| x.to_bits() & 0x7fff_ffff);
    tail.fold(_mm256_cvtsi256_si32(v) as u32, u32::max)
}

/// `out[i] = rne(clamp(row[i] inv, -127, 127)) ^ off` (`row` finite, `inv`
/// finite; `out.len() == row.len()`); 32 values per step, scalar tail.
///
/// # Safety
/// AVX2 must be available.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn quantize_avx2(row: &[f32], inv: f32, out: &mut [i8], off: i8) {
    let n = row.len().min(out.len());
    let offv = _mm256_set1_epi8(off);
    let (vi, lo, hi) = (_mm256_set1_ps(inv), _mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
    // packs_epi32 / packs_epi16 work per 128-bit lane: dword d of the packed
    // bytes holds values 4 (d % 4 * 2 + d / 4) ..; this puts them in order.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let full = n / 32 * 32;
    let (src, dst) = (row.as_ptr(), out.as_mut_ptr());
    let mut i = 0;
    while i < full {
        // SAFETY: i + 32 <= n: 32 floats of `row`, 32 bytes of `out`.
        unsafe {
            let mut q = [_mm256_setzero_si256(); 4];
            for (j, qj) in q.iter_mut().enumerate() {
                let v = _mm256_mul_ps(_mm256_loadu_ps(src.add(i + 8 * j)), vi);
                // Clamp, then round to nearest even (cvtps2dq under the
                // default MXCSR, which Rust code never changes).
                *qj = _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(v, lo), hi));
            }
            let w01 = _mm256_packs_epi32(q[0], q[1]);
            let w23 = _mm256_packs_epi32(q[2], q[3]);
            let b = _mm256_permutevar8x32_epi32(_mm256_packs_epi16(w01, w23), order);
            _mm256_storeu_si256(dst.add(i).cast(), _mm256_xor_si256(b, offv));
        }
        i += 32;
    }
    for (q, &x) in out[full..n].iter_mut().zip(&row[full..n]) {
        *q = super::int8_quant::q1(x, inv) ^ off;
    }
}

/// AVX2 tile: `MR` rows x one panel of 16 columns (two ymm per row).
///
/// Sign trick: `vpmaddubsw` multiplies unsigned by signed bytes and adds
/// adjacent pairs into i16 with saturation. With `u = |a|` (precomputed by the
/// driver) and `s = sign(a) w` (`vpsignb w, a`) every product `u s = a w`, and since
/// `|a|, |w| <= 127` (never -128: activations are clamped, packed weights
/// checked) a pair sum is at most `2 127^2 = 32258 < 32767`: no saturation.
/// `vpmaddwd` with ones adds the pairs into exact i32 column sums.
///
/// # Safety
/// AVX2 must be available; `t` describes `MR` block rows (`q` in the first
/// half of each row, `|q|` in the second, `4 k4` bytes each), one panel
/// (`k4` 64-byte blocks), `t.mr <= MR` rows by `t.nc <= 16` columns of C and
/// `t.nc` scales (and bias values when non-null).
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn tile_avx2<const MR: usize>(t: &TileI8) {
    let ones = _mm256_set1_epi16(1);
    let mut acc = [[_mm256_setzero_si256(); 2]; MR];
    let (mut ap, mut wp, half) = (t.a, t.w, t.lda / 2);
    for _ in 0..t.k4 {
        // SAFETY: one 64-byte weight block and 4 bytes of q and |q| of each
        // of the MR rows per step.
        let (w0, w1) = unsafe { (_mm256_loadu_si256(wp.cast()), _mm256_loadu_si256(wp.add(32).cast())) };
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: as above.
            let (a4, u) = unsafe {
                let r = ap.add(i * t.lda);
                (
                    _mm256_set1_epi32(r.cast::<i32>().read_unaligned()),
                    _mm256_set1_epi32(r.add(half).cast::<i32>().read_unaligned()),
                )
            };
            let p0 = _mm256_maddubs_epi16(u, _mm256_sign_epi8(w0, a4));
            let p1 = _mm256_maddubs_epi16(u, _mm256_sign_epi8(w1, a4));
            row[0] = _mm256_add_epi32(row[0], _mm256_madd_epi16(p0, ones));
            row[1] = _mm256_add_epi32(row[1], _mm256_madd_epi16(p1, ones));
        }
        // SAFETY: advancing within (or one past) the rows and the panel.
        unsafe {
            ap = ap.add(4);
            wp = wp.add(64);
        }
    }
    // SAFETY: the caller's contract.
    unsafe { epilogue_avx2::<MR>(t, &acc) };
}

/// Stores `acc[i][h]` (columns `8 h .. 8 h + 8`) of rows `< t.mr`: whole
/// vectors where 8 columns are valid, the scalar reference for the rest.
///
/// # Safety
/// AVX2; `t` describes rows `< t.mr`, columns `< t.nc` of C, scales and bias.
#[inline(always)]
unsafe fn epilogue_avx2<const MR: usize>(t: &TileI8, acc: &[[__m256i; 2]; MR]) {
    // SAFETY (whole function): the caller's contract; vector accesses cover
    // columns `8 h .. 8 h + 8 <= nc` only.
    unsafe {
        for (i, row) in acc.iter().enumerate().take(t.mr) {
            let sa = _mm256_set1_ps(*t.sa.add(i));
            let crow = t.c.add(i * t.ldc);
            for (h, &v) in row.iter().enumerate() {
                let col = 8 * h;
                if col + 8 <= t.nc {
                    let mut f = _mm256_mul_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(v), sa), _mm256_loadu_ps(t.sw.add(col)));
                    if !t.bias.is_null() {
                        f = _mm256_add_ps(f, _mm256_loadu_ps(t.bias.add(col)));
                    }
                    let dst = crow.add(col);
                    if t.accumulate {
                        f = _mm256_add_ps(_mm256_loadu_ps(dst), f);
                    }
                    _mm256_storeu_ps(dst, f);
                } else if col < t.nc {
                    let mut lanes = [0i32; 8];
                    _mm256_storeu_si256(lanes.as_mut_ptr().cast(), v);
                    for (jj, &s) in lanes.iter().enumerate().take(t.nc - col) {
                        t.store1(i, col + jj, s);
                    }
                }
            }
        }
    }
}

/// AVX-512 VNNI tile: `MR` rows x `NP` panels of 16 columns (one zmm each).
///
/// `vpdpbusd` adds four `u8 x i8` products into each i32 lane without
/// intermediate saturation. The row block holds `q + 128` (unsigned, from
/// the driver), so a lane collects `sum (q + 128) w = sum q w + 128 colsum`;
/// the column sums stored after each panel remove the offset. Lanes may wrap
/// on the way (`255 127 k` exceeds i32 for large k) but all arithmetic is
/// modulo 2^32 and the true result fits (`k <= K_MAX_I8`), so it is exact.
///
/// # Safety
/// AVX-512F, AVX-512BW and AVX-512 VNNI must be available; `t` describes
/// `MR` block rows of `4 k4` bytes (`t.lda` apart), `NP` panels `t.wps` bytes apart, `t.mr <= MR` rows
/// by `t.nc <= 16 NP` columns of C and `t.nc` scales (and bias values when
/// non-null).
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(crate) unsafe fn tile_vnni<const MR: usize, const NP: usize>(t: &TileI8) {
    // SAFETY: the caller's contract.
    unsafe {
        let acc = kloop_vnni::<MR, NP>(t);
        epilogue_512::<MR, NP>(t, &acc);
    }
}

/// # Safety
/// As [`tile_vnni`].
#[inline(always)]
#[allow(clippy::needless_range_loop)] // const-bounded index loops keep `acc` in registers
unsafe fn kloop_vnni<const MR: usize, const NP: usize>(t: &TileI8) -> [[__m512i; NP]; MR] {
    // SAFETY (whole function): the caller's contract: per step one 64-byte
    // block of each of the NP panels and 4 bytes of each of the MR rows; the
    // sums follow the k4 blocks of each panel.
    unsafe {
        let mut acc = [[_mm512_setzero_si512(); NP]; MR];
        let (mut ap, mut wp) = (t.a, t.w);
        for _ in 0..t.k4 {
            let mut wv = [_mm512_setzero_si512(); NP];
            for q in 0..NP {
                wv[q] = _mm512_loadu_si512(wp.add(q * t.wps).cast());
            }
            for i in 0..MR {
                let av = _mm512_set1_epi32(ap.add(i * t.lda).cast::<i32>().read_unaligned());
                for q in 0..NP {
                    acc[i][q] = _mm512_dpbusd_epi32(acc[i][q], av, wv[q]);
                }
            }
            ap = ap.add(4);
            wp = wp.add(64);
        }
        for q in 0..NP {
            let sums = _mm512_loadu_si512(t.w.add(q * t.wps + t.k4 * 64).cast());
            let off = _mm512_slli_epi32::<7>(sums);
            for i in 0..MR {
                acc[i][q] = _mm512_sub_epi32(acc[i][q], off);
            }
        }
        acc
    }
}

/// Epilogue from registers, masked to the valid columns.
///
/// # Safety
/// AVX-512F; `t` describes rows `< t.mr`, columns `< t.nc` of C, scales and bias.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // const-bounded index loops keep `acc` in registers
pub(crate) unsafe fn epilogue_512<const MR: usize, const NP: usize>(t: &TileI8, acc: &[[__m512i; NP]; MR]) {
    // SAFETY (whole function): the caller's contract; masked-off lanes are
    // never accessed, unmasked ones are columns < nc.
    unsafe {
        let mut mask = [0 as __mmask16; NP];
        let mut sw = [_mm512_setzero_ps(); NP];
        let mut bias = [_mm512_setzero_ps(); NP];
        for q in 0..NP {
            let col = q * NR_I8;
            if col >= t.nc {
                break;
            }
            let nv = t.nc - col;
            mask[q] = if nv >= 16 { 0xffff } else { ((1u32 << nv) - 1) as u16 };
            sw[q] = _mm512_maskz_loadu_ps(mask[q], t.sw.add(col));
            if !t.bias.is_null() {
                bias[q] = _mm512_maskz_loadu_ps(mask[q], t.bias.add(col));
            }
        }
        for i in 0..MR {
            if i >= t.mr {
                break;
            }
            let sa = _mm512_set1_ps(*t.sa.add(i));
            let crow = t.c.add(i * t.ldc);
            for q in 0..NP {
                if mask[q] == 0 {
                    break;
                }
                let mut f = _mm512_mul_ps(_mm512_mul_ps(_mm512_cvtepi32_ps(acc[i][q]), sa), sw[q]);
                if !t.bias.is_null() {
                    f = _mm512_add_ps(f, bias[q]);
                }
                let dst = crow.add(q * NR_I8);
                if t.accumulate {
                    f = _mm512_add_ps(_mm512_maskz_loadu_ps(mask[q], dst), f);
                }
                _mm512_mask_storeu_ps(dst, mask[q], f);
            }
        }
    }
}
