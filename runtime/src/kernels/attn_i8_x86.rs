//! x86_64 kernels of the int8 attention core (`attn_i8.rs`): AVX-512 VNNI
//! (`vpdpbusd`; the query stored as `q + 128`, minus the key correction) and AVX2
//! (`vpmaddubsw` with the sign trick: `|q|, |k|, p, |v| <= 127`, so no pair
//! sum saturates). Bit-exact with the generic path (tests in `attn_i8.rs`).
//!
//! # Safety (every function)
//! The CPU must have the enabled features; the slices have the padded
//! lengths of `attn_i8.rs` (`qq`: `4 d4` bytes, `kp`: `scores.len() 4 d4`
//! bytes, `corr` and `codes`: `scores.len()`, `vp`: `lp 16 v16` bytes,
//! `acc`: `16 v16`; `scores.len()` and `lp` multiples of 16).

use super::attn_i8_pack::{ChannelInv, PackedKv};
use super::attn_i8_weight::{floor, POLY, T_MIN};
use super::int8_quant::{row_q, RowQ};
use core::arch::x86_64::*;

/// Step 3 for head width 16 in registers: `u = (q qk_scale) ks` quantized
/// per row into `qq` (as `q + 128` when `offset`, VNNI's unsigned operand)
/// with one 16-byte store (the scores kernel's loads then forward from it;
/// writing `u` or `qq` piecewise and reloading it stalled on the store
/// buffer). Returns `qs` (0 for a zero row, NaN for a non-finite one, `qq`
/// then unused). Same bits as `int8::quantize_row`.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(crate) unsafe fn query16_avx512(q: &[f32], qk_scale: f32, ks: &[f32], qq: &mut [i8], offset: bool) -> f32 {
    debug_assert!(q.len() >= 16 && ks.len() >= 16 && qq.len() >= 16);
    // SAFETY: 16 floats of `q` and `ks`, 16 bytes of `qq` (the contract).
    unsafe {
        let u = _mm512_mul_ps(
            _mm512_mul_ps(_mm512_loadu_ps(q.as_ptr()), _mm512_set1_ps(qk_scale)),
            _mm512_loadu_ps(ks.as_ptr()),
        );
        let bits = _mm512_and_si512(_mm512_castps_si512(u), _mm512_set1_epi32(0x7fff_ffff));
        let (scale, inv) = match row_q(_mm512_reduce_max_epu32(bits)) {
            RowQ::Zero => (0.0, 0.0),
            RowQ::NonFinite => return f32::NAN,
            RowQ::Scaled { scale, inv } => (scale, inv),
        };
        let v = _mm512_mul_ps(u, _mm512_set1_ps(inv));
        let v = _mm512_min_ps(_mm512_max_ps(v, _mm512_set1_ps(-127.0)), _mm512_set1_ps(127.0));
        let off = _mm_set1_epi8(if offset { i8::MIN } else { 0 });
        let b = _mm_xor_si128(_mm512_cvtsepi32_epi8(_mm512_cvtps_epi32(v)), off);
        _mm_storeu_si128(qq.as_mut_ptr().cast(), b);
        scale
    }
}

/// The scores of all keys (`scores.len()`, a multiple of 16) and their
/// maximum over the first `full` keys.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(crate) unsafe fn scores_avx512(
    qq: &[i8],
    kp: &[i8],
    corr: &[i32],
    d4: usize,
    scores: &mut [i32],
    full: usize,
) -> i32 {
    debug_assert!(qq.len() >= 4 * d4 && kp.len() >= scores.len() * 4 * d4 && corr.len() >= scores.len());
    let nb = scores.len() / 16;
    let q4 = qq.as_ptr() as *const i32;
    let mut vmax = _mm512_set1_epi32(i32::MIN);
    let kp = kp.as_ptr();
    // SAFETY (whole loop): block `kb` reads `kp[kb 64 d4 .. (kb + 1) 64 d4]`,
    // `corr` and `scores` at `16 kb .. 16 kb + 16`, all within the lengths above.
    unsafe {
        if d4 == 4 {
            // Head width 13..16: the four query words stay in registers.
            let q = [0, 1, 2, 3].map(|j| _mm512_set1_epi32(q4.add(j).read_unaligned()));
            for kb in 0..nb {
                let k = kp.add(kb * 256) as *const __m512i;
                let mut a = _mm512_dpbusd_epi32(_mm512_setzero_si512(), q[0], _mm512_loadu_si512(k));
                a = _mm512_dpbusd_epi32(a, q[1], _mm512_loadu_si512(k.add(1)));
                a = _mm512_dpbusd_epi32(a, q[2], _mm512_loadu_si512(k.add(2)));
                a = _mm512_dpbusd_epi32(a, q[3], _mm512_loadu_si512(k.add(3)));
                let s = _mm512_sub_epi32(a, _mm512_loadu_si512(corr.as_ptr().add(16 * kb) as *const __m512i));
                _mm512_storeu_si512(scores.as_mut_ptr().add(16 * kb) as *mut __m512i, s);
                if 16 * kb < full {
                    vmax = _mm512_max_epi32(vmax, s);
                }
            }
        } else {
            for kb in 0..nb {
                let k = kp.add(kb * 64 * d4) as *const __m512i;
                let mut a = _mm512_setzero_si512();
                for j in 0..d4 {
                    let q = _mm512_set1_epi32(q4.add(j).read_unaligned());
                    a = _mm512_dpbusd_epi32(a, q, _mm512_loadu_si512(k.add(j)));
                }
                let s = _mm512_sub_epi32(a, _mm512_loadu_si512(corr.as_ptr().add(16 * kb) as *const __m512i));
                _mm512_storeu_si512(scores.as_mut_ptr().add(16 * kb) as *mut __m512i, s);
                if 16 * kb < full {
                    vmax = _mm512_max_epi32(vmax, s);
                }
            }
        }
    }
    _mm512_reduce_max_epi32(vmax)
}

/// 16 values of one row quantized with per-channel reciprocals `inv`
/// (`int8::q1` on each lane: multiply, clamp, round to nearest even).
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn quant16(x: __m512, inv: __m512) -> __m128i {
    let v = _mm512_mul_ps(x, inv);
    let v = _mm512_min_ps(_mm512_max_ps(v, _mm512_set1_ps(-127.0)), _mm512_set1_ps(127.0));
    _mm512_cvtsepi32_epi8(_mm512_cvtps_epi32(v))
}

/// The packing of `attn_i8::pack_kv` for head width 16: keys `k` and
/// values `v` (`len` rows, `ld` floats apart) quantized with the
/// reciprocals `inv.k`, `inv.v` (16 each) into `out.kp` (blocks of 16 keys
/// x 4 channel groups) and `out.vp` (groups of 4 keys x 16 channels). Same bytes
/// as the scalar packing for finite inputs (a non-finite channel makes the
/// whole output NaN anyway).
///
/// # Safety
/// AVX-512F/BW usable; `k`, `v` hold `len` rows of 16 floats `ld` apart,
/// `out.kp` and `out.vp` at least `ceil(len / 4) 64` bytes (zeroed by the
/// caller), `inv.k` and `inv.v` 16 floats.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn pack16_avx512(
    k: &[f32],
    v: &[f32],
    ld: usize,
    len: usize,
    inv: ChannelInv<'_>,
    out: PackedKv<'_>,
) {
    let (ChannelInv { k: kinv, v: vinv }, PackedKv { kp, vp }) = (inv, out);
    debug_assert!(
        kinv.len() >= 16 && vinv.len() >= 16 && kp.len() >= len.div_ceil(4) * 64 && vp.len() >= len.div_ceil(4) * 64
    );
    debug_assert!(len == 0 || (k.len() >= (len - 1) * ld + 16 && v.len() >= (len - 1) * ld + 16));
    // SAFETY (whole block): rows `i < len` of `k` and `v` (16 floats each);
    // key `i` writes 4 dwords at `((i / 16) 4 + jq) 64 + (i % 16) 4 < ceil(len
    // / 16) 256` (`kp` is `lp dp` bytes), key group `g` 64 bytes at `64 g`.
    unsafe {
        let (ki, vi) = (_mm512_loadu_ps(kinv.as_ptr()), _mm512_loadu_ps(vinv.as_ptr()));
        let kp = kp.as_mut_ptr();
        for i in 0..len {
            let b = quant16(_mm512_loadu_ps(k.as_ptr().add(i * ld)), ki);
            let base = kp.add((i / 16) * 256 + (i % 16) * 4).cast::<i32>();
            base.write_unaligned(_mm_extract_epi32::<0>(b));
            base.add(16).write_unaligned(_mm_extract_epi32::<1>(b));
            base.add(32).write_unaligned(_mm_extract_epi32::<2>(b));
            base.add(48).write_unaligned(_mm_extract_epi32::<3>(b));
        }
        let row = |i: usize| {
            if i < len {
                quant16(_mm512_loadu_ps(v.as_ptr().add(i * ld)), vi)
            } else {
                _mm_setzero_si128()
            }
        };
        for g in 0..len.div_ceil(4) {
            let (r0, r1, r2, r3) = (row(4 * g), row(4 * g + 1), row(4 * g + 2), row(4 * g + 3));
            // Byte transpose: channel c of the 4 keys at bytes 4 c .. 4 c + 4.
            let (a, b) = (_mm_unpacklo_epi8(r0, r1), _mm_unpacklo_epi8(r2, r3));
            let (c, d) = (_mm_unpackhi_epi8(r0, r1), _mm_unpackhi_epi8(r2, r3));
            let out = vp.as_mut_ptr().add(64 * g).cast::<__m128i>();
            _mm_storeu_si128(out, _mm_unpacklo_epi16(a, b));
            _mm_storeu_si128(out.add(1), _mm_unpackhi_epi16(a, b));
            _mm_storeu_si128(out.add(2), _mm_unpacklo_epi16(c, d));
            _mm_storeu_si128(out.add(3), _mm_unpackhi_epi16(c, d));
        }
    }
}

/// The 7-bit weights of the first `lp` scores (a multiple of 16) into
/// `codes`; returns their sum (`weight` in `attn_i8.rs`, 16 lanes).
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(crate) unsafe fn weights_avx512(scores: &[i32], c: f32, mx: i32, codes: &mut [i8], lp: usize) -> i32 {
    debug_assert!(scores.len() >= lp && codes.len() >= lp && lp.is_multiple_of(16));
    let (cv, lo) = (_mm512_set1_ps(c), _mm512_set1_ps(T_MIN));
    let (mxv, fl) = (_mm512_set1_epi32(mx), _mm512_set1_epi32(floor(mx)));
    let p = POLY.map(|x| _mm512_set1_ps(x));
    let mut z = _mm512_setzero_si512();
    for i in (0..lp).step_by(16) {
        // SAFETY: 16 scores and 16 codes at `i < lp`.
        unsafe {
            let s = _mm512_loadu_si512(scores.as_ptr().add(i) as *const __m512i);
            let e = _mm512_cvtepi32_ps(_mm512_sub_epi32(_mm512_max_epi32(s, fl), mxv));
            let t = _mm512_max_ps(_mm512_mul_ps(e, cv), lo);
            let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
            let f = _mm512_sub_ps(t, n);
            let y = _mm512_fmadd_ps(_mm512_fmadd_ps(_mm512_fmadd_ps(p[3], f, p[2]), f, p[1]), f, p[0]);
            // n in [-9, 0] and y in [89, 180]: y 2^n is exact, as in `weight`.
            let w = _mm512_cvtps_epi32(_mm512_scalef_ps(y, n));
            z = _mm512_add_epi32(z, w);
            _mm_storeu_si128(codes.as_mut_ptr().add(i) as *mut __m128i, _mm512_cvtepi32_epi8(w));
        }
    }
    _mm512_reduce_add_epi32(z)
}

/// `acc[j] = sum_key codes[key] vq[key][j]` over `lp` keys (a multiple of
/// 16) for `16 v16` channels.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(crate) unsafe fn values_avx512(codes: &[i8], vp: &[i8], lp: usize, v16: usize, acc: &mut [i32]) {
    debug_assert!(codes.len() >= lp && vp.len() >= lp * 16 * v16 && acc.len() >= 16 * v16);
    let w4 = codes.as_ptr() as *const i32;
    let vp = vp.as_ptr() as *const __m512i;
    for cb in 0..v16 {
        let mut a = [_mm512_setzero_si512(); 4];
        // SAFETY: key group `g < lp / 4` reads codes `4 g .. 4 g + 4` and
        // the 64-byte value block `g v16 + cb`; `acc` has `16 v16` lanes.
        unsafe {
            for g in (0..lp / 4).step_by(4) {
                for (u, a) in a.iter_mut().enumerate() {
                    let w = _mm512_set1_epi32(w4.add(g + u).read_unaligned());
                    *a = _mm512_dpbusd_epi32(*a, w, _mm512_loadu_si512(vp.add((g + u) * v16 + cb)));
                }
            }
            let s = _mm512_add_epi32(_mm512_add_epi32(a[0], a[1]), _mm512_add_epi32(a[2], a[3]));
            _mm512_storeu_si512(acc.as_mut_ptr().add(16 * cb) as *mut __m512i, s);
        }
    }
}

/// `maddubs(|a|, sign(b, a))` summed to i32 pairs: `sum a b` per 4 bytes
/// (exact for `|a|, |b| <= 127`).
#[inline]
#[target_feature(enable = "avx2")]
fn dot4_avx2(a: __m256i, b: __m256i, ones: __m256i) -> __m256i {
    _mm256_madd_epi16(_mm256_maddubs_epi16(_mm256_abs_epi8(a), _mm256_sign_epi8(b, a)), ones)
}

/// [`scores_avx512`] on AVX2 (no correction: the sign trick keeps `q` signed).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn scores_avx2(qq: &[i8], kp: &[i8], d4: usize, scores: &mut [i32], full: usize) -> i32 {
    debug_assert!(qq.len() >= 4 * d4 && kp.len() >= scores.len() * 4 * d4);
    let nb = scores.len() / 16;
    let q4 = qq.as_ptr() as *const i32;
    let ones = _mm256_set1_epi16(1);
    let mut vmax = _mm256_set1_epi32(i32::MIN);
    for kb in 0..nb {
        // SAFETY: as in `scores_avx512`, 32 bytes at a time.
        unsafe {
            let k = kp.as_ptr().add(kb * 64 * d4) as *const __m256i;
            let (mut lo, mut hi) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            for j in 0..d4 {
                let q = _mm256_set1_epi32(q4.add(j).read_unaligned());
                lo = _mm256_add_epi32(lo, dot4_avx2(q, _mm256_loadu_si256(k.add(2 * j)), ones));
                hi = _mm256_add_epi32(hi, dot4_avx2(q, _mm256_loadu_si256(k.add(2 * j + 1)), ones));
            }
            let out = scores.as_mut_ptr().add(16 * kb) as *mut __m256i;
            _mm256_storeu_si256(out, lo);
            _mm256_storeu_si256(out.add(1), hi);
            if 16 * kb < full {
                vmax = _mm256_max_epi32(vmax, _mm256_max_epi32(lo, hi));
            }
        }
    }
    let mut lanes = [0i32; 8];
    // SAFETY: 8 lanes into an 8-lane array.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, vmax) };
    lanes.into_iter().fold(i32::MIN, i32::max)
}

/// 8 weights (`weight` in `attn_i8.rs`) of the scores `s`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn weights8_avx2(s: __m256i, cv: __m256, mx: (__m256i, __m256i), p: &[__m256; 4]) -> __m256i {
    let e = _mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_max_epi32(s, mx.1), mx.0));
    let t = _mm256_max_ps(_mm256_mul_ps(e, cv), _mm256_set1_ps(T_MIN));
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
    let f = _mm256_sub_ps(t, n);
    let y = _mm256_fmadd_ps(_mm256_fmadd_ps(_mm256_fmadd_ps(p[3], f, p[2]), f, p[1]), f, p[0]);
    // 2^n from its exponent bits (n an integer in [-9, 0]).
    let two_n =
        _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127))));
    _mm256_cvtps_epi32(_mm256_mul_ps(y, two_n))
}

/// [`weights_avx512`] on AVX2.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weights_avx2(scores: &[i32], c: f32, mx: i32, codes: &mut [i8], lp: usize) -> i32 {
    debug_assert!(scores.len() >= lp && codes.len() >= lp && lp.is_multiple_of(16));
    let (cv, m) = (_mm256_set1_ps(c), (_mm256_set1_epi32(mx), _mm256_set1_epi32(floor(mx))));
    let p = POLY.map(|x| _mm256_set1_ps(x));
    let mut z = _mm256_setzero_si256();
    for i in (0..lp).step_by(16) {
        // SAFETY: 16 scores and 16 codes at `i < lp`.
        unsafe {
            let sp = scores.as_ptr().add(i) as *const __m256i;
            let lo = weights8_avx2(_mm256_loadu_si256(sp), cv, m, &p);
            let hi = weights8_avx2(_mm256_loadu_si256(sp.add(1)), cv, m, &p);
            z = _mm256_add_epi32(z, _mm256_add_epi32(lo, hi));
            // 0..=127 fit i16 and i8: pack, then undo the per-lane interleave.
            let w16 = _mm256_permute4x64_epi64::<0xd8>(_mm256_packs_epi32(lo, hi));
            let w8 = _mm_packs_epi16(_mm256_castsi256_si128(w16), _mm256_extracti128_si256::<1>(w16));
            _mm_storeu_si128(codes.as_mut_ptr().add(i) as *mut __m128i, w8);
        }
    }
    let mut lanes = [0i32; 8];
    // SAFETY: 8 lanes into an 8-lane array.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, z) };
    lanes.into_iter().sum()
}

/// [`values_avx512`] on AVX2.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn values_avx2(codes: &[i8], vp: &[i8], lp: usize, v16: usize, acc: &mut [i32]) {
    debug_assert!(codes.len() >= lp && vp.len() >= lp * 16 * v16 && acc.len() >= 16 * v16);
    let w4 = codes.as_ptr() as *const i32;
    let ones = _mm256_set1_epi16(1);
    for cb in 0..v16 {
        let (mut lo, mut hi) = (_mm256_setzero_si256(), _mm256_setzero_si256());
        // SAFETY: as in `values_avx512`, 32 bytes at a time.
        unsafe {
            for g in 0..lp / 4 {
                let w = _mm256_set1_epi32(w4.add(g).read_unaligned());
                let v = vp.as_ptr().add((g * v16 + cb) * 64) as *const __m256i;
                // The weights are >= 0, so `maddubs(w, v)` needs no sign trick.
                lo = _mm256_add_epi32(lo, _mm256_madd_epi16(_mm256_maddubs_epi16(w, _mm256_loadu_si256(v)), ones));
                hi = _mm256_add_epi32(
                    hi,
                    _mm256_madd_epi16(_mm256_maddubs_epi16(w, _mm256_loadu_si256(v.add(1))), ones),
                );
            }
            let out = acc.as_mut_ptr().add(16 * cb) as *mut __m256i;
            _mm256_storeu_si256(out, lo);
            _mm256_storeu_si256(out.add(1), hi);
        }
    }
}
