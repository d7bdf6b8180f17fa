//! The portable pre-processing kernels: the reference every SIMD kernel of
//! this family is tested against (bit for bit), and the entries of the
//! generic table.

use super::bucket::KeySplit;
use super::geometry::{Aligner, Bin, OUTSIDE_FOV, OUTSIDE_GRID};
use super::{BinTables, Points, PointsMut, Staging};
use crate::math;

/// Signed bits at or above this are NaN or +inf (the f32 +inf pattern).
pub const BAD_BITS: u32 = 0x7f80_0000;

/// The top-q streaming pass over one chunk of the cube (`chunk`, its first
/// bin at flat index `base`): every bin whose power bits, compared as
/// signed integers, are `>= est` (`1 <= est < BAD_BITS`: the rank order of
/// every valid power) goes, in flat order, to `flats` / `powers` (bits).
/// Returns `(Some(count) | None when the capacity min(flats, powers) ran
/// out, saw a bad value)`; with a bad value (NaN, +-inf, negative other than
/// `-0.0`) the candidates are meaningless and the caller reports the error.
/// Bad values are found by two running maxima: signed (NaN / +inf have
/// bits at or above 0x7f80_0000) and unsigned (a negative value other than
/// `-0.0` has bits above 0x8000_0000).
pub fn collect_candidates(
    chunk: &[f32],
    base: usize,
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
) -> (Option<usize>, bool) {
    const BLOCK: usize = 16;
    let cap = flats.len().min(powers.len());
    let thr = est as i32;
    let (mut smax, mut umax) = ([i32::MIN; BLOCK], [0u32; BLOCK]);
    let mut count = 0usize;
    let (blocks, tail) = chunk.as_chunks::<BLOCK>();
    for (b, block) in blocks.iter().enumerate() {
        let mut any = false;
        for (i, &p) in block.iter().enumerate() {
            let v = p.to_bits();
            any |= v as i32 >= thr;
            smax[i] = smax[i].max(v as i32);
            umax[i] = umax[i].max(v);
        }
        if !any {
            continue;
        }
        match collect_block(block, base + b * BLOCK, thr, &mut flats[..cap], &mut powers[..cap], count) {
            Some(c) => count = c,
            None => return (None, false),
        }
    }
    let start = base + chunk.len() - tail.len();
    for &p in tail {
        let v = p.to_bits();
        smax[0] = smax[0].max(v as i32);
        umax[0] = umax[0].max(v);
    }
    match collect_block(tail, start, thr, &mut flats[..cap], &mut powers[..cap], count) {
        Some(c) => count = c,
        None => return (None, false),
    }
    let bad = smax.iter().any(|&m| m >= BAD_BITS as i32) | umax.iter().any(|&m| m > 0x8000_0000);
    (Some(count), bad)
}

/// Appends the bins of `block` (first flat index `start`) with signed bits
/// `>= thr` to `flats` / `powers` from `count` on; the new count, or `None`
/// when the slices are full.
#[inline(always)]
pub(super) fn collect_block(
    block: &[f32],
    start: usize,
    thr: i32,
    flats: &mut [u32],
    powers: &mut [u32],
    mut count: usize,
) -> Option<usize> {
    for (i, &p) in block.iter().enumerate() {
        let v = p.to_bits();
        if v as i32 >= thr {
            if count == flats.len() || count == powers.len() {
                return None;
            }
            (flats[count], powers[count]) = ((start + i) as u32, v);
            count += 1;
        }
    }
    Some(count)
}

/// Aligns `points` into `(key, power)` bins of `out.bins`, keeping only
/// those inside the FOV and the grid (in order) and counting them per
/// bucket into `out.counts`; returns `(kept, [dropped_fov, dropped_grid])`.
/// At most `out.bins.len()` points are read.
pub fn align_points(a: &Aligner, points: Points<'_>, out: Staging<'_>) -> (usize, [usize; 2]) {
    align_points_into(a, points, out.bins, out.split, out.counts)
}

/// [`align_points`] without the spare count arrays (the SIMD kernels' tails).
#[inline(always)]
pub(super) fn align_points_into(
    a: &Aligner,
    points: Points<'_>,
    bins: &mut [Bin],
    split: &KeySplit,
    counts: &mut [u32],
) -> (usize, [usize; 2]) {
    let Points { x, y, z, power } = points;
    let mut w = 0;
    let mut dropped = [0usize; 2];
    for (((&x, &y), &z), &p) in x.iter().zip(y).zip(z).zip(power).take(bins.len()) {
        let k = a.key(x, y, z);
        dropped[0] += (k == OUTSIDE_FOV) as usize;
        dropped[1] += (k == OUTSIDE_GRID) as usize;
        if k < OUTSIDE_GRID {
            bins[w] = Bin { flat: k, power: p };
            counts[split.bucket(k)] += 1;
            w += 1;
        }
    }
    (w, dropped)
}

/// Voxel keys (or outside markers) of the points `x, y, z` (metres, their
/// own frame) into `out` (the shortest length counts).
pub fn align_keys(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    for (((&x, &y), &z), o) in x.iter().zip(y).zip(z).zip(out.iter_mut()) {
        *o = a.key(x, y, z);
    }
}

/// Ring commit: bin -> (x, y, z) metres of its centre and its power, for
/// every bin of `bins` (flat indices below R*E*A; the shortest length counts).
pub fn bins_to_xyz(t: &BinTables<'_>, bins: &[Bin], out: PointsMut<'_>) {
    let PointsMut { x, y, z, power } = out;
    for ((b, (x, y)), (z, p)) in bins.iter().zip(x.iter_mut().zip(y.iter_mut())).zip(z.iter_mut().zip(power.iter_mut()))
    {
        [*x, *y, *z] = t.xyz(b.flat);
        *p = b.power;
    }
}

/// `ic[i] = (ln power[i] - ln_lo) / (ln_hi - ln_lo)` (libm's `logf`, f32).
pub fn intensity(power: &[f32], ln_lo: f32, ln_hi: f32, ic: &mut [f32]) {
    for (&p, c) in power.iter().zip(ic.iter_mut()) {
        *c = (math::ln(p) - ln_lo) / (ln_hi - ln_lo);
    }
}

/// Sets `rpc[i] = 1.0` for every kept voxel `keys[i]` (ascending) that holds
/// one of `detections` (voxel keys or outside markers); returns how many
/// detections hit a kept voxel. `rpc` has one spare slot at the end, which
/// the misses write. A bitmap over all voxels (`bits`, one spare zero word at
/// the end, left all zero) with per-word prefix counts (`rank`) turns each
/// lookup into one load, a popcount and one store, without branches.
pub fn mark_detections(keys: &[u32], detections: &[u32], bits: &mut [u64], rank: &mut [u32], rpc: &mut [f32]) -> usize {
    mark_detections_inline(keys, detections, bits, rank, rpc)
}

/// The body of [`mark_detections`], inlined into the POPCNT build.
#[inline(always)]
pub(super) fn mark_detections_inline(
    keys: &[u32],
    detections: &[u32],
    bits: &mut [u64],
    rank: &mut [u32],
    rpc: &mut [f32],
) -> usize {
    let words = bits.len();
    if keys.is_empty() || words == 0 || rpc.is_empty() {
        return 0;
    }
    for &k in keys {
        bits[(k >> 6) as usize] |= 1 << (k & 63);
    }
    let mut sum = 0u32;
    for (r, &w) in rank.iter_mut().zip(bits.iter()) {
        *r = sum;
        sum += w.count_ones();
    }
    // Keys beyond the grid (outside markers) read the spare zero word.
    let spare = ((words - 1) * 64) as u32;
    let miss = keys.len().min(rpc.len() - 1);
    let mut hits = 0usize;
    for &d in detections {
        let d = d.min(spare);
        let (w, b) = ((d >> 6) as usize, d & 63);
        let word = bits[w];
        let hit = (word >> b) & 1 == 1;
        let i = (rank[w] + (word & ((1u64 << b) - 1)).count_ones()) as usize;
        rpc[if hit { i } else { miss }] = 1.0;
        hits += hit as usize;
    }
    for &k in keys {
        bits[(k >> 6) as usize] = 0;
    }
    hits
}
