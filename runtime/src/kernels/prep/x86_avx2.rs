//! The AVX2 (+ POPCNT) pre-processing kernels: the [`portable`] kernels'
//! operations on 8 lanes, in the same order, so the same bits. Installed by
//! `fill_avx2` (sets that require AVX2, FMA, F16C and POPCNT).

use super::bucket::count_buckets_split;
use super::geometry::{Aligner, OUTSIDE_FOV, OUTSIDE_GRID};
use super::portable::{self, BAD_BITS};
use super::{Points, Staging};
use core::arch::x86_64::*;

/// Entry: [`portable::collect_candidates`].
pub(super) fn collect_candidates(
    chunk: &[f32],
    base: usize,
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
) -> (Option<usize>, bool) {
    // SAFETY: installed only in the tables of sets that require AVX2 and
    // POPCNT, handed out only where the CPU runs the set.
    unsafe { collect_candidates_avx2(chunk, base, est, flats, powers) }
}

/// Entry: [`portable::align_points`].
pub(super) fn align_points(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { align_points_avx2(a, points, staging) }
}

/// Entry: [`portable::align_keys`].
pub(super) fn align_keys(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { align_keys_avx2(a, x, y, z, out) }
}

/// Entry: [`portable::intensity`].
pub(super) fn intensity(power: &[f32], ln_lo: f32, ln_hi: f32, ic: &mut [f32]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { intensity_avx2(power, ln_lo, ln_hi, ic) }
}

/// Entry: [`portable::mark_detections`].
pub(super) fn mark_detections(
    keys: &[u32],
    detections: &[u32],
    bits: &mut [u64],
    rank: &mut [u32],
    rpc: &mut [f32],
) -> usize {
    // SAFETY: as in `collect_candidates`.
    unsafe { mark_detections_popcnt(keys, detections, bits, rank, rpc) }
}

/// Byte lists of the set bits of every 8-bit mask, ascending (left-pack
/// permutations for [`collect_candidates_avx2`]).
pub(super) static PACK: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut m = 0;
    while m < 256 {
        let (mut v, mut k, mut i) = (0u64, 0, 0);
        while i < 8 {
            if m & (1 << i) != 0 {
                v |= (i as u64) << (8 * k);
                k += 1;
            }
            i += 1;
        }
        t[m] = v;
        m += 1;
    }
    t
};

/// Prefetch distances of the streaming pass into L1 and L2, bytes
/// (measured on the bench machine: 2 KiB and 16 KiB beat one distance).
const PREFETCH_L1: usize = 2048;
const PREFETCH_L2: usize = 16384;

/// [`portable::collect_candidates`] with AVX2: blocks of 32 bins are compared as
/// integers; every 8-lane group of a block with a candidate is left-packed
/// with a table permutation and stored whole, advancing by its popcount, so
/// there is no branch per candidate; the cube is prefetched ahead.
#[target_feature(enable = "avx2,popcnt")]
unsafe fn collect_candidates_avx2(
    chunk: &[f32],
    base: usize,
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
) -> (Option<usize>, bool) {
    use core::arch::x86_64::*;
    const BLOCK: usize = 32;
    let cap = flats.len().min(powers.len());
    // v >= est  <=>  v > est - 1 (1 <= est < BAD_BITS, so no overflow).
    let thr = _mm256_set1_epi32(est as i32 - 1);
    let mut smax = _mm256_set1_epi32(i32::MIN);
    let mut umax = _mm256_setzero_si256();
    let mut count = 0usize;
    let (blocks, tail) = chunk.as_chunks::<BLOCK>();
    for (b, block) in blocks.iter().enumerate() {
        let p = block.as_ptr().cast::<__m256i>();
        // Prefetch hint only (never faults, even past the end of the slice).
        _mm_prefetch::<_MM_HINT_T0>(p.cast::<i8>().wrapping_add(PREFETCH_L1));
        _mm_prefetch::<_MM_HINT_T0>(p.cast::<i8>().wrapping_add(PREFETCH_L1 + 64));
        _mm_prefetch::<_MM_HINT_T1>(p.cast::<i8>().wrapping_add(PREFETCH_L2));
        _mm_prefetch::<_MM_HINT_T1>(p.cast::<i8>().wrapping_add(PREFETCH_L2 + 64));
        // SAFETY: `block` is 32 contiguous f32 = four 32-byte vectors, read
        // with unaligned loads; every bit pattern is a valid integer lane.
        let v = unsafe {
            [
                _mm256_loadu_si256(p),
                _mm256_loadu_si256(p.add(1)),
                _mm256_loadu_si256(p.add(2)),
                _mm256_loadu_si256(p.add(3)),
            ]
        };
        smax = _mm256_max_epi32(smax, _mm256_max_epi32(_mm256_max_epi32(v[0], v[1]), _mm256_max_epi32(v[2], v[3])));
        umax = _mm256_max_epu32(umax, _mm256_max_epu32(_mm256_max_epu32(v[0], v[1]), _mm256_max_epu32(v[2], v[3])));
        let m = v.map(|x| _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpgt_epi32(x, thr))) as usize);
        if count + BLOCK > cap {
            // Too close to the end for whole-vector stores: the exact path runs.
            return (None, false);
        }
        // Flat indices fit u32 (bins < 2^32); lanes hold them as wrapping i32.
        let start = (base + b * BLOCK) as u32;
        for g in 0..4 {
            let perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(PACK[m[g]] as i64));
            let vals = _mm256_permutevar8x32_epi32(v[g], perm);
            let idx = _mm256_add_epi32(_mm256_set1_epi32(start.wrapping_add(8 * g as u32) as i32), perm);
            // SAFETY: count + 8 <= count + 32 <= cap, the length of both
            // slices; unaligned 32-byte stores. Lanes past the popcount are
            // overwritten by the next group or lie beyond the final count.
            unsafe {
                _mm256_storeu_si256(powers.as_mut_ptr().add(count).cast::<__m256i>(), vals);
                _mm256_storeu_si256(flats.as_mut_ptr().add(count).cast::<__m256i>(), idx);
            }
            count += m[g].count_ones() as usize;
        }
    }
    // NaN / +inf: signed max >= 0x7f80_0000; negative non-zero: unsigned max > 0x8000_0000.
    let pos_bad = _mm256_cmpgt_epi32(smax, _mm256_set1_epi32(BAD_BITS as i32 - 1));
    let neg_bad = _mm256_cmpgt_epi32(_mm256_xor_si256(umax, _mm256_set1_epi32(i32::MIN)), _mm256_setzero_si256());
    let bad = _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_or_si256(pos_bad, neg_bad))) != 0;
    let start = base + chunk.len() - tail.len();
    let (rest, tail_bad) = portable::collect_candidates(tail, start, est, &mut flats[count..], &mut powers[count..]);
    (rest.map(|r| count + r), bad | tail_bad)
}

/// [`portable::align_points`] on 8 lanes ([`Consts::key`]), the inside lanes
/// left-packed with a table permutation.
///
/// # Safety
/// The CPU must support AVX2 and POPCNT.
#[target_feature(enable = "avx2,popcnt")]
unsafe fn align_points_avx2(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    use core::arch::x86_64::*;
    let Points { x, y, z, power: p } = points;
    let Staging { bins: out, split, counts, spare } = staging;
    let n = out.len().min(x.len()).min(y.len()).min(z.len()).min(p.len());
    let (x, y, z, p) = (&x[..n], &y[..n], &z[..n], &p[..n]);
    let c = Consts::new(a);
    let (xc, xr) = x.as_chunks::<8>();
    let (yc, _) = y.as_chunks::<8>();
    let (zc, _) = z.as_chunks::<8>();
    let (pc, _) = p.as_chunks::<8>();
    let (mut fov_out, mut grid_out) = (_mm256_setzero_si256(), _mm256_setzero_si256());
    let mut w = 0usize;
    for (((xv, yv), zv), pv) in xc.iter().zip(yc).zip(zc).zip(pc) {
        // SAFETY: each input chunk is 8 contiguous f32 (unaligned 32-byte loads).
        let (xv, yv, zv, pw) = unsafe {
            (
                _mm256_loadu_ps(xv.as_ptr()),
                _mm256_loadu_ps(yv.as_ptr()),
                _mm256_loadu_ps(zv.as_ptr()),
                _mm256_loadu_si256(pv.as_ptr().cast()),
            )
        };
        let k = c.key(xv, yv, zv);
        let (is_fov, is_grid) = (_mm256_cmpeq_epi32(k, c.outside_fov), _mm256_cmpeq_epi32(k, c.outside_grid));
        fov_out = _mm256_sub_epi32(fov_out, is_fov);
        grid_out = _mm256_sub_epi32(grid_out, is_grid);
        let outside = _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_or_si256(is_fov, is_grid))) as usize;
        let inside = !outside & 0xff;
        // Left-pack the inside lanes, interleave (key, power), store 8 bins.
        let perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(PACK[inside] as i64));
        let (kp, pp) = (_mm256_permutevar8x32_epi32(k, perm), _mm256_permutevar8x32_epi32(pw, perm));
        let (lo, hi) = (_mm256_unpacklo_epi32(kp, pp), _mm256_unpackhi_epi32(kp, pp));
        // SAFETY: w never exceeds the number of points before this chunk and
        // the chunk ends at or before n <= out.len(), so out[w..w + 8] is in
        // bounds (64 bytes, unaligned stores). Lanes past the popcount are
        // overwritten later or lie beyond the returned count.
        unsafe {
            let dst = out.as_mut_ptr().add(w).cast::<__m256i>();
            _mm256_storeu_si256(dst, _mm256_permute2x128_si256::<0x20>(lo, hi));
            _mm256_storeu_si256(dst.add(1), _mm256_permute2x128_si256::<0x31>(lo, hi));
        }
        w += inside.count_ones() as usize;
    }
    let mut dropped = [sum_lanes(fov_out), sum_lanes(grid_out)];
    let done = n - xr.len();
    // Bucket counts of the kept points (the tail counts its own).
    count_buckets_split(split, &out[..w], counts, spare);
    let rest = Points { x: &x[done..], y: &y[done..], z: &z[done..], power: &p[done..] };
    let (kept, d) = portable::align_points_into(a, rest, &mut out[w..], split, counts);
    dropped[0] += d[0];
    dropped[1] += d[1];
    (w + kept, dropped)
}

/// [`portable::align_keys`] on 8 lanes.
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
unsafe fn align_keys_avx2(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    use core::arch::x86_64::*;
    let n = out.len().min(x.len()).min(y.len()).min(z.len());
    let (x, y, z, out) = (&x[..n], &y[..n], &z[..n], &mut out[..n]);
    let c = Consts::new(a);
    let (xc, xr) = x.as_chunks::<8>();
    let (yc, _) = y.as_chunks::<8>();
    let (zc, _) = z.as_chunks::<8>();
    let (oc, orest) = out.as_chunks_mut::<8>();
    for (((xv, yv), zv), ov) in xc.iter().zip(yc).zip(zc).zip(oc.iter_mut()) {
        // SAFETY: each chunk is 8 contiguous 4-byte lanes (unaligned 32-byte load / store).
        unsafe {
            let k = c.key(_mm256_loadu_ps(xv.as_ptr()), _mm256_loadu_ps(yv.as_ptr()), _mm256_loadu_ps(zv.as_ptr()));
            _mm256_storeu_si256(ov.as_mut_ptr().cast::<__m256i>(), k);
        }
    }
    let done = n - xr.len();
    for (i, o) in orest.iter_mut().enumerate() {
        let j = done + i;
        *o = a.key(x[j], y[j], z[j]);
    }
}

/// [`portable::intensity`] with AVX2: libm's `logf` on 8 lanes ([`ln`],
/// the same f32 operations in the same order), so the same bits; vectors
/// holding a zero, subnormal, negative or non-finite power (never the case
/// for kept sums, which are positive) go to the portable code.
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
unsafe fn intensity_avx2(power: &[f32], ln_lo: f32, ln_hi: f32, ic: &mut [f32]) {
    let n = power.len().min(ic.len());
    let (power, ic) = (&power[..n], &mut ic[..n]);
    let (pc, pr) = power.as_chunks::<8>();
    let (cc, cr) = ic.as_chunks_mut::<8>();
    let (lo, spread) = (_mm256_set1_ps(ln_lo), _mm256_set1_ps(ln_hi - ln_lo));
    for (pv, cv) in pc.iter().zip(cc.iter_mut()) {
        // SAFETY: each chunk is 8 contiguous f32 (unaligned 32-byte load).
        let x = unsafe { _mm256_loadu_ps(pv.as_ptr()) };
        match ln(x) {
            // SAFETY: 8 contiguous f32 (unaligned 32-byte store).
            Some(l) => unsafe { _mm256_storeu_ps(cv.as_mut_ptr(), _mm256_div_ps(_mm256_sub_ps(l, lo), spread)) },
            None => portable::intensity(pv, ln_lo, ln_hi, cv),
        }
    }
    portable::intensity(pr, ln_lo, ln_hi, cr);
}

/// [`portable::mark_detections`] compiled with the POPCNT instruction.
///
/// # Safety
/// The CPU must support POPCNT.
#[target_feature(enable = "popcnt")]
unsafe fn mark_detections_popcnt(
    keys: &[u32],
    detections: &[u32],
    bits: &mut [u64],
    rank: &mut [u32],
    rpc: &mut [f32],
) -> usize {
    portable::mark_detections_inline(keys, detections, bits, rank, rpc)
}

/// The alignment kernel on 8 points at a time: the operations of
/// [`Aligner::key`] (`Transform::apply`, `CartesianGrid::key_or`,
/// `Fov::contains`) one for one, in the same order, so the same bits.
struct Consts {
    m: [[__m256; 4]; 3],
    min: [__m256d; 3],
    extent: [__m256d; 3],
    dims: [__m256d; 3],
    dims_i: [__m256i; 3],
    dim_y: __m256i,
    dim_z: __m256i,
    r2_min: __m256,
    r2_max: __m256,
    tan_az_min: __m256,
    tan_az_max: __m256,
    tan_el_min: __m256,
    tan_el_max: __m256,
    el_min_below: bool,
    el_max_above: bool,
    outside_fov: __m256i,
    outside_grid: __m256i,
}

impl Consts {
    #[target_feature(enable = "avx2")]
    fn new(a: &Aligner) -> Consts {
        let s = |v: f32| _mm256_set1_ps(v);
        let (g, f) = (&a.grid, &a.fov);
        Consts {
            m: a.m.map(|row| row.map(s)),
            min: g.min.map(|v| _mm256_set1_pd(v as f64)),
            extent: core::array::from_fn(|i| _mm256_set1_pd(g.max[i] as f64 - g.min[i] as f64)),
            dims: g.dims.map(|d| _mm256_set1_pd(d as f64)),
            dims_i: g.dims.map(|d| _mm256_set1_epi32(d as i32)),
            dim_y: _mm256_set1_epi32(g.dims[1] as i32),
            dim_z: _mm256_set1_epi32(g.dims[2] as i32),
            r2_min: s(f.r2_min),
            r2_max: s(f.r2_max),
            tan_az_min: s(f.tan_az_min),
            tan_az_max: s(f.tan_az_max),
            tan_el_min: s(f.tan_el_min),
            tan_el_max: s(f.tan_el_max),
            el_min_below: f.el_min_below,
            el_max_above: f.el_max_above,
            outside_fov: _mm256_set1_epi32(OUTSIDE_FOV as i32),
            outside_grid: _mm256_set1_epi32(OUTSIDE_GRID as i32),
        }
    }

    /// Keys of 8 points (same results as `Aligner::key` lane by lane).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn key(&self, x: __m256, y: __m256, z: __m256) -> __m256i {
        let (add, mul) = (_mm256_add_ps, _mm256_mul_ps);
        // Transform::apply: ((m0 x + m1 y) + m2 z) + m3.
        let q: [__m256; 3] = core::array::from_fn(|i| {
            let m = &self.m[i];
            add(add(add(mul(m[0], x), mul(m[1], y)), mul(m[2], z)), m[3])
        });
        // CartesianGrid::key_or: v = ((q - min) * dims) / extent in f64
        // (4 lanes per half); ok = v >= 0 & v < dims, tested as
        // 0 <= floor(v) < dims on the i32 lanes: the same for every v
        // (NaN and |v| >= 2^31 convert to i32::MIN, outside), and in
        // range floor(v) is `v as i32`.
        let mut ok = _mm256_set1_epi32(-1);
        let mut idx = [_mm256_setzero_si256(); 3];
        for i in 0..3 {
            let floor = |w: __m128| {
                let t = _mm256_mul_pd(_mm256_sub_pd(_mm256_cvtps_pd(w), self.min[i]), self.dims[i]);
                _mm256_cvttpd_epi32(_mm256_floor_pd(_mm256_div_pd(t, self.extent[i])))
            };
            let (lo, hi) = (_mm256_castps256_ps128(q[i]), _mm256_extractf128_ps::<1>(q[i]));
            let v = _mm256_set_m128i(floor(hi), floor(lo));
            let inside =
                _mm256_and_si256(_mm256_cmpgt_epi32(v, _mm256_set1_epi32(-1)), _mm256_cmpgt_epi32(self.dims_i[i], v));
            ok = _mm256_and_si256(ok, inside);
            idx[i] = v;
        }
        let key = _mm256_add_epi32(
            _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(idx[0], self.dim_y), idx[1]), self.dim_z),
            idx[2],
        );
        let key = _mm256_castps_si256(_mm256_blendv_ps(
            _mm256_castsi256_ps(self.outside_grid),
            _mm256_castsi256_ps(key),
            _mm256_castsi256_ps(ok),
        ));
        // Fov::contains.
        let [x, y, z] = q;
        let rho2 = add(mul(x, x), mul(y, y));
        let r2 = add(rho2, mul(z, z));
        let z2 = mul(z, z);
        let zero = _mm256_setzero_ps();
        let and = _mm256_and_ps;
        let or = _mm256_or_ps;
        let range_ok = and(
            and(_mm256_cmp_ps::<_CMP_GE_OQ>(r2, self.r2_min), _mm256_cmp_ps::<_CMP_LE_OQ>(r2, self.r2_max)),
            _mm256_cmp_ps::<_CMP_GT_OQ>(x, zero),
        );
        let az_ok = and(
            _mm256_cmp_ps::<_CMP_GE_OQ>(y, mul(self.tan_az_min, x)),
            _mm256_cmp_ps::<_CMP_LE_OQ>(y, mul(self.tan_az_max, x)),
        );
        let lo2 = mul(mul(self.tan_el_min, self.tan_el_min), rho2);
        let z_up = _mm256_cmp_ps::<_CMP_GE_OQ>(z, zero);
        let lo_ok = if self.el_min_below {
            or(z_up, _mm256_cmp_ps::<_CMP_LE_OQ>(z2, lo2))
        } else {
            and(z_up, _mm256_cmp_ps::<_CMP_GE_OQ>(z2, lo2))
        };
        let hi2 = mul(mul(self.tan_el_max, self.tan_el_max), rho2);
        let z_down = _mm256_cmp_ps::<_CMP_LE_OQ>(z, zero);
        let hi_ok = if self.el_max_above {
            or(z_down, _mm256_cmp_ps::<_CMP_LE_OQ>(z2, hi2))
        } else {
            and(z_down, _mm256_cmp_ps::<_CMP_GE_OQ>(z2, hi2))
        };
        let inside = and(and(range_ok, az_ok), and(lo_ok, hi_ok));
        _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(self.outside_fov), _mm256_castsi256_ps(key), inside))
    }
}

/// libm's `logf` (FreeBSD `e_logf.c`) on 8 lanes, the same f32
/// operations in the same order, for normal positive finite inputs
/// (`None` when a lane is not: zero, subnormal, negative, inf or NaN).
/// `x = 1` needs no special case: the general formula gives `+0.0` too.
#[inline]
#[target_feature(enable = "avx2")]
fn ln(x: __m256) -> Option<__m256> {
    // libm's constants, by their bits.
    const LN2_HI: f32 = f32::from_bits(0x3f31_7180);
    const LN2_LO: f32 = f32::from_bits(0x3717_f7d1);
    const LG1: f32 = f32::from_bits(0x3f2a_aaaa);
    const LG2: f32 = f32::from_bits(0x3ecc_ce13);
    const LG3: f32 = f32::from_bits(0x3e91_e9ee);
    const LG4: f32 = f32::from_bits(0x3e78_9e26);
    let s = _mm256_set1_ps;
    let (add, sub, mul) = (_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps);
    let ix = _mm256_castps_si256(x);
    // Normal: 0x0080_0000 <= bits < 0x7f80_0000 (as i32; negatives fail).
    let normal = _mm256_and_si256(
        _mm256_cmpgt_epi32(ix, _mm256_set1_epi32(0x007f_ffff)),
        _mm256_cmpgt_epi32(_mm256_set1_epi32(0x7f80_0000), ix),
    );
    if _mm256_movemask_ps(_mm256_castsi256_ps(normal)) != 0xff {
        return None;
    }
    // Reduce x into [sqrt(2)/2, sqrt(2)].
    let ix = _mm256_add_epi32(ix, _mm256_set1_epi32(0x3f80_0000 - 0x3f35_04f3));
    let k = _mm256_sub_epi32(_mm256_srli_epi32::<23>(ix), _mm256_set1_epi32(0x7f));
    let ix = _mm256_add_epi32(_mm256_and_si256(ix, _mm256_set1_epi32(0x007f_ffff)), _mm256_set1_epi32(0x3f35_04f3));
    let x = _mm256_castsi256_ps(ix);
    let f = sub(x, s(1.0));
    let sv = _mm256_div_ps(f, add(s(2.0), f));
    let z = mul(sv, sv);
    let w = mul(z, z);
    let t1 = mul(w, add(s(LG2), mul(w, s(LG4))));
    let t2 = mul(z, add(s(LG1), mul(w, s(LG3))));
    let r = add(t2, t1);
    let hfsq = mul(mul(s(0.5), f), f);
    let dk = _mm256_cvtepi32_ps(k);
    // s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI, left to right.
    let acc = add(mul(sv, add(hfsq, r)), mul(dk, s(LN2_LO)));
    Some(add(add(sub(acc, hfsq), f), mul(dk, s(LN2_HI))))
}

/// Sum of the 8 lanes (counts).
#[target_feature(enable = "avx2")]
fn sum_lanes(v: __m256i) -> usize {
    let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
    _mm_cvtsi128_si32(s) as u32 as usize
}
