//! The AVX-512F pre-processing kernels: the AVX2 kernels' operations on 16
//! lanes (comparisons give masks), so the portable bits. Installed by
//! `fill_avx512` (sets that require AVX-512F on top of the AVX2 set). This
//! build machine may lack AVX-512: the conformance suite reports them as
//! not run there.

use super::bucket::count_buckets_split;
use super::geometry::{Aligner, Bin, OUTSIDE_FOV, OUTSIDE_GRID};
use super::portable;
use super::{BinTables, Points, PointsMut, Staging};
use core::arch::x86_64::*;

/// Entry: [`portable::align_points`].
pub(super) fn align_points(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    // SAFETY: installed only in the tables of sets that require AVX-512F
    // and POPCNT, handed out only where the CPU runs the set.
    unsafe { align_points_avx512(a, points, staging) }
}

/// Entry: [`portable::bins_to_xyz`].
pub(super) fn bins_to_xyz(t: &BinTables<'_>, bins: &[Bin], out: PointsMut<'_>) {
    let PointsMut { x, y, z, power } = out;
    // SAFETY: as in `align_points`.
    let done = unsafe { bins_to_xyz_avx512(t, bins, x, y, z, power) };
    let rest = PointsMut { x: &mut x[done..], y: &mut y[done..], z: &mut z[done..], power: &mut power[done..] };
    portable::bins_to_xyz(t, bins.get(done..).unwrap_or_default(), rest);
}

/// [`portable::align_points`] on 16 lanes with AVX-512F: the same kernel
/// ([`Consts::key`], the same IEEE operations in the same order), the
/// inside lanes left-packed with `vpcompressd` into registers.
///
/// # Safety
/// The CPU must support AVX-512F and POPCNT.
#[target_feature(enable = "avx512f,popcnt")]
unsafe fn align_points_avx512(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    let Points { x, y, z, power: p } = points;
    let Staging { bins: out, split, counts, spare } = staging;
    let n = out.len().min(x.len()).min(y.len()).min(z.len()).min(p.len());
    let (x, y, z, p) = (&x[..n], &y[..n], &z[..n], &p[..n]);
    let c = Consts::new(a);
    let (xc, xr) = x.as_chunks::<16>();
    let (yc, _) = y.as_chunks::<16>();
    let (zc, _) = z.as_chunks::<16>();
    let (pc, _) = p.as_chunks::<16>();
    // Bin i of the 16 packed keys / powers -> (key, power) pairs in order.
    let lo_idx = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi_idx = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let (mut fov_out, mut grid_out) = (0usize, 0usize);
    let mut w = 0usize;
    for (((xv, yv), zv), pv) in xc.iter().zip(yc).zip(zc).zip(pc) {
        // SAFETY: each input chunk is 16 contiguous f32 (unaligned 64-byte loads).
        let (xv, yv, zv, pw) = unsafe {
            (
                _mm512_loadu_ps(xv.as_ptr()),
                _mm512_loadu_ps(yv.as_ptr()),
                _mm512_loadu_ps(zv.as_ptr()),
                _mm512_loadu_si512(pv.as_ptr().cast()),
            )
        };
        let k = c.key(xv, yv, zv);
        let is_fov = _mm512_cmpeq_epi32_mask(k, c.outside_fov);
        let is_grid = _mm512_cmpeq_epi32_mask(k, c.outside_grid);
        fov_out += is_fov.count_ones() as usize;
        grid_out += is_grid.count_ones() as usize;
        let inside = !(is_fov | is_grid);
        let (kp, pp) = (_mm512_maskz_compress_epi32(inside, k), _mm512_maskz_compress_epi32(inside, pw));
        // SAFETY: w never exceeds the number of points before this chunk and
        // the chunk ends at or before n <= out.len(), so out[w..w + 16] is in
        // bounds (128 bytes, unaligned stores). Lanes past the popcount are
        // overwritten later or lie beyond the returned count.
        unsafe {
            let dst = out.as_mut_ptr().add(w).cast::<__m512i>();
            _mm512_storeu_si512(dst, _mm512_permutex2var_epi32(kp, lo_idx, pp));
            _mm512_storeu_si512(dst.add(1), _mm512_permutex2var_epi32(kp, hi_idx, pp));
        }
        w += inside.count_ones() as usize;
    }
    let mut dropped = [fov_out, grid_out];
    let done = n - xr.len();
    // Bucket counts of the kept points (the tail counts its own).
    count_buckets_split(split, &out[..w], counts, spare);
    let rest = Points { x: &x[done..], y: &y[done..], z: &z[done..], power: &p[done..] };
    let (kept, d) = portable::align_points_into(a, rest, &mut out[w..], split, counts);
    dropped[0] += d[0];
    dropped[1] += d[1];
    (w + kept, dropped)
}

/// [`portable::bins_to_xyz`] on 16 bins at a time (the exact multiply-high
/// division of `DivU32` on 64-bit lanes, table gathers, the same f32
/// products); returns how many bins it did (whole vectors; 0 when A = 1),
/// the caller does the rest. Indices are clamped to the tables, so any
/// input stays in bounds.
///
/// # Safety
/// The CPU must support AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn bins_to_xyz_avx512(
    t: &BinTables<'_>,
    bins: &[Bin],
    xs: &mut [f32],
    ys: &mut [f32],
    zs: &mut [f32],
    ps: &mut [f32],
) -> usize {
    let (d, m) = (t.div_a.divisor(), t.div_a.multiplier());
    let (rows, az) = (t.r_cos_el.len().min(t.r_sin_el.len()), t.cos_az.len().min(t.sin_az.len()));
    if d < 2 || rows == 0 || az == 0 || rows > i32::MAX as usize || az > i32::MAX as usize {
        return 0;
    }
    let n = bins.len().min(xs.len()).min(ys.len()).min(zs.len()).min(ps.len());
    let (chunks, _) = bins[..n].as_chunks::<16>();
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let (m_lo, m_hi) = (_mm512_set1_epi64((m & 0xffff_ffff) as i64), _mm512_set1_epi64((m >> 32) as i64));
    let dv = _mm512_set1_epi32(d as i32);
    let (row_max, az_max) = (_mm512_set1_epi32(rows as i32 - 1), _mm512_set1_epi32(az as i32 - 1));
    // floor(n / d) = (M n) >> 64 on the 64-bit lanes holding n in their
    // low half: M n = m_hi n 2^32 + m_lo n, and m_hi n + (m_lo n >> 32)
    // < 2^64, so ((m_lo n >> 32) + m_hi n) >> 32 is exact.
    let div = |v: __m512i| {
        let lo = _mm512_srli_epi64::<32>(_mm512_mul_epu32(v, m_lo));
        _mm512_srli_epi64::<32>(_mm512_add_epi64(lo, _mm512_mul_epu32(v, m_hi)))
    };
    for (i, c) in chunks.iter().enumerate() {
        // SAFETY: `c` is 16 contiguous bins = two 64-byte vectors
        // (unaligned loads).
        let (v0, v1) = unsafe {
            let p = c.as_ptr().cast::<__m512i>();
            (_mm512_loadu_si512(p), _mm512_loadu_si512(p.add(1)))
        };
        let flat = _mm512_permutex2var_epi32(v0, even, v1);
        let power = _mm512_permutex2var_epi32(v0, odd, v1);
        // Quotients of the even lanes in the low halves, of the odd lanes
        // (shifted down first) moved up into the high halves.
        let q_even = div(flat);
        let q_odd = div(_mm512_srli_epi64::<32>(flat));
        let q = _mm512_mask_blend_epi32(0xaaaa, q_even, _mm512_slli_epi64::<32>(q_odd));
        let a = _mm512_sub_epi32(flat, _mm512_mullo_epi32(q, dv));
        let (q, a) = (_mm512_min_epu32(q, row_max), _mm512_min_epu32(a, az_max));
        let j = i * 16;
        // SAFETY: q < rows and a < az after the clamps, so every gathered
        // 4-byte lane lies inside its table; j + 16 <= n, the length of
        // all four outputs (unaligned 64-byte stores).
        unsafe {
            let rc = _mm512_i32gather_ps::<4>(q, t.r_cos_el.as_ptr());
            let rs = _mm512_i32gather_ps::<4>(q, t.r_sin_el.as_ptr());
            let ca = _mm512_i32gather_ps::<4>(a, t.cos_az.as_ptr());
            let sa = _mm512_i32gather_ps::<4>(a, t.sin_az.as_ptr());
            _mm512_storeu_ps(xs.as_mut_ptr().add(j), _mm512_mul_ps(rc, ca));
            _mm512_storeu_ps(ys.as_mut_ptr().add(j), _mm512_mul_ps(rc, sa));
            _mm512_storeu_ps(zs.as_mut_ptr().add(j), rs);
            _mm512_storeu_si512(ps.as_mut_ptr().add(j).cast(), power);
        }
    }
    chunks.len() * 16
}

/// The alignment kernel on 16 points at a time with AVX-512F: the
/// operations of the AVX2 kernel's `Consts::key` one for one (comparisons give masks
/// instead of lane masks), so the same bits.
struct Consts {
    m: [[__m512; 4]; 3],
    min: [__m512d; 3],
    extent: [__m512d; 3],
    dims: [__m512d; 3],
    dim_y: __m512i,
    dim_z: __m512i,
    r2_min: __m512,
    r2_max: __m512,
    tan_az_min: __m512,
    tan_az_max: __m512,
    lo2_coef: __m512,
    hi2_coef: __m512,
    el_min_below: bool,
    el_max_above: bool,
    outside_fov: __m512i,
    outside_grid: __m512i,
}

impl Consts {
    #[target_feature(enable = "avx512f")]
    fn new(a: &Aligner) -> Consts {
        let s = |v: f32| _mm512_set1_ps(v);
        let (g, f) = (&a.grid, &a.fov);
        Consts {
            m: a.m.map(|row| row.map(s)),
            min: g.min.map(|v| _mm512_set1_pd(v as f64)),
            extent: core::array::from_fn(|i| _mm512_set1_pd(g.max[i] as f64 - g.min[i] as f64)),
            dims: g.dims.map(|d| _mm512_set1_pd(d as f64)),
            dim_y: _mm512_set1_epi32(g.dims[1] as i32),
            dim_z: _mm512_set1_epi32(g.dims[2] as i32),
            r2_min: s(f.r2_min),
            r2_max: s(f.r2_max),
            tan_az_min: s(f.tan_az_min),
            tan_az_max: s(f.tan_az_max),
            // tan * tan, the first product of `lo2` / `hi2` (a constant).
            lo2_coef: s(f.tan_el_min * f.tan_el_min),
            hi2_coef: s(f.tan_el_max * f.tan_el_max),
            el_min_below: f.el_min_below,
            el_max_above: f.el_max_above,
            outside_fov: _mm512_set1_epi32(OUTSIDE_FOV as i32),
            outside_grid: _mm512_set1_epi32(OUTSIDE_GRID as i32),
        }
    }

    /// Keys of 16 points (same results as `Aligner::key` lane by lane).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn key(&self, x: __m512, y: __m512, z: __m512) -> __m512i {
        let (add, mul) = (_mm512_add_ps, _mm512_mul_ps);
        // Transform::apply: ((m0 x + m1 y) + m2 z) + m3.
        let q: [__m512; 3] = core::array::from_fn(|i| {
            let m = &self.m[i];
            add(add(add(mul(m[0], x), mul(m[1], y)), mul(m[2], z)), m[3])
        });
        // CartesianGrid::key_or: v = ((q - min) * dims) / extent in f64
        // (8 lanes per half); ok = v >= 0 & v < dims.
        let mut ok: __mmask16 = 0xffff;
        let mut idx = [_mm512_setzero_si512(); 3];
        for i in 0..3 {
            let half = |w: __m256| {
                let t = _mm512_mul_pd(_mm512_sub_pd(_mm512_cvtps_pd(w), self.min[i]), self.dims[i]);
                let v = _mm512_div_pd(t, self.extent[i]);
                let inside = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(v, _mm512_setzero_pd())
                    & _mm512_cmp_pd_mask::<_CMP_LT_OQ>(v, self.dims[i]);
                // In range (the only lanes kept) truncation equals `v as i32`.
                (inside, _mm512_cvttpd_epi32(v))
            };
            let lo = half(_mm512_castps512_ps256(q[i]));
            let hi = half(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(q[i]))));
            ok &= lo.0 as __mmask16 | (hi.0 as __mmask16) << 8;
            idx[i] = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo.1), hi.1);
        }
        let key = _mm512_add_epi32(
            _mm512_mullo_epi32(_mm512_add_epi32(_mm512_mullo_epi32(idx[0], self.dim_y), idx[1]), self.dim_z),
            idx[2],
        );
        // Fov::contains.
        let [x, y, z] = q;
        let rho2 = add(mul(x, x), mul(y, y));
        let r2 = add(rho2, mul(z, z));
        let z2 = mul(z, z);
        let zero = _mm512_setzero_ps();
        let range_ok = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(r2, self.r2_min)
            & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(r2, self.r2_max)
            & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, zero);
        let az_ok = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, mul(self.tan_az_min, x))
            & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, mul(self.tan_az_max, x));
        let lo2 = mul(self.lo2_coef, rho2);
        let z_up = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, zero);
        let lo_ok = if self.el_min_below {
            z_up | _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z2, lo2)
        } else {
            z_up & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z2, lo2)
        };
        let hi2 = mul(self.hi2_coef, rho2);
        let z_down = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, zero);
        let hi_ok = if self.el_max_above {
            z_down | _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z2, hi2)
        } else {
            z_down & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z2, hi2)
        };
        let inside = range_ok & az_ok & lo_ok & hi_ok;
        let key = _mm512_mask_blend_epi32(ok, self.outside_grid, key);
        _mm512_mask_blend_epi32(inside, self.outside_fov, key)
    }
}
