//! The NEON (Advanced SIMD) pre-processing kernels: the [`portable`]
//! kernels' IEEE operations on 4 lanes (f32) and 2 lanes (f64), in the same
//! order and never fused (separate `fmul` / `fadd`), so the same bits.
//! Installed by `fill_neon`; every aarch64 CPU has NEON.

use super::bucket::count_buckets_split;
use super::geometry::{Aligner, Bin, OUTSIDE_FOV, OUTSIDE_GRID};
use super::portable::{self, BAD_BITS};
use super::{Points, Staging};
use core::arch::aarch64::*;

/// Entry: [`portable::collect_candidates`].
pub(super) fn collect_candidates(
    chunk: &[f32],
    base: usize,
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
) -> (Option<usize>, bool) {
    // SAFETY: installed only in the tables of sets that require NEON,
    // handed out only where the CPU runs the set.
    unsafe { collect_candidates_neon(chunk, base, est, flats, powers) }
}

/// Entry: [`portable::align_points`].
pub(super) fn align_points(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { align_points_neon(a, points, staging) }
}

/// Entry: [`portable::align_keys`].
pub(super) fn align_keys(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { align_keys_neon(a, x, y, z, out) }
}

/// Entry: [`portable::intensity`].
pub(super) fn intensity(power: &[f32], ln_lo: f32, ln_hi: f32, ic: &mut [f32]) {
    // SAFETY: as in `collect_candidates`.
    unsafe { intensity_neon(power, ln_lo, ln_hi, ic) }
}

/// [`portable::collect_candidates`] with NEON: blocks of 16 bins are
/// compared as signed integers and the running maxima kept in registers;
/// a block with a candidate is collected by the portable block code, so the
/// candidates, the overflow point and the bad-value flag are the portable
/// ones exactly.
///
/// # Safety
/// The CPU must support NEON.
#[target_feature(enable = "neon")]
unsafe fn collect_candidates_neon(
    chunk: &[f32],
    base: usize,
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
) -> (Option<usize>, bool) {
    const BLOCK: usize = 16;
    let cap = flats.len().min(powers.len());
    let (flats, powers) = (&mut flats[..cap], &mut powers[..cap]);
    let thr = est as i32;
    // v >= thr  <=>  v > thr - 1 (1 <= est < BAD_BITS, so no overflow).
    let below = vdupq_n_s32(thr.wrapping_sub(1));
    let (mut smax, mut umax) = (vdupq_n_s32(i32::MIN), vdupq_n_u32(0));
    let mut count = 0usize;
    let (blocks, tail) = chunk.as_chunks::<BLOCK>();
    for (b, block) in blocks.iter().enumerate() {
        let p = block.as_ptr().cast::<u32>();
        // SAFETY: `block` is 16 contiguous f32 = four 16-byte vectors
        // (unaligned loads); every bit pattern is a valid integer lane.
        let v = unsafe { [vld1q_u32(p), vld1q_u32(p.add(4)), vld1q_u32(p.add(8)), vld1q_u32(p.add(12))] };
        let s = v.map(|u| vreinterpretq_s32_u32(u));
        smax = vmaxq_s32(smax, vmaxq_s32(vmaxq_s32(s[0], s[1]), vmaxq_s32(s[2], s[3])));
        umax = vmaxq_u32(umax, vmaxq_u32(vmaxq_u32(v[0], v[1]), vmaxq_u32(v[2], v[3])));
        let hit = vorrq_u32(
            vorrq_u32(vcgtq_s32(s[0], below), vcgtq_s32(s[1], below)),
            vorrq_u32(vcgtq_s32(s[2], below), vcgtq_s32(s[3], below)),
        );
        if vmaxvq_u32(hit) == 0 {
            continue;
        }
        match portable::collect_block(block, base + b * BLOCK, thr, flats, powers, count) {
            Some(c) => count = c,
            None => return (None, false),
        }
    }
    let start = base + chunk.len() - tail.len();
    let (mut smax_tail, mut umax_tail) = (i32::MIN, 0u32);
    for &p in tail {
        smax_tail = smax_tail.max(p.to_bits() as i32);
        umax_tail = umax_tail.max(p.to_bits());
    }
    match portable::collect_block(tail, start, thr, flats, powers, count) {
        Some(c) => count = c,
        None => return (None, false),
    }
    let smax = vmaxvq_s32(smax).max(smax_tail);
    let umax = vmaxvq_u32(umax).max(umax_tail);
    (Some(count), smax >= BAD_BITS as i32 || umax > 0x8000_0000)
}

/// [`portable::align_points`] on 4 lanes ([`Consts::key`]); the inside
/// lanes are stored in order with a branch-free cursor, then counted per
/// bucket.
///
/// # Safety
/// The CPU must support NEON.
#[target_feature(enable = "neon")]
unsafe fn align_points_neon(a: &Aligner, points: Points<'_>, staging: Staging<'_>) -> (usize, [usize; 2]) {
    let Points { x, y, z, power: p } = points;
    let Staging { bins: out, split, counts, spare } = staging;
    let n = out.len().min(x.len()).min(y.len()).min(z.len()).min(p.len());
    let (x, y, z, p) = (&x[..n], &y[..n], &z[..n], &p[..n]);
    let c = Consts::new(a);
    let (xc, xr) = x.as_chunks::<4>();
    let (yc, _) = y.as_chunks::<4>();
    let (zc, _) = z.as_chunks::<4>();
    let (pc, _) = p.as_chunks::<4>();
    let (mut fov_out, mut grid_out) = (0usize, 0usize);
    let mut w = 0usize;
    for (((xv, yv), zv), pv) in xc.iter().zip(yc).zip(zc).zip(pc) {
        // SAFETY: each input chunk is 4 contiguous f32 (unaligned 16-byte loads).
        let k = unsafe { c.key(vld1q_f32(xv.as_ptr()), vld1q_f32(yv.as_ptr()), vld1q_f32(zv.as_ptr())) };
        let mut keys = [0u32; 4];
        // SAFETY: 4 u32 (unaligned 16-byte store).
        unsafe { vst1q_u32(keys.as_mut_ptr(), k) };
        for (&key, &power) in keys.iter().zip(pv) {
            let (is_fov, is_grid) = (key == OUTSIDE_FOV, key == OUTSIDE_GRID);
            fov_out += is_fov as usize;
            grid_out += is_grid as usize;
            // Written always (w < n <= out.len()), kept when inside.
            out[w] = Bin { flat: key, power };
            w += (!is_fov & !is_grid) as usize;
        }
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

/// [`portable::align_keys`] on 4 lanes.
///
/// # Safety
/// The CPU must support NEON.
#[target_feature(enable = "neon")]
unsafe fn align_keys_neon(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    let n = out.len().min(x.len()).min(y.len()).min(z.len());
    let (x, y, z, out) = (&x[..n], &y[..n], &z[..n], &mut out[..n]);
    let c = Consts::new(a);
    let (xc, xr) = x.as_chunks::<4>();
    let (yc, _) = y.as_chunks::<4>();
    let (zc, _) = z.as_chunks::<4>();
    let (oc, orest) = out.as_chunks_mut::<4>();
    for (((xv, yv), zv), ov) in xc.iter().zip(yc).zip(zc).zip(oc.iter_mut()) {
        // SAFETY: each chunk is 4 contiguous 4-byte lanes (unaligned 16-byte loads / store).
        unsafe {
            let k = c.key(vld1q_f32(xv.as_ptr()), vld1q_f32(yv.as_ptr()), vld1q_f32(zv.as_ptr()));
            vst1q_u32(ov.as_mut_ptr(), k);
        }
    }
    let done = n - xr.len();
    portable::align_keys(a, &x[done..], &y[done..], &z[done..], orest);
}

/// [`portable::intensity`] with NEON: libm's `logf` on 4 lanes ([`ln`]);
/// vectors holding a zero, subnormal, negative or non-finite power go to
/// the portable code.
///
/// # Safety
/// The CPU must support NEON.
#[target_feature(enable = "neon")]
unsafe fn intensity_neon(power: &[f32], ln_lo: f32, ln_hi: f32, ic: &mut [f32]) {
    let n = power.len().min(ic.len());
    let (power, ic) = (&power[..n], &mut ic[..n]);
    let (pc, pr) = power.as_chunks::<4>();
    let (cc, cr) = ic.as_chunks_mut::<4>();
    let (lo, spread) = (vdupq_n_f32(ln_lo), vdupq_n_f32(ln_hi - ln_lo));
    for (pv, cv) in pc.iter().zip(cc.iter_mut()) {
        // SAFETY: each chunk is 4 contiguous f32 (unaligned 16-byte load).
        let x = unsafe { vld1q_f32(pv.as_ptr()) };
        match ln(x) {
            // SAFETY: 4 contiguous f32 (unaligned 16-byte store).
            Some(l) => unsafe { vst1q_f32(cv.as_mut_ptr(), vdivq_f32(vsubq_f32(l, lo), spread)) },
            None => portable::intensity(pv, ln_lo, ln_hi, cv),
        }
    }
    portable::intensity(pr, ln_lo, ln_hi, cr);
}

/// libm's `logf` (FreeBSD `e_logf.c`) on 4 lanes, the operations of the
/// AVX2 kernel's `ln` one for one, for normal positive finite inputs
/// (`None` when a lane is not).
#[inline]
#[target_feature(enable = "neon")]
fn ln(x: float32x4_t) -> Option<float32x4_t> {
    const LN2_HI: f32 = f32::from_bits(0x3f31_7180);
    const LN2_LO: f32 = f32::from_bits(0x3717_f7d1);
    const LG1: f32 = f32::from_bits(0x3f2a_aaaa);
    const LG2: f32 = f32::from_bits(0x3ecc_ce13);
    const LG3: f32 = f32::from_bits(0x3e91_e9ee);
    const LG4: f32 = f32::from_bits(0x3e78_9e26);
    let s = vdupq_n_f32;
    let (add, sub, mul) = (vaddq_f32, vsubq_f32, vmulq_f32);
    let ix = vreinterpretq_s32_f32(x);
    // Normal: 0x0080_0000 <= bits < 0x7f80_0000 (as i32; negatives fail).
    let normal = vandq_u32(vcgtq_s32(ix, vdupq_n_s32(0x007f_ffff)), vcgtq_s32(vdupq_n_s32(0x7f80_0000), ix));
    if vminvq_u32(normal) != u32::MAX {
        return None;
    }
    // Reduce x into [sqrt(2)/2, sqrt(2)].
    let ix = vaddq_s32(ix, vdupq_n_s32(0x3f80_0000 - 0x3f35_04f3));
    let k = vsubq_s32(vreinterpretq_s32_u32(vshrq_n_u32::<23>(vreinterpretq_u32_s32(ix))), vdupq_n_s32(0x7f));
    let ix = vaddq_s32(vandq_s32(ix, vdupq_n_s32(0x007f_ffff)), vdupq_n_s32(0x3f35_04f3));
    let x = vreinterpretq_f32_s32(ix);
    let f = sub(x, s(1.0));
    let sv = vdivq_f32(f, add(s(2.0), f));
    let z = mul(sv, sv);
    let w = mul(z, z);
    let t1 = mul(w, add(s(LG2), mul(w, s(LG4))));
    let t2 = mul(z, add(s(LG1), mul(w, s(LG3))));
    let r = add(t2, t1);
    let hfsq = mul(mul(s(0.5), f), f);
    let dk = vcvtq_f32_s32(k);
    // s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI, left to right.
    let acc = add(mul(sv, add(hfsq, r)), mul(dk, s(LN2_LO)));
    Some(add(add(sub(acc, hfsq), f), mul(dk, s(LN2_HI))))
}

/// The alignment kernel on 4 points at a time: the operations of
/// [`Aligner::key`] (`Transform::apply`, `GridBox::key_or`, `Fov::contains`)
/// one for one, in the same order, so the same bits.
struct Consts {
    m: [[float32x4_t; 4]; 3],
    min: [float64x2_t; 3],
    extent: [float64x2_t; 3],
    dims: [float64x2_t; 3],
    dim_y: uint32x4_t,
    dim_z: uint32x4_t,
    r2_min: float32x4_t,
    r2_max: float32x4_t,
    tan_az_min: float32x4_t,
    tan_az_max: float32x4_t,
    tan_el_min: float32x4_t,
    tan_el_max: float32x4_t,
    el_min_below: bool,
    el_max_above: bool,
    outside_fov: uint32x4_t,
    outside_grid: uint32x4_t,
}

impl Consts {
    #[target_feature(enable = "neon")]
    fn new(a: &Aligner) -> Consts {
        let s = |v: f32| vdupq_n_f32(v);
        let (g, f) = (&a.grid, &a.fov);
        Consts {
            m: a.m.map(|row| row.map(s)),
            min: g.min.map(|v| vdupq_n_f64(v as f64)),
            extent: core::array::from_fn(|i| vdupq_n_f64(g.max[i] as f64 - g.min[i] as f64)),
            dims: g.dims.map(|d| vdupq_n_f64(d as f64)),
            dim_y: vdupq_n_u32(g.dims[1] as u32),
            dim_z: vdupq_n_u32(g.dims[2] as u32),
            r2_min: s(f.r2_min),
            r2_max: s(f.r2_max),
            tan_az_min: s(f.tan_az_min),
            tan_az_max: s(f.tan_az_max),
            tan_el_min: s(f.tan_el_min),
            tan_el_max: s(f.tan_el_max),
            el_min_below: f.el_min_below,
            el_max_above: f.el_max_above,
            outside_fov: vdupq_n_u32(OUTSIDE_FOV),
            outside_grid: vdupq_n_u32(OUTSIDE_GRID),
        }
    }

    /// Keys of 4 points (same results as `Aligner::key` lane by lane).
    #[inline]
    #[target_feature(enable = "neon")]
    fn key(&self, x: float32x4_t, y: float32x4_t, z: float32x4_t) -> uint32x4_t {
        let (add, mul) = (vaddq_f32, vmulq_f32);
        // Transform::apply: ((m0 x + m1 y) + m2 z) + m3.
        let q: [float32x4_t; 3] = core::array::from_fn(|i| {
            let m = &self.m[i];
            add(add(add(mul(m[0], x), mul(m[1], y)), mul(m[2], z)), m[3])
        });
        // GridBox::key_or: v = ((q - min) * dims) / extent in f64 (2 lanes
        // per half); ok = v >= 0 & v < dims (false for NaN); in range the
        // truncating conversion is `v as i32`.
        let mut ok = vdupq_n_u32(u32::MAX);
        let mut idx = [vdupq_n_u32(0); 3];
        for i in 0..3 {
            let half = |w: float64x2_t| {
                let v = vdivq_f64(vmulq_f64(vsubq_f64(w, self.min[i]), self.dims[i]), self.extent[i]);
                let inside = vandq_u64(vcgeq_f64(v, vdupq_n_f64(0.0)), vcltq_f64(v, self.dims[i]));
                (vmovn_u64(inside), vmovn_u64(vreinterpretq_u64_s64(vcvtq_s64_f64(v))))
            };
            let lo = half(vcvt_f64_f32(vget_low_f32(q[i])));
            let hi = half(vcvt_high_f64_f32(q[i]));
            ok = vandq_u32(ok, vcombine_u32(lo.0, hi.0));
            idx[i] = vcombine_u32(lo.1, hi.1);
        }
        let key = vaddq_u32(vmulq_u32(vaddq_u32(vmulq_u32(idx[0], self.dim_y), idx[1]), self.dim_z), idx[2]);
        let key = vbslq_u32(ok, key, self.outside_grid);
        // Fov::contains.
        let [x, y, z] = q;
        let rho2 = add(mul(x, x), mul(y, y));
        let r2 = add(rho2, mul(z, z));
        let z2 = mul(z, z);
        let zero = vdupq_n_f32(0.0);
        let (and, or) = (vandq_u32, vorrq_u32);
        let range_ok = and(and(vcgeq_f32(r2, self.r2_min), vcleq_f32(r2, self.r2_max)), vcgtq_f32(x, zero));
        let az_ok = and(vcgeq_f32(y, mul(self.tan_az_min, x)), vcleq_f32(y, mul(self.tan_az_max, x)));
        let lo2 = mul(mul(self.tan_el_min, self.tan_el_min), rho2);
        let z_up = vcgeq_f32(z, zero);
        let lo_ok = if self.el_min_below { or(z_up, vcleq_f32(z2, lo2)) } else { and(z_up, vcgeq_f32(z2, lo2)) };
        let hi2 = mul(mul(self.tan_el_max, self.tan_el_max), rho2);
        let z_down = vcleq_f32(z, zero);
        let hi_ok = if self.el_max_above { or(z_down, vcleq_f32(z2, hi2)) } else { and(z_down, vcgeq_f32(z2, hi2)) };
        let inside = and(and(range_ok, az_ok), and(lo_ok, hi_ok));
        vbslq_u32(inside, key, self.outside_fov)
    }
}
